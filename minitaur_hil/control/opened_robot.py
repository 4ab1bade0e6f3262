"""The opened robot: what a robot target (``minitaur_hil.target``) is once it runs, the in-process pybullet
emulator or the hardware, with the loop's I/O and clock.

Usage::

    with open_robot(resolve_target(path_or_none)) as robot:  # or open_robot(load_robot_config(path_or_none))
        loop = ControlLoop(robot.config, robot.io, robot.clock, sink=...)
        result = loop.run_episode(policy)
        robot.reset_robot()          # emulator: puts the robot back; hardware: not available (operator's job)

The target's calibration is the one in force (``minitaur_hil.target``: the robot file's, else the shipped emulated
one). Emulator (``mode = "emulator"``): an :class:`~minitaur_hil.emulator.Emulator` on a private virtual bus with
the robot's calibrated motor configs and a NatNet server on loopback. Lockstep runs in one thread (the bus
pumps the emulator right after sending, ``MotorBus(after_send=emulator.poll)``; physics advances one bus period
per full set of commands) with a :class:`SimClock` stamped by the IMU's sample time (sim time). Real time runs
the emulator's own threads with a :class:`RealTimeClock`, like the robot.

Hardware (``mode = "hardware"``): the configured bus(es) (several ``[[buses]]`` are cycled one after the other
behind one ``MultiBusAdapter``), the calibration file applied to the motors and the IMU, the mocap URL, and a
:class:`RealTimeClock`. Nothing is enabled here; the loop enables motors per episode.
"""

from __future__ import annotations

import math
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Self

from minitaur_hil.calibration.model import Calibration
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus
from minitaur_hil.can.spec import open_bus
from minitaur_hil.config import RobotConfig
from minitaur_hil.control.clock import LoopClock, RealTimeClock, SimClock
from minitaur_hil.control.devices import (
    ImuAdapter,
    LockstepMocap,
    MocapAdapter,
    MotorBusAdapter,
    MultiBusAdapter,
    RobotIO,
    mocap_body_key,
)
from minitaur_hil.robot.io import MocapIO
from minitaur_hil.target import RobotTarget, target_for

if TYPE_CHECKING:
    from minitaur_hil.emulator.emulator import Emulator
    from minitaur_hil.mocap.source import MocapSource

__all__ = ["OpenedRobot", "describe", "open_robot"]

#: How long opening waits for the first mocap pose before reporting it missing (pre-flight shows it).
MOCAP_WAIT_S = 2.0


@dataclass
class OpenedRobot:
    """An opened robot: what the loop needs plus the underlying drivers (for pre-flight and the live view)."""

    config: RobotConfig
    io: RobotIO
    clock: LoopClock
    motor_bus: MotorBus
    imu: Imu
    calibration: Calibration
    calibration_source: str
    mocap: MocapSource | None = None
    emulator: Emulator | None = None
    _closers: list[Any] = field(default_factory=list)
    #: Every bus of the robot (``motor_bus`` is the one with the IMU); one entry on a single-bus robot.
    motor_buses: list[MotorBus] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.motor_buses:
            self.motor_buses = [self.motor_bus]

    @property
    def is_emulated(self) -> bool:
        return self.emulator is not None

    def reset_robot(self) -> None:
        """Emulator only: put the robot back in its start pose (on hardware the operator does this)."""
        if self.emulator is None:
            raise RuntimeError("reset_robot needs the emulator: on hardware the operator resets the robot")
        self.emulator.reset()

    def close(self) -> None:
        """Disable (the bus's own close does it if still enabled), then close everything. Idempotent."""
        while self._closers:
            closer = self._closers.pop()
            try:
                closer()
            except Exception as exc:  # noqa: BLE001 - keep closing the rest
                import logging

                logging.getLogger(__name__).warning("closing %s failed: %s", closer, exc)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def open_robot(
    robot: RobotTarget | RobotConfig, *, emulator_options: dict[str, Any] | None = None
) -> OpenedRobot:
    """Open the emulator or the hardware of a target (or of a robot config's target, ``target_for``).
    ``emulator_options`` override EmulatorConfig fields (e.g. ``terrain``, ``randomization``) in emulator mode.

    :raises minitaur_hil.calibration.model.CalibrationError: a robot config whose calibration cannot be used.
    """
    target = robot if isinstance(robot, RobotTarget) else target_for(robot)
    config, calibration, source = target.config, target.calibration, target.calibration_source
    motors = target.motors
    closers: list[Any] = []
    try:
        if config.is_emulated:
            return _open_emulated(config, calibration, source, motors, emulator_options or {}, closers)
        return _open_hardware(config, calibration, source, motors, closers)
    except BaseException:
        for closer in reversed(closers):
            closer()
        raise


