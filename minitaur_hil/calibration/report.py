"""Rich tables of calibration results, refusals and files (what ``minitaur-hil calibrate`` prints)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from rich import box
from rich.console import Group, RenderableType
from rich.table import Table
from rich.text import Text

from minitaur_hil.calibration.imu import RestStatistics
from minitaur_hil.calibration.model import Calibration
from minitaur_hil.calibration.motors import MotorReading
from minitaur_hil.calibration.refusal import Problem
from minitaur_hil.can.stand_rig import ImuTruth, JointTruth


def refusal_table(problems: Sequence[Problem]) -> Table:
    """One row per reason to refuse."""
    table = Table(title="refused", title_style="bold red")
    for column in ("motor", "reason", "detail"):
        table.add_column(column)
    for problem in problems:
        table.add_row(problem.motor, problem.reason, problem.detail)
    return table


def motor_table(
    base: Calibration,
    new: Calibration,
    readings: Mapping[str, MotorReading],
    flipped: Sequence[str],
    hidden: Mapping[str, JointTruth] | None = None,
) -> Table:
    """The new motor entries beside the readings they came from and the values they replace.

    :param hidden: the light rig's hidden truth, shown for comparison (emulated runs only).
    """
    table = Table(title="motor calibration", box=box.SIMPLE_HEAD)
    columns = ["motor", "ID", "raw", "σ mrad", "offset", "was", "direction"]
    if hidden is not None:
        columns.append("truth")
    for column in columns:
        table.add_column(
            column, justify="left" if column in ("motor", "direction") else "right", no_wrap=True
        )
    table.caption = "angles in rad; raw = motor reading at the reference pose"
    for motor in new.motors:
        reading = readings.get(motor.name)
        if motor.name in flipped:
            state = "[red]flipped[/red]"
        else:
            state = "checked" if motor.direction_verified else "assumed"
        row = [
            motor.name,
            f"{motor.can_id:#04x}",
            f"{reading.mean:+.4f}" if reading is not None else "-",
            f"{reading.std * 1e3:.2f}" if reading is not None else "-",
            f"{motor.offset:+.4f}",
            f"{base.motor(motor.name).offset:+.4f}",
            f"{motor.direction:+d} {state}",
        ]
        if hidden is not None:
            row.append(f"{hidden[motor.name].encoder_offset:+.4f}")
        table.add_row(*row)
    return table


def imu_table(cal: Calibration, stats: RestStatistics, truth: ImuTruth | None = None) -> Table:
    """The new IMU corrections with the scatter they were measured under."""
    table = Table(title=f"IMU calibration ({stats.samples} samples)")
    for column in ("quantity", "value", "unit", "std at rest", *(["rig truth"] if truth is not None else [])):
        table.add_column(column, justify="left" if column in ("quantity", "unit") else "right")
    imu = cal.imu
    rows = [
        ("roll offset", imu.roll_offset, "rad", stats.roll_std, truth.roll_offset if truth else 0.0),
        ("pitch offset", imu.pitch_offset, "rad", stats.pitch_std, truth.pitch_offset if truth else 0.0),
        (
            "roll rate bias",
            imu.roll_rate_bias,
            "rad/s",
            stats.roll_rate_std,
            truth.roll_rate_bias if truth else 0.0,
        ),
        (
            "pitch rate bias",
            imu.pitch_rate_bias,
            "rad/s",
            stats.pitch_rate_std,
            truth.pitch_rate_bias if truth else 0.0,
        ),
    ]
    for name, value, unit, std, true_value in rows:
        row = [name, f"{value:+.5f}", unit, f"{std:.5f}"]
        if truth is not None:
            row.append(f"{true_value:+.5f}")
        table.add_row(*row)
    return table


def calibration_view(cal: Calibration, title: str) -> RenderableType:
    """A whole file: motors, IMU corrections and provenance."""
    table = Table(title=f"{title}: robot {cal.robot!r}, format version {cal.version}")
    for column in ("motor", "CAN ID", "direction", "offset (rad)", "range set", "checked"):
        table.add_column(column)
    for m in cal.motors:
        checked = "yes" if m.direction_verified else "no"
        table.add_row(
            m.name, f"{m.can_id:#04x}", f"{m.direction:+d}", f"{m.offset:+.4f}", m.range_set, checked
        )
    imu = cal.imu
    imu_line = (
        f"IMU: roll offset {imu.roll_offset:+.5f} rad, pitch offset {imu.pitch_offset:+.5f} rad, gyro bias "
        f"{imu.roll_rate_bias:+.5f} / {imu.pitch_rate_bias:+.5f} rad/s, swap roll/pitch {imu.swap_roll_pitch}, "
        f"signs {imu.roll_sign:+d} / {imu.pitch_sign:+d}"
    )
    lines = [imu_line]
    p = cal.provenance
    for label, record in (("file", p), ("motors", p.motors), ("imu", p.imu)):
        lines.append(f"{label}: {record.method} at {record.created.isoformat()} by {record.tool_version}")
        if record.notes:
            lines.append(f"  {record.notes}")
    return Group(table, *(Text(line) for line in lines))
