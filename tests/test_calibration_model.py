"""The calibration file format: shipped files, round trip, every validation error, corrupt files."""

from __future__ import annotations

import math
import re
from datetime import UTC, datetime
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from minitaur_hil.calibration.model import (
    BUILTIN_RANGE_SETS,
    FORMAT_VERSION,
    SHIPPED_FILES,
    Calibration,
    CalibrationError,
    ImuCalibration,
    MotorCalibration,
    default_calibration,
    dump_calibration,
    is_shipped_file,
    load_calibration,
    parse_calibration,
    provenance_now,
    save_calibration,
    shipped_calibration,
    shipped_calibration_dir,
    with_imu,
    with_motors,
)

EMULATOR_ORDER = ["FL-L", "FL-R", "BL-L", "BL-R", "FR-L", "FR-R", "BR-L", "BR-R"]

MINIMAL = """
format = "minitaur-hil-calibration"
version = 1
robot = "test"

[provenance]
created = 2026-12-13T10:00:00Z
tool_version = "0.1.0"
method = "test"
[provenance.motors]
created = 2026-12-13T10:00:00Z
tool_version = "0.1.0"
method = "test"
[provenance.imu]
created = 2026-12-13T10:00:00Z
tool_version = "0.1.0"
method = "test"

[[motors]]
name = "A"
can_id = 1
direction = 1
offset = 0.5
range_set = "mit-default"

[[motors]]
name = "B"
can_id = 2
direction = -1
offset = -0.25
range_set = "mit-default"
"""


def _edit(text: str, old: str, new: str, count: int = 1) -> str:
    assert old in text, old
    return text.replace(old, new, count)


def test_minimal_file_parses_with_defaults() -> None:
    cal = parse_calibration(MINIMAL)
    assert cal.version == FORMAT_VERSION
    assert cal.motor_names() == ["A", "B"]
    assert cal.imu == ImuCalibration()
    assert cal.provenance.created == datetime(2026, 12, 13, 10, 0, tzinfo=UTC)
    assert cal.ranges_for("B") == BUILTIN_RANGE_SETS["mit-default"]
    assert cal.motor("B").direction == -1


def test_shipped_emulated_file_is_the_default() -> None:
    cal = default_calibration()
    assert cal.robot == "emulated-minitaur"  # the built-in emulated robot's name (RobotConfig's default)
    assert cal.motor_names() == EMULATOR_ORDER
    # pybullet Minitaur: left-side motors are mirrored (docs/reference/minitaur_sim.md §3), no offsets by construction.
    assert [m.direction for m in cal.motors] == [-1, -1, -1, -1, 1, 1, 1, 1]
    assert all(m.offset == 0.0 for m in cal.motors)
    assert [m.can_id for m in cal.motors] == list(range(8, 16))
    assert cal.imu.roll_rate_bias == 0.0


def test_shipped_example_bench_file_shows_custom_ranges_and_rotated_imu() -> None:
    cal = shipped_calibration("example_bench.toml")
    assert cal.motor_names() == EMULATOR_ORDER
    assert cal.ranges_for("FR-L").v_max == 22.5
    assert cal.motor("FR-L").can_id == 20
    assert not cal.motor("FR-L").direction_verified
    assert cal.imu.swap_roll_pitch


@pytest.mark.parametrize("filename", ["emulated.toml", "example_bench.toml"])
def test_round_trip_of_shipped_files(tmp_path: Path, filename: str) -> None:
    cal = shipped_calibration(filename)
    written = save_calibration(cal, tmp_path / "copy.toml")
    again = load_calibration(written)
    assert again == cal
    # The written file is self-contained: the range sets it uses are spelt out.
    assert "[range_sets." in written.read_text(encoding="utf-8")


_names = st.lists(st.text("ABCDEFGHLR-", min_size=1, max_size=6), min_size=1, max_size=8, unique=True)


@settings(max_examples=40, deadline=None)
@given(
    names=_names,
    data=st.data(),
)
def test_round_trip_of_generated_calibrations(names: list[str], data: st.DataObject) -> None:
    ids = data.draw(st.lists(st.integers(1, 127), min_size=len(names), max_size=len(names), unique=True))
    motors = [
        MotorCalibration(
            name=name,
            can_id=can_id,
            direction=data.draw(st.sampled_from([1, -1])),
            offset=data.draw(st.floats(-12.5, 12.5)),
            range_set=data.draw(st.sampled_from(sorted(BUILTIN_RANGE_SETS))),
            direction_verified=data.draw(st.booleans()),
        )
        for name, can_id in zip(names, ids, strict=True)
    ]
    imu = ImuCalibration(
        swap_roll_pitch=data.draw(st.booleans()),
        roll_sign=data.draw(st.sampled_from([1, -1])),
        roll_offset=data.draw(st.floats(-0.35, 0.35)),
        pitch_rate_bias=data.draw(st.floats(-0.2, 0.2)),
    )
    base = parse_calibration(MINIMAL)
    cal = with_imu(with_motors(base, motors, provenance_now("generated")), imu, provenance_now("generated"))
    assert parse_calibration(dump_calibration(cal)) == cal