def _open_emulated(
    config: RobotConfig,
    calibration: Calibration,
    source: str,
    motors: list[Any],
    options: dict[str, Any],
    closers: list[Any],
) -> OpenedRobot:
    from minitaur_hil.emulator.config import EmulatorConfig
    from minitaur_hil.emulator.emulator import Emulator
    from minitaur_hil.mocap.urls import open_source

    lockstep = config.emulator.clock == "lockstep"
    emulator = Emulator(
        EmulatorConfig(
            can=f"virtual:minitaur-{uuid.uuid4().hex}",
            clock=config.emulator.clock,
            seed=config.emulator.seed,
            gui=config.emulator.gui,
            control_period_s=round(1.0 / config.rates.bus_hz, 6),
            motors=motors,
            imu=config.imu,
            natnet=True,
            natnet_body_name=config.mocap.body if not config.mocap.body.isdigit() else "minitaur",
            serve_in_thread=not lockstep,
            **options,
        )
    ).start()
    closers.append(emulator.close)
    bus = open_bus(emulator.can_spec)
    closers.append(bus.shutdown)
    imu = Imu(config.imu)
    motor_bus = MotorBus(
        bus,
        motors,
        reply_timeout_s=config.bus.reply_timeout_s,
        imu=imu,
        after_send=(lambda: emulator.poll(0.0)) if lockstep else None,
    )
    closers.append(motor_bus.close)
    mocap = None
    if emulator.natnet_url is not None:
        mocap = open_source(emulator.natnet_url)
        mocap.start()
        closers.append(mocap.close)
        _prime(motor_bus, mocap, mocap_body_key(config.mocap.body), lockstep)
    clock: LoopClock
    if lockstep:

        def sim_time() -> float:
            t = imu.latest().t_sample
            return emulator.sim_time if t is None or not math.isfinite(t) else t

        clock = SimClock(sim_time)
    else:
        clock = RealTimeClock()
    pose: MocapIO | None = MocapAdapter(mocap, config.mocap.body) if mocap is not None else None
    if pose is not None and lockstep:
        pose = LockstepMocap(pose, lambda: emulator.sim_time, 1.0 / emulator.config.natnet_rate_hz)
    io = RobotIO(
        MotorBusAdapter(motor_bus),
        ImuAdapter(imu, calibration.imu, sim_time=(lambda: emulator.sim_time) if lockstep else None),
        pose,
    )
    return OpenedRobot(config, io, clock, motor_bus, imu, calibration, source, mocap, emulator, closers)


def _prime(motor_bus: MotorBus, mocap: MocapSource, body: str | int, lockstep: bool) -> None:
    """Wait for the first mocap pose of the robot's body. In lockstep nothing moves (and no pose is sent) until commands arrive,
    so cycle limp commands (kp = kd = 0 while disabled: harmless, and the stored command stays limp)."""
    from minitaur_hil.can.motor_bus import MotorCommand

    deadline = time.monotonic() + MOCAP_WAIT_S
    while time.monotonic() < deadline:
        if lockstep:
            motor_bus.cycle([MotorCommand.limp()] * len(motor_bus.configs))
        if mocap.wait_for_body(body, 0.01):
            return


def _open_hardware(
    config: RobotConfig, calibration: Calibration, source: str, motors: list[Any], closers: list[Any]
) -> OpenedRobot:
    from minitaur_hil.mocap.urls import open_source

    imu = Imu(config.imu)
    by_name = {m.name: (i, m) for i, m in enumerate(motors)}
    buses: list[MotorBus] = []
    parts: list[tuple[MotorBusAdapter, list[int]]] = []
    primary: MotorBus | None = None
    for bus_config in config.buses:
        names = config.bus_motors(bus_config)
        bus = open_bus(bus_config.spec)
        closers.append(bus.shutdown)
        motor_bus = MotorBus(
            bus,
            [by_name[n][1] for n in names],
            reply_timeout_s=bus_config.reply_timeout_s,
            imu=imu if bus_config.imu else None,
        )
        closers.append(motor_bus.close)
        buses.append(motor_bus)
        parts.append((MotorBusAdapter(motor_bus), [by_name[n][0] for n in names]))
        if bus_config.imu:
            primary = motor_bus
    assert primary is not None  # RobotConfig guarantees one bus with the IMU
    mocap = None
    if config.mocap.url is not None:
        mocap = open_source(config.mocap.url)
        mocap.start()
        closers.append(mocap.close)
        # The loop must start from a pose of this body, as pre-flight's "mocap live" promises: frames arrive
        # before the model definitions name their bodies, so the first frame alone is not enough.
        mocap.wait_for_body(mocap_body_key(config.mocap.body), MOCAP_WAIT_S)
    io = RobotIO(
        parts[0][0] if len(parts) == 1 else MultiBusAdapter(parts),
        ImuAdapter(imu, calibration.imu),
        MocapAdapter(mocap, config.mocap.body) if mocap is not None else None,
    )
    return OpenedRobot(
        config,
        io,
        RealTimeClock(),
        primary,
        imu,
        calibration,
        source,
        mocap,
        None,
        closers,
        motor_buses=buses,
    )


def describe(robot: OpenedRobot) -> dict[str, str]:
    """One-line facts for the CLI header."""
    cfg = robot.config
    return {
        "robot": cfg.name,
        "mode": f"{cfg.mode} ({cfg.emulator.clock})" if robot.is_emulated else cfg.mode,
        "bus": robot.emulator.can_spec
        if robot.emulator is not None
        else ", ".join(f"{b.name}={b.spec}" for b in cfg.buses),
        "mocap": (robot.emulator.natnet_url or "-") if robot.emulator is not None else (cfg.mocap.url or "-"),
        "calibration": Path(robot.calibration_source).name,
        "rates": f"policy {cfg.rates.policy_hz:g} Hz, bus {cfg.rates.bus_hz:g} Hz",
    }
