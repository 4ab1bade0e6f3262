"""The calibration file: a versioned TOML document with per-motor offsets and directions and IMU corrections.

One file describes one robot. Per motor: name, CAN ID, direction (+1/-1), offset (rad) and a named range set
(the MIT P/V/T/KP/KD ranges its firmware uses). For the IMU: axis mapping, roll/pitch offsets and gyro bias.
Provenance (when, which tool version, which method) for the file and for each section.

Conventions (see ``calibration/FORMAT.md``):

- ``q_joint = direction * (q_motor - offset)``: the offset is the raw motor position (after the firmware's
  own zero) at which the joint angle is zero; the direction makes joint angles follow the robot's convention
  (the emulator's direction-corrected motor angles).
- ``roll = roll_imu - roll_offset`` (after the axis mapping), ``roll_rate = gyro - roll_rate_bias``.

Validation names the offending field (``motors[2].direction``) and says what is allowed.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Final, Literal, Self

import tomli_w
from pydantic import (
    AfterValidator,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from minitaur_hil import __version__
from minitaur_hil.calibration.range_sets import BUILTIN_RANGE_SETS, FiniteFloat, Frozen, RangeSet
from minitaur_hil.durable import write_atomic

__all__ = [
    "BUILTIN_RANGE_SETS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "IMU_MAX_ANGLE_OFFSET_RAD",
    "IMU_MAX_GYRO_BIAS_RAD_S",
    "REFERENCE_POSE_RAD",
    "SHIPPED_FILES",
    "Calibration",
    "CalibrationError",
    "ImuCalibration",
    "MotorCalibration",
    "Provenance",
    "ProvenanceRecord",
    "RangeSet",
    "default_calibration",
    "dump_calibration",
    "is_shipped_file",
    "load_calibration",
    "parse_calibration",
    "provenance_now",
    "save_calibration",
    "shipped_calibration",
    "shipped_calibration_dir",
    "with_imu",
    "with_motors",
]

FORMAT_NAME: Final = "minitaur-hil-calibration"
FORMAT_VERSION = 1

# Direction-corrected joint angles of the reference pose (FORMAT.md): both upper links of every leg
# horizontal, fore and aft; swing 0, extension pi/2. The emulator's reset pose is the same.
REFERENCE_POSE_RAD = math.pi / 2

# Above these the reading is not a calibration but a mounting problem (a tilted IMU, a broken gyro).
IMU_MAX_ANGLE_OFFSET_RAD = 0.35
IMU_MAX_GYRO_BIAS_RAD_S = 0.2


class CalibrationError(ValueError):
    """A calibration file that cannot be read, parsed or validated; the message names file and field."""


def _utc(value: datetime) -> datetime:
    if value.tzinfo is None:
        raise ValueError("must carry a time zone, e.g. 2026-12-13T19:30:00Z")
    return value.astimezone(UTC)


class ProvenanceRecord(Frozen):
    """When and how a calibration (or one section of it) was obtained."""

    created: Annotated[datetime, AfterValidator(_utc)] = Field(description="UTC time of the measurement")
    tool_version: str = Field(min_length=1, description="minitaur-hil version that wrote it")
    method: str = Field(min_length=1, description="how the values were obtained")
    notes: str = ""


class Provenance(ProvenanceRecord):
    """The file's own record plus one per section (motors, IMU), which are calibrated separately."""

    motors: ProvenanceRecord
    imu: ProvenanceRecord


def _direction(value: int) -> int:
    if value not in (1, -1):
        raise ValueError(f"must be +1 or -1 (got {value})")
    return value


