"""What the control loop hands out: one :class:`StepRecord` per policy step, one :class:`EpisodeResult` per episode,
and :class:`BoundedSink`, the non-blocking queue between the loop and whoever consumes the records.

Step k of an episode of T steps: the record carries s_k (observation, policy input, sensor state at the policy
tick) and, for k < T, the action a_k computed from it and the online reward r_k of the transition; the record
of the final step T has no action. :meth:`StepRecord.to_messages` gives the log channels' messages
(``minitaur_hil.logs.channels``; the recorder fills ``timestamp``).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from minitaur_hil.control.safestop import SafeStopReport
from minitaur_hil.control.timing import CycleTiming, TimingSummary
from minitaur_hil.logs import channels
from minitaur_hil.robot.io import ImuReading, MotorReadings, PoseReading
from minitaur_hil.robot.legs import CommandShaper
from minitaur_hil.robot.mdp import RewardTerms
from minitaur_hil.robot.observation import ACT_DIM, INPUT_DIM, OBS_DIM
from minitaur_hil.robot.scene import base_transform, robot_scene
from minitaur_hil.safety.reasons import ReasonCode
from minitaur_hil.safety.supervisor import SafetyEvent

__all__ = ["BoundedSink", "EpisodeBuilder", "EpisodeResult", "StepRecord", "fan_out"]

LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


def _floats(values: Any) -> list[float | None]:
    return [float(v) if np.isfinite(v) else None for v in np.asarray(values, dtype=np.float64).reshape(-1)]


@dataclass(frozen=True, slots=True)
class StepRecord:
    """One policy step. ``t`` is on the loop clock (monotonic s in real time, sim time in lockstep)."""

    episode: int
    step: int
    t: float
    t_monotonic: float
    obs: FloatArray
    policy_input: FloatArray
    motors: MotorReadings
    imu: ImuReading
    pose: PoseReading | None
    q_des: FloatArray  # the set-points sent during the cycle that produced this state
    kp: float
    kd: float
    action: FloatArray | None  # a_k, None at the final step
    q_des_next: FloatArray | None  # what a_k was shaped into
    reward: RewardTerms | None  # online reward of transition k-1 → k (None at step 0 / without mocap)
    timing: CycleTiming
    event: SafetyEvent | None = None
    mocap_age_s: float | None = None  # how old ``pose`` was when the loop used it (the watchdog's figure), s

    def to_messages(self) -> dict[str, dict[str, Any]]:
        """The log channels' messages for this step, keyed by topic."""
        ids = {"episode": self.episode, "step": self.step}
        m = self.motors
        n = len(m.fresh)
        messages: dict[str, dict[str, Any]] = {
            channels.MOTORS: {
                **ids,
                "q": _floats(m.q),
                "qd": _floats(m.qd),
                "tau": _floats(m.tau),
                "temperature": _floats(m.temperature),
                "fault": list(m.fault),
                "fresh": list(m.fresh),
                "q_des": _floats(self.q_des),
                "kp": [self.kp] * n,
                "kd": [self.kd] * n,
            },
            channels.IMU: {
                **ids,
                "roll": self.imu.roll,
                "pitch": self.imu.pitch,
                "roll_rate": self.imu.roll_rate,
                "pitch_rate": self.imu.pitch_rate,
                "t_sample": self.imu.t_sample if np.isfinite(self.imu.t_sample) else None,
                "age_s": self.imu.age_s,
                "fresh": self.imu.fresh,
            },
            channels.OBSERVATION: {
                **ids,
                "obs": _floats(self.obs),
                "policy_input": _floats(self.policy_input),
            },
            channels.TIMING: {
                **ids,
                "period_s": self.timing.period_s,
                "jitter_s": self.timing.jitter_s,
                "can_rtt_s": self.timing.bus_s,
                "compute_s": self.timing.compute_s,
                "overrun": self.timing.overrun,
                "missed_replies": n - sum(m.fresh),
            },
        }
        if self.pose is not None:
            messages[channels.MOCAP] = {
                "frame": self.pose.frame,
                "pos": _floats(self.pose.pos),
                "quat": _floats(self.pose.quat),
                "tracked": self.pose.tracked,
                "t_mocap": self.pose.t_mocap,
                "t_receive": self.pose.t_receive,
            }
            if self.mocap_age_s is not None:
                messages[channels.MOCAP]["age_s"] = self.mocap_age_s
            if self.pose.tracked:
                (x, y, z), (qx, qy, qz, qw) = _floats(self.pose.pos), _floats(self.pose.quat)
                messages[channels.BASE_POSE] = {
                    "frame_id": "world",
                    "pose": {
                        "position": {"x": x, "y": y, "z": z},
                        "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
                    },
                }
                if np.all(np.isfinite(self.pose.pos)) and np.all(np.isfinite(self.pose.quat)):
                    pos, quat = np.asarray(self.pose.pos), np.asarray(self.pose.quat)
                    messages[channels.ROBOT_SCENE] = robot_scene(pos, quat, m.q)
                    messages[channels.TF] = base_transform(pos, quat)
        if self.action is not None and self.q_des_next is not None:
            messages[channels.ACTION] = {
                **ids,
                "action": _floats(self.action),
                "q_des": _floats(self.q_des_next),
            }
        if self.reward is not None:
            messages[channels.REWARD] = {**ids, "step": self.step - 1, "reward": self.reward.total}
        if self.event is not None:
            e = self.event
            messages[channels.SAFETY] = {
                **ids,
                "level": "trip",
                "reason": e.reason.value,
                "message": e.message,
                "value": e.value,
                "threshold": e.threshold,
                "source": "supervisor",
            }
        return messages


