"""Open the robot a collector runs on: the real one from its robot file, or the built-in emulator.

Both paths end in the same objects: a python-can bus, the drivers' ``MotorBus`` and ``Imu``, a mocap
``MocapSource`` and the control loop's ``RobotIO``. The emulator differs only in where the bus and the NatNet
server live (in this process, on a private virtual bus and loopback) and in the clock: lockstep emulation
runs on a :class:`SimClock` whose time is the IMU's sample time, which the emulator writes as sim time.
"""

from __future__ import annotations

import contextlib
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from minitaur_hil.config import RobotConfig
from minitaur_hil.control.clock import LoopClock, RealTimeClock, SimClock
from minitaur_hil.control.devices import ImuAdapter, MocapAdapter, MotorBusAdapter, RobotIO
from minitaur_hil.mocap.source import MocapSource

# In lockstep the next cycle's replies wait for one physics step in the emulator's bus thread.
LOCKSTEP_REPLY_TIMEOUT_S = 0.5


class LockstepMotorAdapter(MotorBusAdapter):
    """Enable/disable with lockstep deadlines: every full set of commands (the enable sequence's too) steps
    physics before the next replies, which takes longer than a motor's answer on a loaded CPU."""

    def enable(self) -> None:
        self.bus.enable(timeout_s=LOCKSTEP_REPLY_TIMEOUT_S)

    def disable(self) -> tuple[bool, ...]:
        unconfirmed = set(self.bus.disable(damp_s=0.0, timeout_s=LOCKSTEP_REPLY_TIMEOUT_S))
        return tuple(name not in unconfirmed for name in self.bus.names)


class SessionError(RuntimeError):
    """The robot could not be opened (bus, mocap or emulator); the message says which and why."""


@dataclass
class RobotSession:
    io: RobotIO
    clock: LoopClock
    motor_bus: Any  # minitaur_hil.can.motor_bus.MotorBus
    mocap: MocapSource | None
    emulator: Any | None  # minitaur_hil.emulator.Emulator when emulated
    lockstep: bool
    bus_spec: str


@contextlib.contextmanager
def open_session(robot: RobotConfig, *, seed: int = 0, clock: str | None = None) -> Iterator[RobotSession]:
    """Open every device of ``robot``; on exit close them in reverse order (the loop's SafeStop already ran).

    :param seed: the emulator's seed (ignored on hardware).
    :param clock: override the emulator's clock ("lockstep" or "realtime").
    """
    from minitaur_hil.can.imu import Imu
    from minitaur_hil.can.motor_bus import MotorBus
    from minitaur_hil.can.spec import open_bus
    from minitaur_hil.mocap.urls import open_source

    with contextlib.ExitStack() as stack:
        emulator = None
        lockstep = False
        if robot.is_emulated:
            from minitaur_hil.emulator import Emulator, EmulatorConfig

            mode = clock or robot.emulator.clock
            lockstep = mode == "lockstep"
            emulator = Emulator(
                EmulatorConfig(
                    can=f"virtual:emu-{uuid.uuid4().hex[:12]}",
                    clock=mode,  # type: ignore[arg-type]
                    seed=seed,
                    gui=robot.emulator.gui,
                    control_period_s=1.0 / robot.rates.bus_hz,
                    motors=list(robot.motors),
                    imu=robot.imu,
                )
            )
            stack.enter_context(emulator.start())
            bus_spec = emulator.can_spec
            mocap_url = emulator.natnet_url
        else:
            bus_spec = robot.bus.spec
            mocap_url = robot.mocap.url
        try:
            bus = open_bus(bus_spec)
        except Exception as exc:
            raise SessionError(f"cannot open the CAN bus {bus_spec!r}: {exc}") from exc
        imu = Imu(robot.imu)
        timeout = LOCKSTEP_REPLY_TIMEOUT_S if lockstep else robot.bus.reply_timeout_s
        motor_bus = MotorBus(bus, list(robot.motors), reply_timeout_s=timeout, imu=imu, owns_bus=True)
        stack.callback(motor_bus.close)
        mocap: MocapSource | None = None
        if mocap_url is not None:
            try:
                mocap = open_source(mocap_url)
                mocap.start()
            except Exception as exc:
                raise SessionError(f"cannot open the mocap source {mocap_url!r}: {exc}") from exc
            stack.callback(mocap.close)
        elif robot.mocap.required:
            raise SessionError("the robot file names no [mocap] url, and mocap.required is true")
        loop_clock: LoopClock
        if lockstep:
            loop_clock = SimClock(time_source=lambda: _imu_time(imu))
        else:
            loop_clock = RealTimeClock()
        io = RobotIO(
            motors=LockstepMotorAdapter(motor_bus) if lockstep else MotorBusAdapter(motor_bus),
            imu=ImuAdapter(imu),
            mocap=MocapAdapter(mocap, robot.mocap.body) if mocap is not None else None,
        )
        yield RobotSession(io, loop_clock, motor_bus, mocap, emulator, lockstep, bus_spec)


def _imu_time(imu: Any) -> float:
    t = imu.latest().t_sample
    return 0.0 if t is None else float(t)