class MotorCalibration(Frozen):
    """One motor: which CAN ID it answers on, which way it turns and where its joint zero lies."""

    name: str = Field(min_length=1, description="motor name, e.g. FL-L")
    can_id: int = Field(ge=1, le=127, description="command CAN ID 1..127 (0 is the host's reply ID)")
    direction: Annotated[int, AfterValidator(_direction)] = Field(description="+1 or -1")
    offset: FiniteFloat = Field(description="raw motor position at joint zero, rad")
    range_set: str = Field(min_length=1, description="name of a built-in or [range_sets] entry")
    direction_verified: bool = Field(default=False, description="checked by a commanded motion")

    @field_validator("can_id", mode="before")
    @classmethod
    def _integral_id(cls, value: Any) -> Any:
        if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
            raise ValueError(f"must be an integer 1..127 (got {value!r})")
        return value

    @field_validator("direction", mode="before")
    @classmethod
    def _integral_direction(cls, value: Any) -> Any:
        if isinstance(value, bool) or not isinstance(value, int | float):
            # pydantic turns only ValueError into a validation error that names the field.
            raise ValueError(f"must be +1 or -1 (got {value!r})")  # noqa: TRY004
        return value

    def joint_from_motor(self, q_motor: float) -> float:
        """Joint angle (rad, robot convention) from a raw motor position."""
        return self.direction * (q_motor - self.offset)

    def motor_from_joint(self, q_joint: float) -> float:
        """Raw motor position (rad) that puts the joint at ``q_joint``."""
        return self.offset + self.direction * q_joint


class ImuCalibration(Frozen):
    """Axis mapping of the IMU onto the robot body, then the level-surface offsets and gyro bias."""

    swap_roll_pitch: bool = Field(default=False, description="IMU mounted at 90° about z")
    roll_sign: Annotated[int, AfterValidator(_direction)] = 1
    pitch_sign: Annotated[int, AfterValidator(_direction)] = 1
    roll_offset: FiniteFloat = Field(default=0.0, description="roll read on a level surface, rad")
    pitch_offset: FiniteFloat = Field(default=0.0, description="pitch read on a level surface, rad")
    roll_rate_bias: FiniteFloat = Field(default=0.0, description="gyro x reading at rest, rad/s")
    pitch_rate_bias: FiniteFloat = Field(default=0.0, description="gyro y reading at rest, rad/s")

    @field_validator("roll_offset", "pitch_offset")
    @classmethod
    def _angle_bound(cls, value: float) -> float:
        if abs(value) > IMU_MAX_ANGLE_OFFSET_RAD:
            raise ValueError(
                f"|{value:.4f}| rad exceeds {IMU_MAX_ANGLE_OFFSET_RAD} rad: re-mount the IMU level instead"
            )
        return value

    @field_validator("roll_rate_bias", "pitch_rate_bias")
    @classmethod
    def _bias_bound(cls, value: float) -> float:
        if abs(value) > IMU_MAX_GYRO_BIAS_RAD_S:
            raise ValueError(f"|{value:.4f}| rad/s exceeds {IMU_MAX_GYRO_BIAS_RAD_S} rad/s: check the gyro")
        return value

    def map_axes(self, roll: float, pitch: float) -> tuple[float, float]:
        """IMU-frame (roll, pitch) pair (angles or rates) to the robot body's, before offsets."""
        if self.swap_roll_pitch:
            roll, pitch = pitch, roll
        return self.roll_sign * roll, self.pitch_sign * pitch

    def correct(
        self, roll: float, pitch: float, roll_rate: float, pitch_rate: float
    ) -> tuple[float, float, float, float]:
        """Raw IMU readings to body roll, pitch (rad) and roll/pitch rates (rad/s)."""
        body_roll, body_pitch = self.map_axes(roll, pitch)
        body_roll_rate, body_pitch_rate = self.map_axes(roll_rate, pitch_rate)
        return (
            body_roll - self.roll_offset,
            body_pitch - self.pitch_offset,
            body_roll_rate - self.roll_rate_bias,
            body_pitch_rate - self.pitch_rate_bias,
        )


