"""``minitaur-hil calibrate motors | imu | show`` through the root app, scripted (flags) and interactive
(answers on stdin), against the light rig's device models."""

from __future__ import annotations

import math
import random
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from minitaur_hil.calibration.apply import apply_to_motor_configs
from minitaur_hil.calibration.model import default_calibration, load_calibration, shipped_calibration_dir
from minitaur_hil.can.stand_rig import RigSettings, StandRig
from minitaur_hil.cli.main import app

runner = CliRunner()
BASE = default_calibration()
FAST = ["--motion-s", "0.2", "--samples", "20", "--reply-timeout-ms", "100"]
BENCH_ROBOT = Path(__file__).resolve().parent.parent / "examples" / "bench_robot.toml"


def _demo_offsets(seed: int) -> dict[str, float]:
    """The offsets ``--demo-seed`` hides (the CLI draws one per motor, in file order)."""
    rng = random.Random(seed)
    return {m.name: round(rng.uniform(-0.5, 0.5), 4) for m in BASE.motors}


def test_scripted_motor_calibration_recovers_hidden_offsets_and_a_flip(tmp_path: Path) -> None:
    out = tmp_path / "robot.toml"
    result = runner.invoke(
        app,
        ["calibrate", "motors", "-o", str(out), "--yes", "--demo-seed", "7", "--demo-flip", "FR-R", *FAST],
    )
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output
    cal = load_calibration(out)
    hidden = _demo_offsets(7)
    for motor in cal.motors:
        assert motor.offset == pytest.approx(hidden[motor.name], abs=0.01)
        assert motor.direction_verified
        expected = (
            -BASE.motor(motor.name).direction if motor.name == "FR-R" else BASE.motor(motor.name).direction
        )
        assert motor.direction == expected
    assert "flipped" in result.output


def test_interactive_motor_calibration_asks_before_posing_and_moving(tmp_path: Path) -> None:
    out = tmp_path / "robot.toml"
    result = runner.invoke(app, ["calibrate", "motors", "-o", str(out), *FAST], input="y\ny\n")
    assert result.exit_code == 0, result.output
    assert "reference pose" in result.output and "hands clear?" in result.output
    for motor, before in zip(load_calibration(out).motors, BASE.motors, strict=True):
        assert motor.offset == pytest.approx(before.offset, abs=0.01)
        assert (motor.direction, motor.can_id, motor.direction_verified) == (
            before.direction,
            before.can_id,
            True,
        )


def test_declining_the_pose_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "robot.toml"
    result = runner.invoke(app, ["calibrate", "motors", "-o", str(out)], input="n\n")
    assert result.exit_code == 1
    assert not out.exists()


def test_declining_the_motion_writes_unverified_directions(tmp_path: Path) -> None:
    out = tmp_path / "robot.toml"
    result = runner.invoke(app, ["calibrate", "motors", "-o", str(out), *FAST], input="y\nn\n")
    assert result.exit_code == 0, result.output
    cal = load_calibration(out)
    assert not any(m.direction_verified for m in cal.motors)
    assert cal.provenance.motors.method == "reference-pose"


def test_refuses_shipped_outputs_and_unreadable_existing_ones_before_touching_motors(tmp_path: Path) -> None:
    out = tmp_path / "robot.toml"
    out.write_text("keep me", encoding="utf-8")
    result = runner.invoke(app, ["calibrate", "motors", "-o", str(out), "--yes"])
    assert result.exit_code == 2  # an existing output is the starting point, and this one is not TOML
    assert "not valid TOML" in result.output
    assert out.read_text(encoding="utf-8") == "keep me"
    shipped = shipped_calibration_dir()
    assert shipped is not None
    before = (shipped / "emulated.toml").read_bytes()
    for command in ("motors", "imu"):
        result = runner.invoke(
            app, ["calibrate", command, "-o", str(shipped / "emulated.toml"), "--force", "--yes"]
        )
        assert result.exit_code == 2
        assert "shipped read-only calibration file" in result.output
    assert (shipped / "emulated.toml").read_bytes() == before