def test_with_motors_and_with_imu_update_only_their_provenance() -> None:
    base = parse_calibration(MINIMAL)
    record = provenance_now("reference-pose", notes="unit test")
    updated = with_motors(base, [base.motor("A").model_copy(update={"offset": 1.0})], record)
    assert updated.motor_names() == ["A"]
    assert updated.provenance.motors == record
    assert updated.provenance.imu == base.provenance.imu
    assert updated.provenance.method == "reference-pose"
    imu_record = provenance_now("rest-average")
    both = with_imu(updated, ImuCalibration(roll_offset=0.01), imu_record)
    assert both.provenance.imu == imu_record
    assert both.provenance.motors == record
    assert both.imu.roll_offset == 0.01


def test_joint_motor_conversion_is_inverse_and_follows_the_convention() -> None:
    motor = MotorCalibration(name="x", can_id=3, direction=-1, offset=0.7, range_set="ak80-9")
    assert motor.joint_from_motor(0.7) == 0.0
    assert motor.joint_from_motor(0.2) == pytest.approx(0.5)
    for q in (-1.0, 0.0, 0.3, math.pi / 2):
        assert motor.joint_from_motor(motor.motor_from_joint(q)) == pytest.approx(q)


def test_imu_correction_maps_axes_then_removes_offsets() -> None:
    imu = ImuCalibration(
        swap_roll_pitch=True, roll_sign=-1, roll_offset=0.01, pitch_offset=-0.02, roll_rate_bias=0.003
    )
    roll, pitch, roll_rate, pitch_rate = imu.correct(roll=0.1, pitch=0.2, roll_rate=0.5, pitch_rate=0.7)
    assert roll == pytest.approx(-0.2 - 0.01)
    assert pitch == pytest.approx(0.1 + 0.02)
    assert roll_rate == pytest.approx(-0.7 - 0.003)
    assert pitch_rate == pytest.approx(0.5)


# Each case: an edit to MINIMAL and the field path + words the error must contain.
INVALID_CASES = [
    (('format = "minitaur-hil-calibration"', 'format = "robot-config"'), "format", "not a minitaur-hil"),
    (('format = "minitaur-hil-calibration"\n', ""), "format", "missing"),
    (("version = 1", "version = 2"), "version", "upgrade minitaur-hil"),
    (("version = 1", "version = 0"), "version", "must be 1"),
    (('robot = "test"\n', ""), "robot", "missing"),
    (('robot = "test"', 'robot = "test"\nrobott = "x"'), "robott", "unknown field"),
    (("direction = 1", "direction = 0"), "motors[0].direction", "+1 or -1"),
    (("direction = -1", "direction = 2"), "motors[1].direction", "+1 or -1"),
    (("direction = 1", "direction = true"), "motors[0].direction", "+1 or -1"),
    (("direction = 1", 'direction = "up"'), "motors[0].direction", "+1 or -1"),
    (("can_id = 1", "can_id = 0"), "motors[0].can_id", "greater than or equal to 1"),
    (("can_id = 2", "can_id = 128"), "motors[1].can_id", "less than or equal to 127"),
    (("can_id = 2", "can_id = 2.5"), "motors[1].can_id", "integer"),
    (("can_id = 2", "can_id = 1"), "motors[1].can_id", "already used by 'A'"),
    (('name = "B"', 'name = "A"'), "motors[1].name", "appears twice"),
    (('range_set = "mit-default"', 'range_set = "ak99"'), "motors[0].range_set", "unknown range set"),
    (("offset = 0.5", "offset = 13.0"), "motors[0].offset", "outside the position range"),
    (("offset = 0.5", "offset = nan"), "motors[0].offset", "finite"),
    (("offset = 0.5", "offset = inf"), "motors[0].offset", "finite"),
    (("offset = 0.5", 'offset = "0.5rad"'), "motors[0].offset", "number"),
    (("offset = 0.5\n", ""), "motors[0].offset", "missing"),
    (("offset = 0.5", "ofset = 0.5"), "motors[0].ofset", "unknown field"),
    (
        ("created = 2026-12-13T10:00:00Z", "created = 2026-12-13T10:00:00"),
        "provenance.created",
        "time zone",
    ),
    (('method = "test"', 'method = ""'), "provenance.method", "at least 1 character"),
    (("[provenance.imu]", "[provenance.imus]"), "provenance.imu", "missing"),
    (
        ('robot = "test"', 'robot = "test"\n[imu]\nroll_offset = 0.5'),
        "imu.roll_offset",
        "re-mount the IMU",
    ),
    (
        ('robot = "test"', 'robot = "test"\n[imu]\npitch_rate_bias = -0.3'),
        "imu.pitch_rate_bias",
        "check the gyro",
    ),
    (('robot = "test"', 'robot = "test"\n[imu]\nroll_sign = 0'), "imu.roll_sign", "+1 or -1"),
    (
        (
            'robot = "test"',
            'robot = "test"\n[range_sets.mine]\np_min=1\np_max=-1\nv_min=-1\nv_max=1\nt_min=-1\nt_max=1',
        ),
        "range_sets.mine",
        "p_min (1.0) must be below p_max",
    ),
    (
        (
            'robot = "test"',
            'robot = "test"\n[range_sets.ak80-9]\np_min=-12.5\np_max=12.5\nv_min=-22\nv_max=22\nt_min=-18\nt_max=18',
        ),
        "range_sets",
        "differs from the built-in",
    ),
]


