"""``minitaur-hil imu status``: the CAN IMU's roll, pitch, rates, sample time and staleness.

With no ``--robot`` and no ``--bus`` it reads the built-in emulated robot's IMU on the light rig. Exit codes: 0 ok, 1 no fresh
sample, 2 bad config or bus spec.
"""

import math
import time
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from rich.table import Table

    from minitaur_hil.can.imu import ImuCounters, ImuSample

from minitaur_hil.cli.common import BusOpt, DeviceRobotOpt, ExitCode, connected, fail, resolve


def sample_table(sample: "ImuSample", counters: "ImuCounters") -> "Table":
    """A rich table of one IMU sample (degrees and radians), its age and the frame counters."""
    from rich.table import Table

    table = Table(title="IMU")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    table.add_column("unit")
    rows = [
        ("roll", math.degrees(sample.roll), "deg"),
        ("pitch", math.degrees(sample.pitch), "deg"),
        ("roll rate", sample.roll_rate, "rad/s"),
        ("pitch rate", sample.pitch_rate, "rad/s"),
    ]
    for name, value, unit in rows:
        table.add_row(name, f"{value:+.3f}", unit)
    table.add_row("sample time", "-" if sample.t_sample is None else f"{sample.t_sample:.4f}", "s")
    table.add_row("age", "never" if sample.age_s == math.inf else f"{sample.age_s * 1e3:.1f}", "ms")
    table.add_row(
        "filter valid", {None: "unknown", True: "yes", False: "[red]no[/red]"}[sample.filter_valid], ""
    )
    table.add_row("fresh", "[green]yes[/green]" if sample.fresh else "[red]no[/red]", "")
    table.caption = (
        f"frames {counters.frames}  bad DLC {counters.bad_dlc}  device errors {counters.device_errors}"
    )
    return table


def status(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    duration_s: Annotated[
        float,
        typer.Option(min=0.0, help="How long to show the live view, in seconds (Ctrl-C stops)."),
    ] = 10.0,
    once: Annotated[
        bool, typer.Option("--once", help="Wait for one sample (up to 1 s), print it, exit.")
    ] = False,
) -> None:
    """Live view of roll, pitch (deg), roll and pitch rate (rad/s), sample time and age. Read-only."""
    from rich.console import Console
    from rich.live import Live

    from minitaur_hil.can.imu import Imu

    target = resolve(robot, bus)
    with connected(target) as conn:
        imu = Imu(target.imu, bus=conn.bus)
        shown = imu.latest()
        if once:
            t_end = time.monotonic() + 1.0
            while not shown.fresh and time.monotonic() < t_end:
                imu.poll(0.02)
                shown = imu.latest()
            Console().print(sample_table(shown, imu.counters))
        else:
            t_end = time.monotonic() + duration_s
            try:
                with Live(sample_table(shown, imu.counters), refresh_per_second=10) as live:
                    while time.monotonic() < t_end:
                        imu.poll(0.05)
                        shown = imu.latest()
                        live.update(sample_table(shown, imu.counters))
            except KeyboardInterrupt:
                pass
    # Judge the sample that was shown: printing a table on a busy machine can take longer than its freshness.
    if not shown.fresh:
        fail("no fresh IMU sample", ExitCode.FAILURE)


def register(app: typer.Typer) -> None:
    """Add the ``imu`` command group to the root app."""
    sub = typer.Typer(help="The CAN IMU (the light rig's when no robot is configured).", no_args_is_help=True)
    sub.command()(status)
    app.add_typer(sub, name="imu")