def test_existing_output_from_another_file_needs_force(tmp_path: Path) -> None:
    shipped = shipped_calibration_dir()
    assert shipped is not None
    out = tmp_path / "robot.toml"
    out.write_bytes((shipped / "emulated.toml").read_bytes())
    args = ["calibrate", "imu", "-o", str(out), "--from", str(shipped / "example_bench.toml"), "--yes"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "--force" in result.output
    assert out.read_bytes() == (shipped / "emulated.toml").read_bytes()


def test_declining_an_in_place_update_writes_nothing(tmp_path: Path) -> None:
    shipped = shipped_calibration_dir()
    assert shipped is not None
    out = tmp_path / "robot.toml"
    out.write_bytes((shipped / "emulated.toml").read_bytes())
    result = runner.invoke(app, ["calibrate", "imu", "-o", str(out)], input="n\n")
    assert result.exit_code == 1
    assert "update its IMU section in place?" in result.output
    assert out.read_bytes() == (shipped / "emulated.toml").read_bytes()


def test_yes_on_a_real_bus_needs_no_direction_check(tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["calibrate", "motors", "-o", str(tmp_path / "x.toml"), "--bus", "virtual:nobody-here", "--yes"]
    )
    assert result.exit_code == 2
    assert "--no-direction-check" in result.output


def test_a_bus_that_cannot_be_opened_is_a_usage_error(tmp_path: Path) -> None:
    out = tmp_path / "x.toml"
    args = [
        "calibrate",
        "motors",
        "-o",
        str(out),
        "--bus",
        "socketcan:nosuchcan7",
        "--yes",
        "--no-direction-check",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "cannot open the bus" in result.output
    assert not out.exists()


def test_bad_inputs_are_usage_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('format = "minitaur-hil-calibration"\nversion = 9\n', encoding="utf-8")
    result = runner.invoke(
        app, ["calibrate", "motors", "-o", str(tmp_path / "x.toml"), "--from", str(bad), "--yes"]
    )
    assert result.exit_code == 2
    assert "version" in result.output
    result = runner.invoke(
        app, ["calibrate", "motors", "-o", str(tmp_path / "x.toml"), "--demo-flip", "TAIL", "--yes"]
    )
    assert result.exit_code == 2
    assert "TAIL" in result.output


@pytest.mark.skipif(not BENCH_ROBOT.is_file(), reason="examples/bench_robot.toml not in this checkout")
def test_robot_file_on_a_bus_with_an_operator_watching(tmp_path: Path) -> None:
    """The hardware path: robot file + its calibration as the base, a bus, and a person answering prompts."""
    from minitaur_hil.config import load_robot_config

    robot = load_robot_config(BENCH_ROBOT)
    assert robot.calibration is not None
    base = load_calibration(robot.calibration)
    configs = apply_to_motor_configs(base, robot.motors)
    hidden = {m.name: 0.1 * (i - 3) for i, m in enumerate(base.motors)}
    with StandRig(RigSettings(motors=configs, imu=robot.imu)) as rig:
        for motor in base.motors:
            flip = -1 if motor.name == "FR-L" else 1
            rig.set_joint(motor.name, direction=flip * motor.direction, encoder_offset=hidden[motor.name])
        rig.pose(math.pi / 2)
        # Pose confirmed, motion confirmed, then what the operator sees for each motor in turn.
        answers = ["y", "y", *("opposite" if m.name == "FR-L" else "yes" for m in base.motors)]
        out = tmp_path / "bench.toml"
        result = runner.invoke(
            app,
            [
                "calibrate",
                "motors",
                "--robot",
                str(BENCH_ROBOT),
                "--bus",
                rig.spec,
                "-o",
                str(out),
                *FAST,
            ],
            input="\n".join(answers) + "\n",
        )
        assert result.exit_code == 0, result.output
        assert not any(rig.enabled().values())
    assert "Watch FR-L" in result.output and "Did FR-L's upper link move as described" in result.output
    cal = load_calibration(out)
    assert cal.robot == base.robot
    assert cal.motor("FR-L").can_id == 20 and cal.ranges_for("FR-L").v_max == 22.5
    assert cal.motor("FR-L").direction == -base.motor("FR-L").direction
    for motor in cal.motors:
        assert motor.offset == pytest.approx(hidden[motor.name], abs=0.01)
    assert cal.imu == base.imu


def test_scripted_imu_calibration_recovers_hidden_bias(tmp_path: Path) -> None:
    out = tmp_path / "robot.toml"
    result = runner.invoke(
        app, ["calibrate", "imu", "-o", str(out), "--yes", "--demo-seed", "3", "--duration", "1"]
    )
    assert result.exit_code == 0, result.output
    rng = random.Random(3)
    roll, pitch = rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03)
    roll_rate, pitch_rate = rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)
    imu = load_calibration(out).imu
    assert imu.roll_rate_bias == pytest.approx(roll_rate, abs=0.005)
    assert imu.pitch_rate_bias == pytest.approx(pitch_rate, abs=0.005)
    assert imu.roll_offset == pytest.approx(roll, abs=0.002)
    assert imu.pitch_offset == pytest.approx(pitch, abs=0.002)


