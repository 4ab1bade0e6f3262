"""Apply a calibration to the drivers' motor configs and IMU readings, and build one from them.

The drivers (``minitaur_hil.can.config.MotorConfig``) use ``motor = direction * joint + offset``, which is the
calibration file's convention, so offsets carry over unchanged. The robot config keeps the wiring that the
calibration does not describe (reply ID, reply length, temperature scaling); the calibration supplies CAN ID,
direction, offset and ranges.
"""

from __future__ import annotations

from collections.abc import Sequence

from minitaur_hil.calibration.model import (
    BUILTIN_RANGE_SETS,
    Calibration,
    CalibrationError,
    ImuCalibration,
    MotorCalibration,
    Provenance,
    ProvenanceRecord,
    RangeSet,
)
from minitaur_hil.can.config import ImuConfig, MitRanges, MotorConfig


def mit_ranges(ranges: RangeSet) -> MitRanges:
    """The drivers' ``MitRanges`` for a calibration range set (kp and kd start at 0)."""
    return MitRanges(
        p_min=ranges.p_min,
        p_max=ranges.p_max,
        v_min=ranges.v_min,
        v_max=ranges.v_max,
        t_min=ranges.t_min,
        t_max=ranges.t_max,
        kp_min=0.0,
        kp_max=ranges.kp_max,
        kd_min=0.0,
        kd_max=ranges.kd_max,
    )


def range_set_of(ranges: MitRanges) -> RangeSet:
    """A calibration range set from the drivers' ranges.

    :raises CalibrationError: when kp or kd do not start at 0 (the format cannot express that).
    """
    if ranges.kp_min != 0.0 or ranges.kd_min != 0.0:
        raise CalibrationError(f"kp_min/kd_min must be 0 to be stored in a calibration (got {ranges})")
    return RangeSet(
        p_min=ranges.p_min,
        p_max=ranges.p_max,
        v_min=ranges.v_min,
        v_max=ranges.v_max,
        t_min=ranges.t_min,
        t_max=ranges.t_max,
        kp_max=ranges.kp_max,
        kd_max=ranges.kd_max,
    )


#: The drivers' default IMU: what a motor must keep clear of when the caller names no IMU.
DEFAULT_IMU = ImuConfig()


def apply_to_motor_configs(
    cal: Calibration, motors: Sequence[MotorConfig], imu: ImuConfig | None = DEFAULT_IMU
) -> list[MotorConfig]:
    """The robot's motor configs with CAN ID, direction, offset and ranges taken from ``cal`` (by name).

    The robot file refuses a motor on an IMU identifier or two motors on one ID; a calibration's ``can_id``
    overrides the file's, so the same is checked again on the result.

    :param imu: the IMU on the motors' bus (default: the drivers' default IMU); None: no IMU to keep clear of.
    :raises CalibrationError: when a motor of the robot is missing from the calibration or the other way
        round, or when the result is not a valid motor config (e.g. a CAN ID equal to the reply ID), puts a
        motor on an IMU identifier or two motors on one CAN ID.
    """
    robot_names = [m.name for m in motors]
    missing = [name for name in robot_names if name not in cal.motor_names()]
    extra = [name for name in cal.motor_names() if name not in robot_names]
    if missing or extra:
        raise CalibrationError(
            f"calibration for robot {cal.robot!r} does not match the robot's motors: "
            f"missing {missing or 'none'}, not on the robot {extra or 'none'}"
        )
    result = []
    for config in motors:
        entry = cal.motor(config.name)
        update = {
            "can_id": entry.can_id,
            "direction": entry.direction,
            "offset": entry.offset,
            "ranges": mit_ranges(cal.ranges_for(config.name)),
        }
        try:
            result.append(MotorConfig.model_validate({**config.model_dump(), **update}))
        except ValueError as exc:
            raise CalibrationError(
                f"motor {config.name}: calibration gives an invalid config: {exc}"
            ) from None
    _check_ids(cal, result, imu)
    return result


def _check_ids(cal: Calibration, motors: Sequence[MotorConfig], imu: ImuConfig | None) -> None:
    """Refuse what would make ``MotorBus`` raise at connect: a motor on an IMU identifier, a shared CAN ID."""
    imu_ids = imu.ids() if imu is not None else frozenset()
    seen: dict[int, str] = {}
    for m in motors:
        if m.can_id in imu_ids:
            listed = ", ".join(f"{i:#04x}" for i in sorted(imu_ids))
            raise CalibrationError(
                f"calibration for robot {cal.robot!r}: motor {m.name} on CAN ID {m.can_id:#04x} ({m.can_id}) "
                f"collides with the IMU's identifiers ({listed}): give {m.name} a can_id the IMU does not use "
                "in the calibration"
            )
        if m.can_id in seen:
            raise CalibrationError(
                f"calibration for robot {cal.robot!r}: motors {seen[m.can_id]} and {m.name} both on CAN ID "
                f"{m.can_id:#04x} ({m.can_id}): every motor needs its own can_id"
            )
        seen[m.can_id] = m.name


def check_robot_name(cal: Calibration, robot: str, source: str) -> None:
    """Refuse a calibration written for another robot: its offsets, directions and IDs are that robot's, and
    would drive this one's legs to wrong angles.

    :param robot: the robot file's ``name``; :param source: where the calibration came from (for the message).
    :raises CalibrationError: naming both robots and the two ways on.
    """
    if cal.robot == robot:
        return
    raise CalibrationError(
        f"{source} is the calibration of robot {cal.robot!r}, not of {robot!r} (the robot file's name): point "
        f"the robot file's calibration (or --from) at the one written for {robot!r}, which "
        "`minitaur-hil calibrate motors --robot ROBOT.toml --output PATH` makes; if this file was measured on "
        f"{robot!r}, set robot = {robot!r} in it"
    )


def raw_motor_configs(motors: Sequence[MotorConfig]) -> list[MotorConfig]:
    """Copies with direction +1 and offset 0, so a bus built on them reports raw motor-side positions."""
    return [m.model_copy(update={"direction": 1, "offset": 0.0}) for m in motors]


def calibration_from_motor_configs(
    motors: Sequence[MotorConfig],
    *,
    robot: str,
    record: ProvenanceRecord,
    imu: ImuCalibration | None = None,
    verified: bool = False,
) -> Calibration:
    """A calibration holding the motor configs' own IDs, directions, offsets and ranges.

    Range sets that equal a built-in get its name; others are named after their first motor.
    """
    range_sets: dict[str, RangeSet] = {}
    entries = []
    for config in motors:
        ranges = range_set_of(config.ranges)
        name = next((n for n, r in BUILTIN_RANGE_SETS.items() if r == ranges), None)
        if name is None:
            name = next((n for n, r in range_sets.items() if r == ranges), f"{config.name.lower()}-ranges")
            range_sets[name] = ranges
        entries.append(
            MotorCalibration(
                name=config.name,
                can_id=config.can_id,
                direction=config.direction,
                offset=config.offset,
                range_set=name,
                direction_verified=verified,
            )
        )
    return Calibration(
        robot=robot,
        provenance=Provenance(**record.model_dump(), motors=record, imu=record),
        range_sets=range_sets,
        motors=entries,
        imu=imu or ImuCalibration(),
    )
