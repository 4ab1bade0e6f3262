"""Adapters from the drivers (a ``MotorBackend`` such as ``MotorBus``, ``Imu``) and a ``MocapSource`` to the
control side's array protocols (``robot.io``), :class:`RobotIO`, the bundle the control loop runs on, and
:func:`rig_io` / :func:`rig_clock`, the loop's I/O on the light rig (``can.stand_rig``).

The adapters are the only place that knows the drivers' types: a driver API change is absorbed here. They add no
threads and no blocking beyond the drivers' own ``cycle`` deadline.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from minitaur_hil.calibration.model import ImuCalibration
from minitaur_hil.can.backend import MotorBackend
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus, MotorCommand, MotorState
from minitaur_hil.control.clock import LoopClock, RealTimeClock, SimClock
from minitaur_hil.mocap.source import MocapSource
from minitaur_hil.robot.io import ImuIO, ImuReading, MocapIO, MotorIO, MotorReadings, PoseReading

if TYPE_CHECKING:
    from minitaur_hil.can.stand_rig import StandRig

LOG = logging.getLogger(__name__)

__all__ = [
    "ImuAdapter",
    "LockstepMocap",
    "MocapAdapter",
    "MotorBusAdapter",
    "MultiBusAdapter",
    "RobotIO",
    "mocap_body_key",
    "readings_from_states",
    "rig_clock",
    "rig_io",
]


def readings_from_states(states: list[MotorState]) -> MotorReadings:
    """Arrays from the drivers' per-motor states; a motor that never replied reads NaN."""
    never = [not math.isfinite(s.t_rx) for s in states]
    return MotorReadings(
        q=np.array([math.nan if n else s.q for s, n in zip(states, never, strict=True)]),
        qd=np.array([math.nan if n else s.qd for s, n in zip(states, never, strict=True)]),
        tau=np.array([math.nan if n else s.tau for s, n in zip(states, never, strict=True)]),
        temperature=np.array([math.nan if s.temperature is None else s.temperature for s in states]),
        fault=tuple(s.fault for s in states),
        fresh=tuple(s.fresh for s in states),
    )


class MotorBusAdapter:
    """``MotorIO`` over a motor backend (the drivers' ``MotorBus``; 8 motors in leg-model order)."""

    def __init__(self, bus: MotorBackend) -> None:
        self.bus = bus
        self.count = len(bus.names)

    def enable(self) -> None:
        self.bus.enable()

    def disable(self) -> tuple[bool, ...]:
        # SafeStop has already damped; the bus adds its own physical-zero command before the exit frames.
        unconfirmed = set(self.bus.disable(damp_s=0.0))
        return tuple(name not in unconfirmed for name in self.bus.names)

    def cycle(self, q_des: np.ndarray, kp: float, kd: float) -> MotorReadings:
        commands = [MotorCommand(q=float(q), kp=kp, kd=kd) for q in q_des]
        return readings_from_states(self.bus.cycle(commands))

    @property
    def last_round_trip_s(self) -> float:
        return self.bus.stats.last_round_trip_s


class MultiBusAdapter:
    """``MotorIO`` over several buses (``[[buses]]``): each part is an adapter and the leg-model indices of its
    motors. Buses are cycled one after the other (each waits for its own replies); ``disable`` tries every bus
    even when one fails."""

    def __init__(self, parts: list[tuple[MotorBusAdapter, list[int]]]) -> None:
        self.parts = parts
        self.count = sum(len(indices) for _, indices in parts)

    def enable(self) -> None:
        for adapter, _ in self.parts:
            adapter.enable()

    def disable(self) -> tuple[bool, ...]:
        confirmed = [False] * self.count
        for adapter, indices in self.parts:
            try:
                result = adapter.disable()
            except Exception:  # one dead bus must not keep the others enabled
                LOG.exception("disable failed on one bus; the other buses are still disabled")
                continue
            for i, ok in zip(indices, result, strict=True):
                confirmed[i] = ok
        return tuple(confirmed)

    def cycle(self, q_des: np.ndarray, kp: float, kd: float) -> MotorReadings:
        n = self.count
        q, qd, tau, temp = (np.full(n, math.nan) for _ in range(4))
        fault = [0] * n
        fresh = [False] * n
        for adapter, indices in self.parts:
            part = adapter.cycle(q_des[indices], kp, kd)
            q[indices], qd[indices], tau[indices], temp[indices] = part.q, part.qd, part.tau, part.temperature
            for j, i in enumerate(indices):
                fault[i], fresh[i] = part.fault[j], part.fresh[j]
        return MotorReadings(q, qd, tau, temp, tuple(fault), tuple(fresh))