def test_motors_then_imu_on_one_output_updates_it_in_place(tmp_path: Path) -> None:
    """The README's first calibration: two commands, one file, no --force."""
    out = tmp_path / "robot.toml"
    first = runner.invoke(
        app,
        ["calibrate", "motors", "-o", str(out), "--yes", "--demo-seed", "1", "--no-direction-check", *FAST],
    )
    assert first.exit_code == 0, first.output
    motors_before = load_calibration(out).motors
    result = runner.invoke(app, ["calibrate", "imu", "-o", str(out), "--duration", "0.6"], input="y\ny\n")
    assert result.exit_code == 0, result.output
    assert "update its IMU section in place?" in result.output
    cal = load_calibration(out)
    assert cal.motors == motors_before
    assert cal.provenance.imu.method == "rest-average"
    assert cal.provenance.motors.method == "reference-pose"


def test_imu_calibration_refuses_motion(tmp_path: Path) -> None:
    out = tmp_path / "robot.toml"
    result = runner.invoke(
        app, ["calibrate", "imu", "-o", str(out), "--yes", "--demo-wobble-deg", "1", "--duration", "0.6"]
    )
    assert result.exit_code == 1
    assert "moving" in result.output and "nothing was written" in result.output
    assert not out.exists()


def test_show_validates_and_prints(tmp_path: Path) -> None:
    shipped = shipped_calibration_dir()
    assert shipped is not None
    result = runner.invoke(app, ["calibrate", "show", str(shipped / "example_bench.toml")])
    assert result.exit_code == 0, result.output
    assert "FR-L" in result.output and "0x14" in result.output and "ak80-6-v1_1" in result.output
    broken = tmp_path / "broken.toml"
    broken.write_text(
        (shipped / "emulated.toml").read_text(encoding="utf-8").replace("direction = 1", "direction = 0", 1)
    )
    result = runner.invoke(app, ["calibrate", "show", str(broken)])
    assert result.exit_code == 2
    assert "motors[4].direction" in result.output


def _flat(text: str) -> str:
    """Help text without the box drawing and line wrapping of the terminal width."""
    return " ".join(text.replace("│", " ").split())


def test_help_states_units_and_defaults() -> None:
    wide = {"COLUMNS": "200"}  # one line per option: the unit and the default stand next to each other
    result = runner.invoke(app, ["calibrate", "motors", "--help"], env=wide)
    assert result.exit_code == 0
    text = _flat(result.output)
    for words in (
        "N·m/rad. [default: 2.0]",
        "degrees of joint angle. [default: 6.0]",
        "rad (π/2 ≈ 1.5708",
        "--output",
    ):
        assert words in text, words
    assert "--yes" in text and "direction-check" in text
    # the numbered steps are a list, one step per line (issue 16.8: they ran together on one line)
    steps = [line.strip() for line in result.output.splitlines() if line.strip()[:2] in ("1 ", "2 ", "3 ")]
    assert [s[:1] for s in steps] == ["1", "2", "3"], steps
    result = runner.invoke(app, ["calibrate", "imu", "--help"], env=wide)
    text = _flat(result.output)
    assert "at rest, s. [default: 5.0]" in text and "--duration" in text