class Calibration(Frozen):
    """A whole calibration file."""

    format: Literal["minitaur-hil-calibration"] = FORMAT_NAME
    version: int = FORMAT_VERSION
    robot: str = Field(min_length=1, description="robot name this calibration belongs to")
    description: str = ""
    provenance: Provenance
    range_sets: dict[str, RangeSet] = Field(default_factory=dict)
    motors: list[MotorCalibration] = Field(min_length=1)
    imu: ImuCalibration = Field(default_factory=ImuCalibration)

    @field_validator("version")
    @classmethod
    def _supported_version(cls, value: int) -> int:
        if value > FORMAT_VERSION:
            raise ValueError(
                f"version {value} is newer than this minitaur-hil ({__version__}) reads "
                f"(up to {FORMAT_VERSION}); upgrade minitaur-hil"
            )
        if value < 1:
            raise ValueError(f"must be {FORMAT_VERSION} (got {value})")
        return value

    @field_validator("range_sets")
    @classmethod
    def _builtin_names_agree(cls, value: dict[str, RangeSet]) -> dict[str, RangeSet]:
        for name, ranges in value.items():
            builtin = BUILTIN_RANGE_SETS.get(name)
            if builtin is not None and builtin != ranges:
                raise ValueError(
                    f"{name!r} differs from the built-in range set of that name; give your firmware's "
                    f"ranges a new name (e.g. {name}-custom)"
                )
        return value

    @model_validator(mode="after")
    def _consistent_motors(self) -> Self:
        names: set[str] = set()
        ids: dict[int, str] = {}
        for index, motor in enumerate(self.motors):
            where = f"motors[{index}]"
            if motor.name in names:
                raise ValueError(f"{where}.name: {motor.name!r} appears twice; motor names must be unique")
            names.add(motor.name)
            if motor.can_id in ids:
                raise ValueError(
                    f"{where}.can_id: {motor.can_id} is already used by {ids[motor.can_id]!r}; "
                    "CAN IDs must be unique on a bus"
                )
            ids[motor.can_id] = motor.name
            if motor.range_set not in self.range_sets and motor.range_set not in BUILTIN_RANGE_SETS:
                known = sorted({*self.range_sets, *BUILTIN_RANGE_SETS})
                raise ValueError(
                    f"{where}.range_set: unknown range set {motor.range_set!r}; known: {', '.join(known)} "
                    "(or define it under [range_sets])"
                )
            ranges = self.ranges_for(motor.name)
            if not ranges.p_min <= motor.offset <= ranges.p_max:
                raise ValueError(
                    f"{where}.offset: {motor.offset} rad lies outside the position range "
                    f"[{ranges.p_min}, {ranges.p_max}] of range set {motor.range_set!r}"
                )
        # Resolve the built-in sets the motors use into range_sets, so that a calibration read from a
        # self-contained file (which spells them out) equals the one it was written from.
        resolved = dict(self.range_sets)
        for motor in self.motors:
            resolved.setdefault(motor.range_set, BUILTIN_RANGE_SETS.get(motor.range_set))  # type: ignore[arg-type]
        object.__setattr__(self, "range_sets", dict(sorted(resolved.items())))
        return self

    def motor(self, name: str) -> MotorCalibration:
        """The motor called ``name``; KeyError naming the known motors otherwise."""
        for motor in self.motors:
            if motor.name == name:
                return motor
        raise KeyError(f"no motor {name!r} in this calibration; motors: {[m.name for m in self.motors]}")

    def ranges_for(self, name: str) -> RangeSet:
        """The range set of motor ``name`` (file-defined first, then built-in)."""
        set_name = self.motor(name).range_set
        found = self.range_sets.get(set_name) or BUILTIN_RANGE_SETS.get(set_name)
        if found is None:
            raise KeyError(f"motor {name!r} uses range set {set_name!r}, which is not defined")
        return found

    def motor_names(self) -> list[str]:
        return [m.name for m in self.motors]


def provenance_now(method: str, notes: str = "") -> ProvenanceRecord:
    """A provenance record stamped with the current UTC time and this tool's version."""
    return ProvenanceRecord(
        created=datetime.now(UTC).replace(microsecond=0), tool_version=__version__, method=method, notes=notes
    )


def with_motors(
    cal: Calibration, motors: Sequence[MotorCalibration], record: ProvenanceRecord
) -> Calibration:
    """A copy of ``cal`` with new motor entries, their provenance and the file's provenance updated."""
    provenance = Provenance(**record.model_dump(), motors=record, imu=cal.provenance.imu)
    return Calibration.model_validate(
        {
            **cal.model_dump(),
            "motors": [m.model_dump() for m in motors],
            "provenance": provenance.model_dump(),
        }
    )


def with_imu(cal: Calibration, imu: ImuCalibration, record: ProvenanceRecord) -> Calibration:
    """A copy of ``cal`` with a new IMU section, its provenance and the file's provenance updated."""
    provenance = Provenance(**record.model_dump(), motors=cal.provenance.motors, imu=record)
    return Calibration.model_validate(
        {**cal.model_dump(), "imu": imu.model_dump(), "provenance": provenance.model_dump()}
    )


def _field_path(loc: tuple[int | str, ...]) -> str:
    path = ""
    for part in loc:
        if isinstance(part, int):
            path += f"[{part}]"
        else:
            path += f".{part}" if path else part
    return path


