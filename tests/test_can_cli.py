"""The drivers' CLI commands against the light rig (no robot configured)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from minitaur_hil.can.spec import kernel_has_can
from minitaur_hil.cli.main import app

runner = CliRunner()


def run(*args: str, input: str | None = None) -> tuple[int, str]:
    result = runner.invoke(app, list(args), input=input)
    return result.exit_code, result.output


def test_motors_status_once_lists_every_motor() -> None:
    code, out = run("motors", "status", "--once")
    assert code == 0, out
    for name in ("FL-L", "FL-R", "BL-L", "BL-R", "FR-L", "FR-R", "BR-L", "BR-R"):
        assert name in out
    assert "yes" in out and "missing 0" in out


def test_motors_status_live_for_a_short_while() -> None:
    code, out = run("motors", "status", "--duration-s", "0.3", "--rate-hz", "20")
    assert code == 0, out
    assert "BR-R" in out


def test_motors_scan_finds_the_configured_motors() -> None:
    code, out = run("motors", "scan", "--yes", "--first", "6", "--last", "17")
    assert code == 0, out
    assert out.count("│ configured") == 8 and "0x0f" in out and "no reply" not in out


def test_enable_asks_first_and_a_no_changes_nothing() -> None:
    code, out = run("motors", "enable", input="n\n")
    assert code == 1 and "Aborted" in out


def test_enable_holds_then_disables() -> None:
    code, out = run("motors", "enable", "--yes", "--hold-s", "0.2")
    assert code == 0, out
    assert "disabled" in out


def test_enable_reports_fault_trip_exit_3(monkeypatch: pytest.MonkeyPatch) -> None:
    from minitaur_hil.can import stand_rig

    original = stand_rig.StandRig.__init__

    def faulty(self: stand_rig.StandRig, *a: object, **kw: object) -> None:
        original(self, *a, **kw)  # type: ignore[arg-type]
        self.motors[3].faults.fault_code = 1  # over-temperature from the first reply on

    monkeypatch.setattr(stand_rig.StandRig, "__init__", faulty)
    code, out = run("motors", "enable", "--yes", "--hold-s", "1.0")
    assert code == 3, out
    assert "over-temperature" in out


def test_zero_one_motor_and_refuse_unknown_names() -> None:
    code, out = run("motors", "zero", "--yes", "-m", "FL-L", "--timeout-s", "3")
    assert code == 0, out
    assert "FL-L" in out
    assert "WRITES FLASH" in out and "SILENT" in out  # the reference's warnings, even with --yes
    code, out = run("motors", "zero", "--yes", "-m", "XX")
    assert code == 2 and "unknown motor" in out


def test_zero_asks_first() -> None:
    code, out = run("motors", "zero", input="n\n")
    assert code == 1 and "calibration pose" in out and "WRITES FLASH" in out


def test_disable() -> None:
    code, out = run("motors", "disable", "--damp-s", "0.05")
    assert code == 0 and "8 motors disabled" in out


def test_imu_status_once() -> None:
    code, out = run("imu", "status", "--once")
    assert code == 0, out
    assert "roll" in out and "pitch rate" in out and "yes" in out


def test_bus_monitor_decodes_through_the_dbc() -> None:
    code, out = run("bus", "monitor", "--duration-s", "0.6")
    assert code == 0, out
    for name in ("MIT_CMD_FL_L", "MIT_REPLY", "EulerAngles", "RateOfTurn"):
        assert name in out


@pytest.mark.parametrize(
    ("rate", "expect_code", "expect"),
    [
        (
            "100",
            0,
            "25.8%",
        ),  # 16 x 135 bits x 100 Hz = 21.6 % + IMU 100 Hz x (95 + 2 x 115 + 95 bits) = 4.2 %
        ("400", 0, "warning"),  # 86.4 % + 4.2 % = 90.6 %: above the 70 % ceiling
        ("1000", 1, "overloaded"),
    ],
)
def test_bus_budget(rate: str, expect_code: int, expect: str) -> None:
    code, out = run("bus", "budget", "--rate-hz", rate, "--imu-rate-hz", "100")
    assert code == expect_code, out
    assert expect in out


def test_bus_budget_numbers() -> None:
    code, out = run("bus", "budget", "--rate-hz", "100", "--imu-rate-hz", "0")
    assert code == 0
    assert "21.6%" in out and "2.16 ms" in out  # 16 x 135 bits = 2160 bits per cycle at 1 Mbit/s


def test_doctor_passes_against_the_device_models() -> None:
    code, out = run("doctor")
    assert code == 0, out
    assert "python-can" in out and "8/8 motors answered" in out


@pytest.mark.skipif(kernel_has_can()[0], reason="this kernel has AF_CAN")
def test_doctor_fails_on_an_unusable_bus() -> None:
    code, out = run("doctor", "--bus", "socketcan:vcan0")
    assert code == 1 and "FAIL" in out


def test_bad_bus_spec_is_exit_2() -> None:
    code, out = run("motors", "status", "--once", "--bus", "pcan:usb1")
    assert code == 2 and "expected one of" in out


def test_help_states_units_and_defaults() -> None:
    code, out = run("motors", "enable", "--help")
    assert code == 0
    assert "N·m/rad" in out and "default" in out


def test_robot_file_in_emulator_mode_uses_the_light_rig() -> None:
    from pathlib import Path

    example = Path(__file__).resolve().parent.parent / "examples" / "emulator_realtime.toml"
    if not example.is_file():
        pytest.skip("examples/emulator_realtime.toml not in this checkout")
    code, out = run("motors", "status", "--once", "--robot", str(example))
    assert code == 0, out
    assert "the built-in emulated robot as the light rig" in out


@pytest.mark.skipif(kernel_has_can()[0], reason="this kernel has AF_CAN")
def test_unopenable_bus_is_exit_2_with_the_reason() -> None:
    code, out = run("motors", "status", "--once", "--bus", "socketcan:vcan0")
    assert code == 2 and "no SocketCAN support" in out