# -- issue 25: a calibration that cannot be applied to the robot is a configuration error ------------------


def _robot_with_calibration(tmp_path: Path, name: str, edit: tuple[str, str] = ("", "")) -> Path:
    """An emulated robot file named ``name`` whose calibration is the shipped emulated one with ``edit``."""
    shipped = shipped_calibration_dir()
    assert shipped is not None
    text = (shipped / "emulated.toml").read_text(encoding="utf-8")
    text = re.sub(r"^robot = .*$", f'robot = "{name}"', text, count=1, flags=re.MULTILINE)
    if edit[0]:
        assert edit[0] in text
        text = text.replace(*edit, 1)
    (tmp_path / "cal.toml").write_text(text, encoding="utf-8")
    robot = tmp_path / "robot.toml"
    robot.write_text(f'name = "{name}"\ncalibration = "cal.toml"\n', encoding="utf-8")
    return robot


@pytest.mark.parametrize(
    "command",
    [
        ["calibrate", "motors", "--no-direction-check"],
        ["calibrate", "imu"],
        ["motors", "enable", "--hold-s", "0.1"],
    ],
)
def test_a_calibration_moving_a_motor_onto_an_imu_id_is_exit_2(tmp_path: Path, command: list[str]) -> None:
    robot = _robot_with_calibration(tmp_path, "emulated-minitaur", ("can_id = 12\n", "can_id = 5\n"))
    output = ["-o", str(tmp_path / "out.toml")] if command[0] == "calibrate" else []
    result = runner.invoke(app, [*command, "--robot", str(robot), *output, "--yes"])
    assert result.exit_code == 2, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    assert "motor FR-L on CAN ID 0x05 (5)" in _flat(result.output) and "IMU" in result.output
    assert not (tmp_path / "out.toml").exists()


def test_a_calibration_of_another_robot_is_exit_2_naming_both(tmp_path: Path) -> None:
    robot = _robot_with_calibration(tmp_path, "mine")
    text = (tmp_path / "cal.toml").read_text(encoding="utf-8")
    (tmp_path / "cal.toml").write_text(
        text.replace('robot = "mine"', 'robot = "someone-elses"'), encoding="utf-8"
    )
    for command in (
        ["motors", "enable", "--hold-s", "0.1"],
        ["calibrate", "imu", "-o", str(tmp_path / "o.toml")],
    ):
        result = runner.invoke(app, [*command, "--robot", str(robot), "--yes"])
        assert result.exit_code == 2, result.output
        flat = _flat(result.output)
        assert "'someone-elses', not of 'mine'" in flat and "set robot = 'mine'" in flat
    assert not (tmp_path / "o.toml").exists()


def test_an_emulated_robot_file_calibrates_under_its_own_name(tmp_path: Path) -> None:
    """Starting from the shipped emulated calibration, what is written names the robot that was calibrated,
    so the next command on that robot accepts it."""
    robot = tmp_path / "emu.toml"
    robot.write_text('name = "my-emu"\ncalibration = "my-emu-cal.toml"\n', encoding="utf-8")
    out = tmp_path / "my-emu-cal.toml"
    result = runner.invoke(
        app,
        [
            "calibrate",
            "motors",
            "--robot",
            str(robot),
            "-o",
            str(out),
            "--yes",
            "--no-direction-check",
            *FAST,
        ],
    )
    assert result.exit_code == 0, result.output
    assert load_calibration(out).robot == "my-emu"
    result = runner.invoke(
        app, ["calibrate", "imu", "--robot", str(robot), "-o", str(out), "--yes", "--duration", "0.5"]
    )
    assert result.exit_code == 0, result.output
    assert load_calibration(out).robot == "my-emu"