class ImuAdapter:
    """``ImuIO`` over the drivers' ``Imu`` (fed by the motor bus's cycle), with the calibration's axis mapping,
    mounting offsets and gyro bias applied when ``calibration`` is given.

    ``sim_time`` (lockstep emulation): ages are measured in sim time, ``sim_time() − t_sample``, since wall-clock
    ages only measure how long physics took; ``fresh`` then means younger than ``stale_after_s`` of sim time.
    """

    def __init__(
        self,
        imu: Imu,
        calibration: ImuCalibration | None = None,
        *,
        sim_time: Callable[[], float] | None = None,
    ) -> None:
        self.imu = imu
        self.calibration = calibration
        self.sim_time = sim_time

    def latest(self) -> ImuReading:
        s = self.imu.latest()
        received = math.isfinite(s.t_rx)
        roll, pitch, roll_rate, pitch_rate = s.roll, s.pitch, s.roll_rate, s.pitch_rate
        if self.calibration is not None:
            roll, pitch, roll_rate, pitch_rate = self.calibration.correct(roll, pitch, roll_rate, pitch_rate)
        t_sample = math.nan if s.t_sample is None else s.t_sample
        age: float | None = s.age_s if received else None
        fresh = s.fresh
        if self.sim_time is not None:
            age = max(self.sim_time() - t_sample, 0.0) if received and math.isfinite(t_sample) else None
            fresh = age is not None and age <= self.imu.config.stale_after_s
        return ImuReading(
            roll=roll,
            pitch=pitch,
            roll_rate=roll_rate,
            pitch_rate=pitch_rate,
            t_sample=t_sample,
            age_s=age,
            fresh=fresh,
        )


def mocap_body_key(body: str) -> str | int:
    """The key a mocap source knows a configured body by: its streaming id if numeric, else its name."""
    return int(body) if body.isdigit() else body


class MocapAdapter:
    """``MocapIO`` over a started ``MocapSource`` for one rigid body (by name, or id if numeric)."""

    def __init__(self, source: MocapSource, body: str) -> None:
        self.source = source
        self.body = mocap_body_key(body)

    def latest(self) -> PoseReading | None:
        s = self.source.latest(self.body)
        if s is None:
            return None
        return PoseReading(
            pos=s.pos,
            quat=s.quat,
            tracked=s.tracked and s.valid,
            t_mocap=s.t_mocap,
            t_receive=s.t_receive,
            frame=s.frame,
        )


class LockstepMocap:
    """Lockstep emulation: ``latest`` waits (briefly, in wall time) for the NatNet frame of the current sim time.

    In lockstep sim time only advances when the loop cycles, but poses still travel over UDP to the client's
    thread; on a busy CPU that thread can fall behind a loop that never sleeps, and the pose would look stale in
    sim time. Waiting here (up to ``timeout_s``) keeps lockstep deterministic; a pose that does not come (mocap
    loss) is returned as it is and the supervisor judges it."""

    def __init__(
        self, inner: MocapIO, sim_time: Callable[[], float], frame_period_s: float, timeout_s: float = 0.1
    ) -> None:
        self.inner = inner
        self.sim_time = sim_time
        self.frame_period_s = frame_period_s
        self.timeout_s = timeout_s

    def latest(self) -> PoseReading | None:
        target = self.sim_time() - self.frame_period_s - 1e-6
        deadline = time.monotonic() + self.timeout_s
        while True:
            pose = self.inner.latest()
            if pose is not None and pose.t_mocap is not None and pose.t_mocap >= target:
                return pose
            if time.monotonic() >= deadline:
                return pose
            time.sleep(0.0002)


@dataclass
class RobotIO:
    """Everything the control loop reads and commands. ``link_silent_s`` reports how long the learner/mocap link
    has been silent (None = no link, e.g. single process); ``close`` releases what was opened for it."""

    motors: MotorIO
    imu: ImuIO
    mocap: MocapIO | None = None
    link_silent_s: Callable[[], float | None] | None = None
    closers: list[Callable[[], object]] = field(default_factory=list)

    def close(self) -> None:
        """Run the closers in reverse order; every one runs even if an earlier one fails."""
        errors: list[BaseException] = []
        while self.closers:
            try:
                self.closers.pop()()
            except Exception as exc:  # noqa: BLE001 - close everything, report the first failure
                errors.append(exc)
        if errors:
            raise errors[0]


def rig_io(rig: StandRig, reply_timeout_s: float = 0.005) -> RobotIO:
    """The loop's I/O on the light rig: a ``MotorBus`` (with the IMU) on its bus, no mocap.

    In lockstep (``step_s`` set, ``threaded=False``) the bus pumps the rig right after sending and IMU ages are
    measured in sim time, as in lockstep emulation. ``close()`` closes the bus; the rig stays open.
    """
    from minitaur_hil.can.spec import open_bus

    bus = open_bus(rig.spec)
    imu = Imu(rig.settings.imu)
    lockstep = rig.settings.step_s is not None
    motor_bus = MotorBus(
        bus,
        rig.motor_configs,
        reply_timeout_s=reply_timeout_s,
        imu=imu,
        after_send=rig.pump if not rig.settings.threaded else None,
    )
    closers: list[Callable[[], object]] = [bus.shutdown, motor_bus.close]
    return RobotIO(
        MotorBusAdapter(motor_bus),
        ImuAdapter(imu, sim_time=rig.now if lockstep else None),
        None,
        closers=closers,
    )


def rig_clock(rig: StandRig) -> LoopClock:
    """The loop clock for the light rig: its sim time in lockstep, else real time."""
    return SimClock(rig.now) if rig.settings.step_s is not None else RealTimeClock()
