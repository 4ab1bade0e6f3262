"""What a command talks to: the robot a robot file describes, or the built-in emulated robot.

One resolver for every command: :func:`resolve_target` combines a robot file (none: the built-in emulated
robot, ``load_robot_config(None)``), a bus spec (it wins over the file's) and a calibration file (it wins
over the file's) into a :class:`RobotTarget`: the robot config, the calibration in force and the motor
configs with it applied, and the bus to open (``spec``; None for the emulated robot).

Without a robot file (or with one in ``mode = "emulator"``) and without ``--bus``, the target is the
built-in emulated robot, which a command meets in one of two forms, by what it needs (:class:`Emulation`):

* ``PHYSICS`` (``stand``, ``walk``, ``train``, ``collect``, ``learn``, ``evaluate``): the pybullet emulator,
  in-process (``control.opened_robot.open_robot``);
* ``DEVICES`` (``motors``, ``imu``, ``bus``, ``doctor``, ``calibrate``): the light rig, the same motors and
  IMU as device models on a virtual bus, the legs on a stand, no physics engine (:func:`connect`).

Both are the same robot: the robot file's (or the default) motor configs and IMU, the same calibration (the
shipped emulated one unless the file names another), every joint starting at π/2 (the emulator's start pose,
the calibration reference pose); the light rig's hidden mounting directions, encoder offsets and IMU mounting
are the calibration's, so both read the same joint angles.

Usage::

    target = resolve_target(robot=None, bus=None)           # the built-in emulated robot
    with connect(target) as conn:                            # conn.rig: the light rig (None on hardware)
        with conn.motor_bus(reply_timeout_s=0.02) as motors:
            motors.cycle([MotorCommand.limp()] * len(target.motors))
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where used: the CLI imports this module at start-up for ``Emulation``
    import can

    from minitaur_hil.calibration.model import Calibration
    from minitaur_hil.can.config import ImuConfig, MotorConfig
    from minitaur_hil.can.motor_bus import MotorBus
    from minitaur_hil.can.stand_rig import StandRig
    from minitaur_hil.config import RobotConfig

__all__ = [
    "BusConnection",
    "Emulation",
    "RobotTarget",
    "connect",
    "light_rig",
    "resolve_target",
    "target_for",
]

#: Where the calibration of the built-in emulated robot comes from when the robot file names none.
SHIPPED_SOURCE = "shipped calibration/emulated.toml"
#: Where it comes from on a bus without a calibration file (the first calibration of a new robot).
FROM_MOTOR_CONFIGS = "the robot config's motors (no calibration file yet)"


class Emulation(enum.Enum):
    """What the built-in emulated robot is run as, by what the command needs; ``str()`` says it in words."""

    PHYSICS = "the pybullet emulator, in-process"
    DEVICES = "the light rig (its device models on a virtual bus, legs on a stand, no physics engine)"

    def __str__(self) -> str:
        return self.value


@dataclass(frozen=True)
class RobotTarget:
    """What to talk to. ``spec`` None means the built-in emulated robot (see the module docstring)."""

    config: RobotConfig
    #: The bus to open (the robot file's IMU bus, or ``--bus``); None for the emulated robot.
    spec: str | None
    calibration: Calibration
    calibration_source: str
    #: The robot's motor configs with ``calibration`` applied (CAN IDs, directions, offsets, ranges).
    motors: list[MotorConfig]

    @property
    def is_emulated(self) -> bool:
        return self.spec is None

    @property
    def imu(self) -> ImuConfig:
        return self.config.imu

    @property
    def bitrate(self) -> int:
        return self.config.bus.bitrate

    def describe(self, emulation: Emulation = Emulation.DEVICES) -> str:
        """One line: the robot, where it is (or what emulates it), the calibration in force."""
        where = self.spec if self.spec is not None else f"the built-in emulated robot as {emulation}"
        return f"{self.config.name}: {where}; calibration: {self.calibration_source}"

    @property
    def description(self) -> str:
        return self.describe()


def _calibration(
    config: RobotConfig, spec: str | None, path: Path | None, uncalibrated_ok: bool
) -> tuple[Calibration, str]:
    from minitaur_hil.calibration.apply import calibration_from_motor_configs, check_robot_name
    from minitaur_hil.calibration.model import default_calibration, load_calibration, provenance_now

    def named(file: Path) -> tuple[Calibration, str]:
        cal = load_calibration(file)
        check_robot_name(cal, config.name, str(file))
        return cal, str(file)

    if path is not None:
        return named(path)
    configured = config.calibration
    if configured is not None and (configured.exists() or not uncalibrated_ok):
        return named(configured)
    if spec is None:
        # The shipped file stands in for every emulated robot's own: it carries the robot's name, so what the
        # calibration procedures write from it belongs to this robot.
        return default_calibration().model_copy(update={"robot": config.name}), SHIPPED_SOURCE
    record = provenance_now("from-robot-config")
    return calibration_from_motor_configs(config.motors, robot=config.name, record=record), FROM_MOTOR_CONFIGS


def target_for(
    config: RobotConfig,
    bus: str | None = None,
    calibration: Path | None = None,
    *,
    uncalibrated_ok: bool = False,
) -> RobotTarget:
    """The target of a loaded robot config (see :func:`resolve_target`)."""
    from minitaur_hil.calibration.apply import apply_to_motor_configs
    from minitaur_hil.can.spec import parse_bus_spec

    if bus is not None:
        parse_bus_spec(bus)
    spec = bus if bus is not None else (None if config.is_emulated else config.bus.spec)
    cal, source = _calibration(config, spec, calibration, uncalibrated_ok)
    return RobotTarget(config, spec, cal, source, apply_to_motor_configs(cal, config.motors, config.imu))


def resolve_target(
    robot: Path | None,
    bus: str | None = None,
    calibration: Path | None = None,
    *,
    uncalibrated_ok: bool = False,
) -> RobotTarget:
    """Robot file + bus spec (the spec wins) + calibration (it wins over the file's).

    The calibration in force is ``calibration`` if given, else the robot file's ``calibration``, else the
    shipped emulated one for the emulated robot, or one built from the robot's motor configs on a bus (no robot
    file, or an emulator robot file with ``--bus``). ``uncalibrated_ok`` (the calibration procedures): a
    robot file's calibration that does not exist yet is not an error; the motor configs stand in for it.

    :raises minitaur_hil.config.RobotConfigError: a bad robot file.
    :raises minitaur_hil.can.spec.BusSpecError: a bad bus spec.
    :raises minitaur_hil.calibration.model.CalibrationError: a bad calibration, or one that does not match
        the robot's motors.
    """
    from minitaur_hil.config import load_robot_config

    return target_for(load_robot_config(robot), bus, calibration, uncalibrated_ok=uncalibrated_ok)


def light_rig(target: RobotTarget) -> StandRig:
    """The emulated target as the light rig (not started): its motors and IMU as device models, with the
    mounting directions, encoder offsets and IMU mounting of its calibration hidden in them."""
    from minitaur_hil.can.stand_rig import ImuTruth, RigSettings, StandRig

    rig = StandRig(RigSettings(motors=target.motors, imu=target.imu))
    imu = target.calibration.imu
    rig.set_imu(
        ImuTruth(
            roll_offset=imu.roll_offset,
            pitch_offset=imu.pitch_offset,
            roll_rate_bias=imu.roll_rate_bias,
            pitch_rate_bias=imu.pitch_rate_bias,
        )
    )
    return rig


@dataclass
class BusConnection:
    """An open bus to a target; ``rig`` is the light rig serving it for the emulated robot, else None."""

    target: RobotTarget
    bus: can.BusABC
    rig: StandRig | None
    _threads: list[threading.Thread] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)

    def motor_bus(self, reply_timeout_s: float, *, raw: bool = False, owns_bus: bool = False) -> MotorBus:
        """A ``MotorBus`` on this bus with the IMU decoder attached (the IMU shares the bus: IMU frames are then
        not counted as bad). ``raw``: direction +1 and offset 0, positions as the motors report them (the
        calibration procedures)."""
        from minitaur_hil.calibration.apply import raw_motor_configs
        from minitaur_hil.can.imu import Imu
        from minitaur_hil.can.motor_bus import MotorBus

        motors = raw_motor_configs(self.target.motors) if raw else self.target.motors
        return MotorBus(
            self.bus, motors, reply_timeout_s=reply_timeout_s, imu=Imu(self.target.imu), owns_bus=owns_bus
        )

    def start_background_traffic(self, rate_hz: float = 100.0) -> None:
        """Light rig only: a second host polling the motors (limp) on the bus, so that ``bus monitor`` shows
        what a running robot's bus carries."""
        from minitaur_hil.can.motor_bus import MotorBus, MotorCommand
        from minitaur_hil.can.spec import open_bus

        rig = self.rig
        if rig is None:
            return
        poller_bus = open_bus(rig.spec)

        def poll() -> None:
            with MotorBus(poller_bus, rig.motor_configs, reply_timeout_s=0.02, owns_bus=True) as mb:
                while not self._stop.wait(1.0 / rate_hz):
                    mb.cycle([MotorCommand.limp()] * len(rig.motor_configs))

        t = threading.Thread(target=poll, name="rig-traffic", daemon=True)
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)


@contextmanager
def connect(
    target: RobotTarget,
    *,
    imu_rate_hz: float = 100.0,
    prepare_rig: Callable[[StandRig], None] | None = None,
) -> Iterator[BusConnection]:
    """Open the target's bus; for the emulated robot, start the light rig (and its IMU stream) first.

    ``prepare_rig`` changes the rig before it serves (a demo's hidden offsets, a pose). The bus, the background
    traffic and the rig are closed on exit.
    """
    from minitaur_hil.can.spec import open_bus

    rig: StandRig | None = None
    if target.spec is None:
        rig = light_rig(target)
        try:
            if prepare_rig is not None:
                prepare_rig(rig)
            rig.start()
            rig.start_imu_stream(imu_rate_hz)
            bus = open_bus(rig.spec)
        except BaseException:
            rig.close()
            raise
    else:
        bus = open_bus(target.spec)
    conn = BusConnection(target, bus, rig)
    try:
        yield conn
    finally:
        conn.stop()
        bus.shutdown()
        if rig is not None:
            rig.close()
            time.sleep(0)  # let the device thread see the stop flag before the channel goes away