@dataclass
class EpisodeResult:
    """One episode of T steps, ready for the replay: T+1 observations/inputs, T actions and online rewards.

    Exactly one of ``terminated`` (a terminal ReasonCode: a fall) and ``truncated`` (time limit or any other
    trip) is True. ``x`` is the mocap base x at each step (NaN where no fresh tracked pose); the online
    ``rewards`` use it, the learner may recompute them from interpolated poses (robot.mdp.episode_rewards).
    """

    index: int
    reason: ReasonCode
    terminated: bool
    truncated: bool
    t: FloatArray  # (T+1,) loop clock
    t_monotonic: FloatArray  # (T+1,)
    observations: FloatArray  # (T+1, 12)
    policy_inputs: FloatArray  # (T+1, 112)
    actions: FloatArray  # (T, 8)
    rewards: FloatArray  # (T,)
    x: FloatArray  # (T+1,)
    event: SafetyEvent | None
    safe_stop: SafeStopReport | None
    timing: TimingSummary
    smoothing_weight: float
    rate_limited_steps: int = 0
    joint_limited_steps: int = 0
    sink_drops: int = 0
    events: list[SafetyEvent] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def episode_return(self) -> float:
        return float(np.nansum(self.rewards))

    @property
    def distance_m(self) -> float:
        finite = self.x[np.isfinite(self.x)]
        return float(finite[-1] - finite[0]) if finite.size >= 2 else 0.0

    def summary(self) -> dict[str, Any]:
        """The /episode end summary and the reset prompt's text (JSON-ready)."""
        return {
            "index": self.index,
            "steps": self.steps,
            "reason": self.reason.value,
            "message": self.event.message if self.event else "time limit",
            "terminated": self.terminated,
            "truncated": self.truncated,
            "return": self.episode_return,
            "distance_m": self.distance_m,
            "safe_stop_confirmed": self.safe_stop.confirmed if self.safe_stop else None,
            "software_p99_s": self.timing.software_p99,
            "jitter_p99_s": self.timing.jitter_p99,
            "overruns": self.timing.overruns,
            "smoothing_weight": self.smoothing_weight,
            "sink_drops": self.sink_drops,
        }


