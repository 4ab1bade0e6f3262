"""The fixed-rate control loop: the core of data collection (docs/DESIGN.md §3).

Usage (the training system's collector)::

    loop = ControlLoop(config, robot_io, clock, sink=recorder_sink)
    result = loop.run_episode(policy, episode_index=k)     # EpisodeResult, ready for ReplayBuffer.add_episode
    result.observations, result.policy_inputs, result.actions, result.terminated, result.truncated

One *bus cycle* every ``1 / rates.bus_hz`` (``bus_multiple`` per policy step): send the current set-points to the
8 motors and read their replies (``MotorIO.cycle``), read the IMU and the latest mocap pose, run the supervisor.
Every ``bus_multiple``-th cycle is a *policy tick* k: build o_k and the 112-d input, run the policy (a numpy
forward pass), shape the action into motor targets (robot.legs: smoothing, rate and joint limits), check them
(``Supervisor.check_commands``); they go out from the next bus cycle on. Commands computed at tick k therefore
reach the motors one bus period later (the reference env models the same 20 ms control latency at 50 Hz).

An episode: ``enable`` (confirmed by every motor) → stand-up ramp from the measured pose to the nominal pose
over ``gains.stand_ramp_s`` (longer for a far pose: no set-point moves faster than ``legs.max_rate_rad_s``, each
one rate-checked) → policy steps until ``max_steps`` (time limit, truncated) or a trip (terminal for a
fall, truncated otherwise) → :class:`SafeStop` (damping, then disable, confirmed). The whole episode runs inside
``SafeStop.armed()``, so an exception anywhere (including in the policy) still stops the motors before it
propagates. Records go to ``sink`` (a ``Callable[[StepRecord], None]`` that must not block; use
:class:`~minitaur_hil.control.records.BoundedSink`); the loop owns no sockets and never waits on logging,
the network or learning.

Clocks (control.clock): ``RealTimeClock`` paces the robot and the real-time emulator; ``SimClock`` runs lockstep
or free-running emulation as fast as the emulator answers, with step times in sim time.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from minitaur_hil.config import RobotConfig
from minitaur_hil.control.clock import LoopClock
from minitaur_hil.control.devices import RobotIO
from minitaur_hil.control.records import EpisodeBuilder, EpisodeResult, StepRecord
from minitaur_hil.control.safestop import SafeStop, SafeStopReport
from minitaur_hil.control.timing import CycleTiming, TimingStats, TimingSummary
from minitaur_hil.robot.io import ImuReading, MotorReadings, PoseReading
from minitaur_hil.robot.legs import CommandShaper, LegModel
from minitaur_hil.robot.mdp import JointBand, RewardTerms, episode_outcome, step_reward
from minitaur_hil.robot.observation import ACT_DIM, ObservationHistory, make_observation
from minitaur_hil.safety.operator import OperatorStop
from minitaur_hil.safety.reasons import ReasonCode
from minitaur_hil.safety.supervisor import SafetyEvent, SafetySnapshot, Supervisor

__all__ = ["ControlLoop", "LoopStatus", "Policy", "StandResult"]

LOG = logging.getLogger("minitaur_hil.safety")

FloatArray = NDArray[np.float64]
#: A policy maps the 112-d input to an action in [−1, 1]^8 (``NumpyPolicy.__call__``).
Policy = Callable[[FloatArray], FloatArray]


@dataclass(frozen=True, slots=True)
class LoopStatus:
    """The latest state for a live view (replaced, never mutated, once per policy tick)."""

    mode: str  # "stand" | "walk"
    episode: int
    step: int
    t: float
    motors: MotorReadings
    imu: ImuReading
    pose: PoseReading | None
    q_des: FloatArray
    event: SafetyEvent | None


@dataclass(frozen=True, slots=True)
class StandResult:
    reason: ReasonCode
    event: SafetyEvent | None
    cycles: int
    safe_stop: SafeStopReport | None
    timing: TimingSummary


@dataclass(slots=True)
class _Cycle:
    motors: MotorReadings
    imu: ImuReading
    pose: PoseReading | None
    event: SafetyEvent | None
    t: float
    start: float  # clock time the cycle started (jitter/period base)
    scheduled: float
    bus_s: float
    after_bus: float  # perf_counter after the bus call
    mocap_age_s: float | None = None  # the age of ``pose`` the watchdog judged, s


class ControlLoop:
    """Runs episodes (and stand) on one robot. Not thread-safe: one loop per robot, one caller thread."""

    def __init__(
        self,
        config: RobotConfig,
        io: RobotIO,
        clock: LoopClock,
        *,
        sink: Callable[[StepRecord], None] | None = None,
        operator: OperatorStop | None = None,
        disabled_watchdogs: frozenset[ReasonCode] = frozenset(),
    ) -> None:
        self.config = config
        self.io = io
        self.clock = clock
        self.sink = sink
        #: The online reward of the transition into the state the policy is now asked about (None at step 0):
        #: for callers that step the loop from the policy, such as the Gymnasium env.
        self.last_reward: RewardTerms | None = None
        self.operator = operator or OperatorStop()
        self.legs = LegModel(config.legs)
        self._joint_band = JointBand.for_robot(config)
        self.policy_period_s = 1.0 / config.rates.policy_hz
        self.bus_period_s = 1.0 / config.rates.bus_hz
        self.bus_multiple = config.rates.bus_multiple
        self.supervisor = Supervisor(
            config.safety,
            config.legs,
            mocap_required=config.mocap.required and io.mocap is not None,
            disabled=disabled_watchdogs,
        )
        self.safestop = SafeStop(io.motors, config.safestop, clock, self.bus_period_s)
        self.shaper = CommandShaper(self.legs, self.policy_period_s)
        self.history = ObservationHistory()
        self.timing = TimingStats(self.bus_period_s, config.rates.overrun_fraction)
        self.status: LoopStatus | None = None
        self.nominal = self.legs.nominal_motor_angles()
        self._prev_start: float | None = None
        self._last_overrun = False

    # -- public API -----------------------------------------------------------------------------------------

    def run_episode(
        self, policy: Policy, *, max_steps: int | None = None, episode_index: int = 0
    ) -> EpisodeResult:
        """Enable, stand up, run ``policy`` for at most ``max_steps`` (default ``episode.max_steps``) policy
        steps, then SafeStop. Raises what the motors' enable or the policy raised, after the SafeStop ran."""
        steps_limit = self.config.episode.max_steps if max_steps is None else max_steps
        if steps_limit < 1:
            raise ValueError(f"max_steps must be >= 1, got {steps_limit}")
        self._begin()
        with self.safestop.armed():
            self.io.motors.enable()
            self.clock.start(self.bus_period_s)
            event = self._stand_up("walk", episode_index)
            arrays = EpisodeBuilder()
            if event is None:
                event = self._steps(policy, steps_limit, episode_index, arrays)
            reason = event.reason if event is not None else ReasonCode.TIME_LIMIT
            report = self.safestop.run(reason, event.message if event is not None else "time limit")
        terminated, truncated = episode_outcome(reason)
        return arrays.result(
            episode_index,
            reason,
            terminated,
            truncated,
            event,
            report,
            self.timing.summary(),
            self.shaper,
            self._sink_drops(),
            list(self.supervisor.events),
        )

    def stand(self, *, duration_s: float | None = None) -> StandResult:
        """Enable, ramp to the nominal pose and hold it with the walking gains until ``duration_s`` (None: until
        the operator stops or a watchdog trips), then SafeStop."""
        self._begin()
        cycles = 0
        limit = math.inf if duration_s is None else max(0, round(duration_s * self.config.rates.bus_hz))
        with self.safestop.armed():
            self.io.motors.enable()
            self.clock.start(self.bus_period_s)
            event = self._stand_up("stand", 0)
            gains = self.config.gains
            while event is None and cycles < limit:
                cycle = self._bus_cycle(self.nominal, gains.kp, gains.kd)
                event = cycle.event
                timing = self._finish(cycle)
                if cycles % self.bus_multiple == 0 or event is not None:
                    self._emit_stand(cycles // self.bus_multiple, cycle, timing, event)
                cycles += 1
            reason = event.reason if event is not None else ReasonCode.TIME_LIMIT
            report = self.safestop.run(reason, event.message if event is not None else "stand finished")
        return StandResult(reason, event, cycles, report, self.timing.summary())

    # -- the cycle ------------------------------------------------------------------------------------------

    def _begin(self) -> None:
        self.supervisor.reset()
        self.timing.reset()
        self._prev_start = None
        self._last_overrun = False

    def _bus_cycle(self, q_des: FloatArray, kp: float, kd: float) -> _Cycle:
        scheduled, start = self.clock.wait_next()
        before = time.perf_counter()
        motors = self.io.motors.cycle(q_des, kp, kd)
        after = time.perf_counter()
        imu = self.io.imu.latest()
        pose = self.io.mocap.latest() if self.io.mocap is not None else None
        t = self.clock.now() if not self.clock.realtime else start
        mocap_age = self._mocap_age(pose, t)
        self.safestop.last_q = np.where(np.isfinite(motors.q), motors.q, self.safestop.last_q)
        snap = SafetySnapshot(
            t=t,
            motor_q=motors.q,
            motor_fresh=motors.fresh,
            motor_fault=motors.fault,
            motor_temperature=motors.temperature,
            roll=imu.roll,
            pitch=imu.pitch,
            roll_rate=imu.roll_rate,
            pitch_rate=imu.pitch_rate,
            imu_age_s=imu.age_s,
            mocap_pos=pose.pos if pose is not None else None,
            mocap_tracked=pose.tracked if pose is not None else False,
            mocap_age_s=mocap_age,
            overrun=self._last_overrun,
            link_silent_s=self.io.link_silent_s() if self.io.link_silent_s is not None else None,
            operator_stop=self.operator.reason if self.operator.requested else None,
        )
        event = self.supervisor.check(snap)
        return _Cycle(motors, imu, pose, event, t, start, scheduled, after - before, after, mocap_age)

    def _finish(self, cycle: _Cycle) -> CycleTiming:
        """Close a cycle's timing: compute time runs from the end of the bus call to now."""
        compute = time.perf_counter() - cycle.after_bus
        period = 0.0 if self._prev_start is None else cycle.start - self._prev_start
        jitter = max(cycle.start - cycle.scheduled, 0.0) if self.clock.realtime else 0.0
        self._prev_start = cycle.start
        timing = self.timing.record(period, jitter, cycle.bus_s, compute, can_overrun=self.clock.realtime)
        self._last_overrun = timing.overrun
        return timing

    def _mocap_age(self, pose: PoseReading | None, t: float) -> float | None:
        if pose is None:
            return None
        if not self.clock.realtime and pose.t_mocap is not None:
            return max(t - pose.t_mocap, 0.0)  # lockstep: mocap timestamps are sim time
        return max(self.clock.monotonic() - pose.t_receive, 0.0)

    def stand_ramp_cycles(self, start: FloatArray) -> int:
        """Bus cycles of the stand-up ramp from ``start``: at least ``gains.stand_ramp_s``, and long enough that
        no set-point moves faster than ``legs.max_rate_rad_s`` (nor the supervisor's command-rate limit)."""
        rate = min(self.config.legs.max_rate_rad_s, self.config.safety.max_command_rate_rad_s)
        distance = float(np.max(np.abs(self.nominal - start))) if start.size else 0.0
        by_time = math.ceil(self.config.gains.stand_ramp_s / self.bus_period_s - 1e-9)
        by_rate = math.ceil(distance / (rate * self.bus_period_s) - 1e-9)
        return max(1, by_time, by_rate)

    def _stand_up(self, mode: str, episode: int) -> SafetyEvent | None:
        """One damping cycle (kp = 0) to read the pose, then a linear ramp to the nominal pose with the walking
        gains: the set-point starts at the measured angles and every step of it is rate-checked against the
        measured pose and the previous set-point, so enabling never kicks."""
        limp = self._bus_cycle(self.nominal, 0.0, self.config.gains.kd)
        self._finish(limp)
        if limp.event is not None:
            return limp.event
        measured = np.where(np.isfinite(limp.motors.q), limp.motors.q, self.nominal)
        start = self.legs.clip_to_joint_limits(measured)
        limit = self.config.safety.max_command_rate_rad_s
        outside = np.flatnonzero(np.abs(start - measured) > limit * self.bus_period_s)
        if outside.size:
            i = int(outside[0])
            legs = self.config.legs
            event = self._trip(
                ReasonCode.COMMAND_RATE,
                f"stand-up: motor {i} rests at {measured[i]:.3f} rad, outside the command range "
                f"[{legs.joint_min_rad}, {legs.joint_max_rad}] rad by more than one bus cycle may move it at "
                f"safety.max_command_rate_rad_s = {limit}: move the leg inside the range, then enable again",
                limp.t,
            )
            LOG.warning("safety trip %s: %s", event.reason.value, event.message)
            return event
        n = self.stand_ramp_cycles(start)
        gains = self.config.gains
        # Rate-check the ramp on the bus schedule: the measured pose is the command of the cycle before the
        # first set-point (the check above keeps the first step within the limit).
        self.supervisor.note_command(measured, limp.t - self.bus_period_s)
        for i in range(1, n + 1):
            q = start + (self.nominal - start) * (i / n)
            refused = self.supervisor.check_commands(q, limp.t + (i - 1) * self.bus_period_s)
            if refused is not None:
                return refused
            cycle = self._bus_cycle(q, gains.kp, gains.kd)
            self._finish(cycle)
            if i % self.bus_multiple == 0:
                self._publish(mode, episode, -1, cycle, q, cycle.event)
            if cycle.event is not None:
                return cycle.event
        # The first policy target goes out one bus cycle after the ramp's last, then is held for a whole policy
        # period like every later one, and the shaper limited it for that period: rate-check it the same way
        # (with bus_multiple > 1 the bare bus period made every brisk first action a command_rate trip).
        self.supervisor.note_command(
            self.nominal, self.clock.now() - (self.policy_period_s - self.bus_period_s)
        )
        return None

    def _steps(
        self, policy: Policy, max_steps: int, episode: int, arrays: EpisodeBuilder
    ) -> SafetyEvent | None:
        gains = self.config.gains
        self.shaper.reset(episode, self.nominal)
        q_cmd = self.nominal.copy()
        last_actions = [np.zeros(ACT_DIM), np.zeros(ACT_DIM)]  # a_{k−1}, a_{k−2}
        x_prev: float | None = None
        step = 0
        cycle_index = 0
        while True:
            cycle = self._bus_cycle(q_cmd, gains.kp, gains.kd)
            event = cycle.event
            cycle_index += 1
            policy_tick = (cycle_index - 1) % self.bus_multiple == 0
            if not policy_tick and event is None:
                self._finish(cycle)
                continue
            # s_k: at a policy tick, or the state at the trip (the episode's last observation).
            obs = make_observation(
                cycle.imu.roll, cycle.imu.pitch, cycle.imu.roll_rate, cycle.imu.pitch_rate, cycle.motors.q
            )
            if not np.all(np.isfinite(obs)):
                if step == 0 or arrays.steps == 0:
                    self._finish(cycle)
                    return event or self._trip(ReasonCode.NON_FINITE, "observation not finite", cycle.t)
                obs = np.where(np.isfinite(obs), obs, arrays.observations[-1])
                event = event or self._trip(ReasonCode.NON_FINITE, "observation not finite", cycle.t)
            x = self._pose_x(cycle.pose)
            if step == 0:
                policy_input = self.history.reset(obs)
                reward = None
            else:
                policy_input = self.history.push(arrays.actions[-1], obs)
                reward = self._reward(x, x_prev, arrays.actions[-1], last_actions, cycle, obs)
                last_actions = [arrays.actions[-1], last_actions[0]]
            self.last_reward = reward
            arrays.add_state(cycle.t, time.monotonic(), obs, policy_input, x, reward)
            action: FloatArray | None = None
            q_next: FloatArray | None = None
            if event is None and step < max_steps:
                action, q_next, event = self._act(policy, policy_input, cycle.t)
            if action is not None and q_next is not None:
                arrays.actions.append(action)
            timing = self._finish(cycle)
            self._emit(episode, step, cycle, obs, policy_input, q_cmd, action, q_next, reward, timing, event)
            if event is not None or step >= max_steps or q_next is None:
                return event
            if x is not None:
                x_prev = x
            q_cmd = q_next
            step += 1

    def _act(
        self, policy: Policy, policy_input: FloatArray, t: float
    ) -> tuple[FloatArray | None, FloatArray | None, SafetyEvent | None]:
        action = np.asarray(policy(policy_input), dtype=np.float64).reshape(-1)
        if action.shape != (ACT_DIM,) or not np.all(np.isfinite(action)):
            return None, None, self._trip(ReasonCode.NON_FINITE, f"policy output invalid: {action}", t)
        action = np.clip(action, -1.0, 1.0)
        q_next = self.shaper.shape(action)
        event = self.supervisor.check_commands(q_next, t)
        if event is not None:
            return None, None, event
        return action, q_next, None

    def _pose_x(self, pose: PoseReading | None) -> float | None:
        if pose is None or not pose.tracked:
            return None
        return float(pose.pos[0])

    def _reward(
        self,
        x: float | None,
        x_prev: float | None,
        action: FloatArray,
        last_actions: list[FloatArray],
        cycle: _Cycle,
        obs: FloatArray,
    ) -> RewardTerms:
        terms = step_reward(
            self.config.reward,
            policy_dt_s=1.0 / self.config.rates.policy_hz,
            x_next=x if x is not None else 0.0,
            x_prev=x_prev if x_prev is not None else 0.0,
            actions=(action, last_actions[0], last_actions[1]),
            roll=cycle.imu.roll,
            motor_angles=obs[4:],
            joint_band=self._joint_band,
        )
        if x is None or x_prev is None:
            # No fresh progress measurement: the forward term is unknown (the learner recomputes it).
            terms = RewardTerms(math.nan, terms.accel, terms.roll, terms.front, terms.joint)
        return terms

    def _trip(self, reason: ReasonCode, message: str, t: float) -> SafetyEvent:
        event = SafetyEvent(reason, message, t)
        self.supervisor.events.append(event)
        return event

    def _emit(
        self,
        episode: int,
        step: int,
        cycle: _Cycle,
        obs: FloatArray,
        policy_input: FloatArray,
        q_cmd: FloatArray,
        action: FloatArray | None,
        q_next: FloatArray | None,
        reward: RewardTerms | None,
        timing: CycleTiming,
        event: SafetyEvent | None,
    ) -> None:
        self._publish("walk", episode, step, cycle, q_cmd, event)
        if self.sink is None:
            return
        gains = self.config.gains
        self.sink(
            StepRecord(
                episode,
                step,
                cycle.t,
                time.monotonic(),
                obs,
                policy_input,
                cycle.motors,
                cycle.imu,
                cycle.pose,
                q_cmd,
                gains.kp,
                gains.kd,
                action,
                q_next,
                reward,
                timing,
                event,
                cycle.mocap_age_s,
            )
        )

    def _emit_stand(self, step: int, cycle: _Cycle, timing: CycleTiming, event: SafetyEvent | None) -> None:
        """A held pose's policy-rate record for the sink (the live view): the state, no action or reward."""
        self._publish("stand", 0, step, cycle, self.nominal, event)
        if self.sink is None:
            return
        obs = make_observation(
            cycle.imu.roll, cycle.imu.pitch, cycle.imu.roll_rate, cycle.imu.pitch_rate, cycle.motors.q
        )
        gains = self.config.gains
        self.sink(
            StepRecord(
                0, step, cycle.t, time.monotonic(), obs, np.empty(0), cycle.motors, cycle.imu, cycle.pose,
                self.nominal, gains.kp, gains.kd, None, None, None, timing, event, cycle.mocap_age_s,
            )
        )  # fmt: skip

    def _publish(
        self, mode: str, episode: int, step: int, cycle: _Cycle, q_des: FloatArray, event: SafetyEvent | None
    ) -> None:
        self.status = LoopStatus(
            mode, episode, step, cycle.t, cycle.motors, cycle.imu, cycle.pose, q_des, event
        )

    def _sink_drops(self) -> int:
        return int(getattr(self.sink, "drops", 0))