def _describe(error: ValidationError) -> str:
    lines = []
    for item in error.errors(include_url=False):
        path = _field_path(item["loc"])
        message = item["msg"].removeprefix("Value error, ")
        if item["type"] == "extra_forbidden":
            message = "unknown field (misspelt, or from a newer format version)"
        elif item["type"] == "missing":
            message = "required field is missing"
        elif item["type"] == "literal_error" and path == "format":
            message = f"must be {FORMAT_NAME!r}: this is not a minitaur-hil calibration file"
        lines.append(f"{path}: {message}" if path else message)
    return "; ".join(lines)


def parse_calibration(text: str, source: str = "<string>") -> Calibration:
    """Parse and validate calibration TOML text; ``source`` names it in errors.

    :raises CalibrationError: for invalid TOML or any invalid field, naming the field.
    """
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CalibrationError(f"{source}: not valid TOML: {exc}") from None
    if "format" not in document:
        raise CalibrationError(f"{source}: format: required field is missing (expected {FORMAT_NAME!r})")
    try:
        return Calibration.model_validate(document)
    except ValidationError as exc:
        raise CalibrationError(f"{source}: {_describe(exc)}") from None


def load_calibration(path: str | os.PathLike[str]) -> Calibration:
    """Read and validate a calibration file.

    :raises CalibrationError: for a missing, unreadable, non-UTF-8, non-TOML or invalid file.
    """
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{file}: no such calibration file") from None
    except UnicodeDecodeError:
        raise CalibrationError(f"{file}: not a text (UTF-8) file; is it corrupt?") from None
    except OSError as exc:
        raise CalibrationError(f"{file}: cannot read: {exc.strerror}") from None
    return parse_calibration(text, source=str(file))


def dump_calibration(cal: Calibration) -> str:
    """TOML text of ``cal``, self-contained: every range set a motor uses is written out in full."""
    document = cal.model_dump(mode="python")
    header = (
        f"# minitaur-hil calibration for robot {cal.robot!r}; format notes: calibration/FORMAT.md\n"
        "# q_joint = direction * (q_motor - offset); roll = roll_imu - roll_offset\n"
    )
    return header + tomli_w.dumps(document)


#: The read-only defaults shipped in the ``calibration/`` data folder (new files beside them are the user's).
SHIPPED_FILES = ("emulated.toml", "example_bench.toml")


def is_shipped_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is one of the shipped read-only calibration files."""
    shipped = shipped_calibration_dir()
    if shipped is None:
        return False
    target = Path(path).expanduser().absolute().resolve()
    return any(target == (shipped / name).resolve() for name in SHIPPED_FILES)


def shipped_calibration_dir() -> Path | None:
    """The folder holding the shipped read-only calibration files (None where it cannot be found)."""
    from minitaur_hil.resources import data_dir

    try:
        folder = Path(str(data_dir("calibration")))
    except FileNotFoundError:
        return None
    return folder.resolve() if folder.is_dir() else None


def save_calibration(cal: Calibration, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
    """Write ``cal`` atomically (:func:`minitaur_hil.durable.write_atomic`) and return the path written.

    :raises CalibrationError: when ``path`` is a shipped read-only file, or exists and ``overwrite`` is False.
    """
    target = Path(path).expanduser().absolute()
    if is_shipped_file(target):
        raise CalibrationError(
            f"{target}: refusing to overwrite a shipped read-only calibration file; "
            "name a path of your own (e.g. calibration/my_robot.toml)"
        )
    if target.exists() and not overwrite:
        raise CalibrationError(f"{target}: exists; pass overwrite=True (CLI: --force) to replace it")
    text = dump_calibration(cal)
    target.parent.mkdir(parents=True, exist_ok=True)
    return write_atomic(target, text)


def shipped_calibration(filename: str) -> Calibration:
    """One of the shipped read-only files by name (``emulated.toml``, ``example_bench.toml``)."""
    from minitaur_hil.resources import read_data_text

    return parse_calibration(
        read_data_text("calibration", filename), source=f"shipped calibration/{filename}"
    )


def default_calibration() -> Calibration:
    """The emulated robot's calibration (shipped, read-only ``calibration/emulated.toml``)."""
    return shipped_calibration("emulated.toml")