class EpisodeBuilder:
    """Growing per-step lists of one episode, turned into the EpisodeResult arrays at the end."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.t_mono: list[float] = []
        self.observations: list[FloatArray] = []
        self.inputs: list[FloatArray] = []
        self.actions: list[FloatArray] = []
        self.rewards: list[float] = []
        self.x: list[float] = []

    @property
    def steps(self) -> int:
        return len(self.observations)

    def add_state(
        self,
        t: float,
        t_mono: float,
        obs: FloatArray,
        policy_input: FloatArray,
        x: float | None,
        reward: RewardTerms | None,
    ) -> None:
        self.t.append(t)
        self.t_mono.append(t_mono)
        self.observations.append(obs)
        self.inputs.append(policy_input)
        self.x.append(math.nan if x is None else x)
        if reward is not None:
            self.rewards.append(reward.total)

    def result(
        self,
        index: int,
        reason: ReasonCode,
        terminated: bool,
        truncated: bool,
        event: SafetyEvent | None,
        report: SafeStopReport | None,
        timing: TimingSummary,
        shaper: CommandShaper,
        sink_drops: int,
        events: list[SafetyEvent],
    ) -> EpisodeResult:
        # T actions for T+1 states: an action computed at the last state was never applied.
        n_states = len(self.observations)
        actions = self.actions[: max(n_states - 1, 0)]
        return EpisodeResult(
            index=index,
            reason=reason,
            terminated=terminated,
            truncated=truncated,
            t=np.array(self.t),
            t_monotonic=np.array(self.t_mono),
            observations=np.array(self.observations).reshape(n_states, OBS_DIM),
            policy_inputs=np.array(self.inputs).reshape(n_states, INPUT_DIM),
            actions=np.array(actions).reshape(len(actions), ACT_DIM),
            rewards=np.array(self.rewards[: len(actions)]),
            x=np.array(self.x),
            event=event,
            safe_stop=report,
            timing=timing,
            smoothing_weight=shaper.weight,
            rate_limited_steps=shaper.rate_limited_steps,
            joint_limited_steps=shaper.joint_limited_steps,
            sink_drops=sink_drops,
            events=events,
        )


def fan_out(*sinks: Callable[[StepRecord], None] | None) -> Callable[[StepRecord], None] | None:
    """One sink for the loop that hands each record to every given sink (None ones left out), in order; each
    must not block (BoundedSink, the live view)."""
    given = [sink for sink in sinks if sink is not None]
    if len(given) <= 1:
        return given[0] if given else None

    def both(record: StepRecord) -> None:
        for sink in given:
            sink(record)

    return both


class BoundedSink:
    """A ``Callable[[StepRecord], None]`` that never blocks: records go to a bounded deque that a thread drains
    every ``interval_s`` into ``consumer``; when full, the record is dropped and counted in ``drops``.

    Why a deque and a timed drain rather than ``queue.Queue``: a blocking ``get`` wakes the consumer thread on every
    record, and each wake-up competes with the control thread for the GIL at 50–500 Hz; ``deque.append`` is
    atomic and wakes nobody.
    """

    def __init__(
        self, consumer: Callable[[StepRecord], object], maxsize: int = 4096, interval_s: float = 0.05
    ) -> None:
        self.consumer = consumer
        self.maxsize = maxsize
        self.interval_s = interval_s
        self.drops = 0
        self.consumer_errors = 0
        self._queue: deque[StepRecord] = deque()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="step-sink", daemon=True)
        self._thread.start()

    def __call__(self, record: StepRecord) -> None:
        if len(self._queue) >= self.maxsize:
            self.drops += 1
            return
        self._queue.append(record)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._drain()
        self._drain()

    def _drain(self) -> None:
        while self._queue:
            record = self._queue.popleft()
            try:
                self.consumer(record)
            except Exception:  # a consumer bug must not stop the drain (nor reach the loop)
                self.consumer_errors += 1
                LOG.exception("step sink consumer failed")

    def close(self, timeout_s: float = 5.0) -> None:
        """Deliver what is queued, then stop the thread."""
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            LOG.warning("step sink: consumer stuck, %d records left undelivered", len(self._queue))