@pytest.mark.parametrize(
    ("edit", "field", "words"), INVALID_CASES, ids=[c[1] + ":" + c[2] for c in INVALID_CASES]
)
def test_each_validation_error_names_its_field(edit: tuple[str, str], field: str, words: str) -> None:
    text = _edit(MINIMAL, *edit)
    with pytest.raises(CalibrationError) as info:
        parse_calibration(text, source="bench.toml")
    message = str(info.value)
    assert message.startswith("bench.toml: ")
    assert re.search(rf"(^|[ ;]){re.escape(field)}[:\[.]", message), message
    assert words in message, message


def test_no_motors_is_an_error() -> None:
    text = MINIMAL[: MINIMAL.index("[[motors]]")]
    with pytest.raises(CalibrationError, match=r"motors: required field is missing"):
        parse_calibration(text)
    with pytest.raises(CalibrationError, match=r"motors: List should have at least 1 item"):
        parse_calibration(_edit(text, 'robot = "test"', 'robot = "test"\nmotors = []'))


def test_custom_range_set_is_used_for_the_offset_bound() -> None:
    text = _edit(
        MINIMAL,
        'robot = "test"',
        'robot = "test"\n[range_sets.small]\np_min=-1\np_max=1\nv_min=-1\nv_max=1\nt_min=-1\nt_max=1',
    )
    cal = parse_calibration(_edit(text, 'range_set = "mit-default"', 'range_set = "small"'))
    assert cal.ranges_for("A").p_max == 1.0
    with pytest.raises(CalibrationError, match=r"motors\[0\]\.offset: 1.5 rad lies outside .* 'small'"):
        parse_calibration(
            _edit(_edit(text, 'range_set = "mit-default"', 'range_set = "small"'), "0.5", "1.5")
        )


@pytest.mark.parametrize(
    ("content", "words"),
    [
        (MINIMAL[: len(MINIMAL) // 2], "not valid TOML"),
        (MINIMAL.replace("[[motors]]", "[[motors]", 1), "not valid TOML"),
        ("\x00\x01 binary", "not valid TOML"),
        ("", "format: required field is missing"),
    ],
    ids=["truncated", "broken-header", "binary", "empty"],
)
def test_corrupt_file_gives_a_clear_error(tmp_path: Path, content: str, words: str) -> None:
    path = tmp_path / "broken.toml"
    path.write_text(content, encoding="utf-8")
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    assert str(info.value).startswith(f"{path}: ")
    assert words in str(info.value)


def test_non_utf8_and_missing_files(tmp_path: Path) -> None:
    junk = tmp_path / "junk.toml"
    junk.write_bytes(b"\xff\xfe\x00garbage\x9c")
    with pytest.raises(CalibrationError, match="not a text"):
        load_calibration(junk)
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_calibration(tmp_path / "absent.toml")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path)


def test_save_refuses_shipped_files_and_existing_file(tmp_path: Path) -> None:
    cal = default_calibration()
    shipped = shipped_calibration_dir()
    assert shipped is not None
    for name in SHIPPED_FILES:
        before = (shipped / name).read_bytes()
        assert is_shipped_file(shipped / name)
        with pytest.raises(CalibrationError, match="shipped read-only calibration file"):
            save_calibration(cal, shipped / name, overwrite=True)
        assert (shipped / name).read_bytes() == before
    # A new file beside them is the user's own (docs/DESIGN.md: calibrate writes calibration/<robot>.toml).
    assert not is_shipped_file(shipped / "my_robot.toml")

    target = tmp_path / "robot.toml"
    save_calibration(cal, target)
    with pytest.raises(CalibrationError, match="exists"):
        save_calibration(cal, target)
    changed = with_imu(cal, ImuCalibration(roll_offset=0.02), provenance_now("rest-average"))
    save_calibration(changed, target, overwrite=True)
    assert load_calibration(target).imu.roll_offset == 0.02
    # Atomic write: no temporary files left beside the target.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.toml"]


def test_calibration_model_rejects_inconsistent_objects_too() -> None:
    cal = default_calibration()
    motors = [m.model_dump() for m in cal.motors]
    motors[3]["can_id"] = motors[0]["can_id"]
    with pytest.raises(ValueError, match=r"motors\[3\]\.can_id"):
        Calibration.model_validate({**cal.model_dump(), "motors": motors})
