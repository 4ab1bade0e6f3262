"""The collector: the control loop plus what turns its episodes into records for the learner and the log.

One :meth:`Collector.run_episode` = the control loop's episode (enable, stand up, policy steps, SafeStop) → an :class:`Episode` carrying the steps
and every mocap sample of the robot's body that arrived meanwhile, all on the common clock. The MCAP
recorder gets every step (through the loop's non-blocking sink) and every raw CAN frame (from the motor
bus's frame tap).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from minitaur_hil.config import RobotConfig
from minitaur_hil.control.loop import ControlLoop, Policy
from minitaur_hil.control.opened_robot import OpenedRobot
from minitaur_hil.control.records import BoundedSink, EpisodeResult, StepRecord, fan_out
from minitaur_hil.mocap.sample import MocapSample
from minitaur_hil.safety.operator import OperatorStop
from minitaur_hil.system.clock import monotonic_to_common
from minitaur_hil.system.episode import Episode, MocapTrack


@dataclass
class CollectedEpisode:
    """A collected episode; ``episode`` is None when it ended before its first step (a stop or a trip during
    the enable or the stand-up): there is nothing to train on, so nothing to store or send."""

    episode: Episode | None
    result: EpisodeResult
    wall_s: float

    def no_steps_line(self) -> str:
        """The one line that says a zero-step episode was dropped."""
        why = self.result.event.message if self.result.event is not None else self.result.reason.value
        return f"episode {self.result.index} ended before its first step ({why}): nothing stored"


class Collector:
    """Runs episodes on one robot session. One caller thread (the loop is not thread-safe).

    :param recorder: an :class:`~minitaur_hil.logs.recorder.EpisodeRecorder`, or None for no MCAP logs.
    :param live: a second sink of the loop's records that must not block (the ``--foxglove`` live view).
    """

    def __init__(
        self,
        session: OpenedRobot,
        robot: RobotConfig,
        collector_id: str,
        recorder: Any | None = None,
        operator: OperatorStop | None = None,
        live: Callable[[StepRecord], None] | None = None,
    ) -> None:
        self.session = session
        self.robot = robot
        self.lockstep = session.emulator is not None and robot.emulator.clock == "lockstep"
        self.collector_id = collector_id
        self.recorder = recorder
        self._sink: BoundedSink | None = BoundedSink(self._record_step) if recorder is not None else None
        self.loop = ControlLoop(
            robot, session.io, session.clock, sink=fan_out(self._sink, live), operator=operator
        )
        body = robot.mocap.body
        self._body: str | int = int(body) if body.isdigit() else body
        if recorder is not None:
            _tap_frames(session, recorder)

    def _to_common(self, t: float) -> float:
        return t if self.lockstep else monotonic_to_common(t)

    def _record_step(self, record: StepRecord) -> None:
        # Log times are wall-clock ns in every mode, so the steps line up with the raw CAN frames; the
        # step's own time (sim time in lockstep) is inside the messages.
        t_ns = int(monotonic_to_common(record.t_monotonic) * 1e9)
        assert self.recorder is not None  # the sink exists only with a recorder
        for channel, message in record.to_messages().items():
            self.recorder.log(channel, t_ns, message)

    def _body_samples(self, samples: list[MocapSample]) -> MocapTrack:
        mine = [s for s in samples if self._body in (s.body_id, s.name)]
        if not mine:
            return MocapTrack.empty()
        if self.lockstep:  # NatNet timestamps are sim time, the lockstep step clock
            t = np.array([np.nan if s.t_mocap is None else s.t_mocap for s in mine], dtype=np.float64)
        else:
            t = np.array([monotonic_to_common(s.t_local) for s in mine], dtype=np.float64)
        return MocapTrack(
            t=t,
            pos=np.array([s.pos for s in mine], dtype=np.float64),
            tracked=np.array([s.tracked and s.valid for s in mine], dtype=bool),
        )

    def run_episode(
        self, policy: Policy, *, episode_index: int, seq: int, policy_version: int, policy_age_s: float
    ) -> CollectedEpisode:
        mocap = self.session.mocap
        if mocap is not None:
            mocap.drain()  # poses from the reset phase belong to no episode
        if self.recorder is not None:
            self.recorder.start_episode(episode_index)
        t0 = time.monotonic()
        result = self.loop.run_episode(policy, episode_index=episode_index)
        wall = time.monotonic() - t0
        track = self._body_samples(mocap.drain()) if mocap is not None else MocapTrack.empty()
        if self.recorder is not None:
            self.recorder.end_episode(result.summary())
        if result.steps == 0 or len(result.t) == 0:
            return CollectedEpisode(None, result, wall)
        stats = {
            "wall_s": wall,
            "overruns": float(result.timing.overruns),
            "software_p99_s": float(result.timing.software_p99),
            "sink_drops": float(result.sink_drops),
            "smoothing_weight": float(result.smoothing_weight),
            "safe_stop_confirmed": float(bool(result.safe_stop and result.safe_stop.confirmed)),
        }
        episode = Episode(
            collector_id=self.collector_id,
            seq=seq,
            index=episode_index,
            policy_version=policy_version,
            policy_age_s=policy_age_s,
            t=np.array([self._to_common(v) for v in result.t], dtype=np.float64),
            policy_input=result.policy_inputs.astype(np.float32),
            observation=result.observations.astype(np.float32),
            action=result.actions.astype(np.float32),
            terminated=result.terminated,
            truncated=result.truncated,
            end_reason=result.reason.value,
            mocap=track,
            mocap_body=self.robot.mocap.body,
            safety_events=[
                {"reason": e.reason.value, "message": e.message, "t": float(e.t)} for e in result.events
            ],
            stats=stats,
        )
        episode.validate()
        return CollectedEpisode(episode, result, wall)

    def close(self) -> None:
        self.session.motor_bus.frame_tap = None
        if self._sink is not None:
            self._sink.close()
            self._sink = None


def _tap_frames(session: OpenedRobot, recorder: Any) -> None:
    """Log every frame the motor bus sends and reads to ``/can``, from the bus's own reader (no second
    connection, no thread); ``log_can`` only appends to the recorder's queue."""

    def tap(msg: Any, is_rx: bool) -> None:
        recorder.log_can(time.time_ns(), msg.arbitration_id, bytes(msg.data), msg.is_extended_id, is_rx)

    session.motor_bus.frame_tap = tap
