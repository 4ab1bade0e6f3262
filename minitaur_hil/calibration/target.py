"""What a calibration command talks to: the robot's bus and motors, or the bench rig when no robot is set.

``resolve_calibration_target`` combines a robot file, a bus spec and a starting calibration;
``open_calibration_bus`` yields a ``MotorBus`` on raw motor configs (plus the IMU decoder) and, without a
robot, the ``BenchRig`` serving the device models.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from minitaur_hil.calibration.apply import (
    apply_to_motor_configs,
    calibration_from_motor_configs,
    raw_motor_configs,
)
from minitaur_hil.calibration.bench_rig import BenchRig, RigSettings
from minitaur_hil.calibration.model import Calibration, default_calibration, load_calibration, provenance_now
from minitaur_hil.can.config import ImuConfig, MotorConfig, default_motor_configs
from minitaur_hil.can.imu import Imu
from minitaur_hil.can.motor_bus import MotorBus
from minitaur_hil.can.spec import open_bus, parse_bus_spec


@dataclass(frozen=True)
class CalibrationTarget:
    """Where to calibrate: ``spec`` None means the bench rig (device models, no robot needed)."""

    spec: str | None
    #: The robot's motor configs with the base calibration applied (IDs, ranges, assumed directions).
    motors: list[MotorConfig]
    imu: ImuConfig
    base: Calibration
    base_source: str
    description: str

    @property
    def is_rig(self) -> bool:
        return self.spec is None


def resolve_calibration_target(
    robot: Path | None, bus: str | None = None, start_from: Path | None = None
) -> CalibrationTarget:
    """Robot file + bus spec (the spec wins) + the calibration to start from.

    The starting calibration is ``start_from`` if given, else the robot file's ``calibration`` if that file
    exists, else one built from the robot's motor configs (hardware) or the shipped emulated one (no robot).

    :raises minitaur_hil.config.RobotConfigError: a bad robot file.
    :raises minitaur_hil.can.spec.BusSpecError: a bad bus spec.
    :raises CalibrationError: a bad starting calibration, or one that does not match the robot's motors.
    """
    if bus is not None:
        parse_bus_spec(bus)
    motors: list[MotorConfig] = default_motor_configs()
    imu = ImuConfig()
    name = "emulated"
    spec = bus
    configured: Path | None = None
    if robot is not None:
        from minitaur_hil.config import load_robot_config

        config = load_robot_config(robot)
        motors, imu, name = list(config.motors), config.imu, config.name
        spec = bus if bus is not None else (None if config.is_emulated else config.bus.spec)
        configured = config.calibration
    if start_from is not None:
        base, source = load_calibration(start_from), str(start_from)
    elif configured is not None and configured.exists():
        base, source = load_calibration(configured), str(configured)
    elif spec is None:
        base, source = default_calibration(), "shipped calibration/emulated.toml"
    else:
        base = calibration_from_motor_configs(motors, robot=name, record=provenance_now("from-robot-config"))
        source = "the robot config's motors (no calibration file yet)"
    applied = apply_to_motor_configs(base, motors)
    where = (
        spec if spec is not None else "the bench rig: device models on a virtual bus (no robot configured)"
    )
    return CalibrationTarget(spec, applied, imu, base, source, f"{name}: {where}; starting from {source}")


@contextmanager
def open_calibration_bus(
    target: CalibrationTarget,
    *,
    reply_timeout_s: float = 0.02,
    prepare_rig: Callable[[BenchRig], None] | None = None,
) -> Iterator[tuple[MotorBus, BenchRig | None]]:
    """A ``MotorBus`` on raw motor configs with the IMU decoder attached; the rig when there is no robot.

    The bus is closed (motors disabled if enabled) and the rig stopped on exit.
    """
    rig: BenchRig | None = None
    if target.is_rig:
        rig = BenchRig(RigSettings(motors=target.motors, imu=target.imu))
        for motor in target.base.motors:
            rig.set_joint(motor.name, direction=motor.direction, encoder_offset=motor.offset)
        if prepare_rig is not None:
            prepare_rig(rig)
    try:
        bus = open_bus(rig.bus_spec if rig is not None else str(target.spec))
        with MotorBus(
            bus,
            raw_motor_configs(target.motors),
            reply_timeout_s=reply_timeout_s,
            imu=Imu(target.imu),
            owns_bus=True,
        ) as motor_bus:
            yield motor_bus, rig
    finally:
        if rig is not None:
            rig.close()
