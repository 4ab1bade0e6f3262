"""``minitaur-hil motors scan | status | enable | disable | zero``: the MIT-mode motors on the CAN bus.

With no ``--robot`` and no ``--bus`` the commands talk to the built-in emulated robot as the light rig (device
models on a virtual bus), so they can be tried on any machine. Exit codes: 0 ok, 1 a motor did not answer or
confirm, 2 bad config or bus spec, 3 a motor reported a fault while enabled.
"""

import time
from typing import TYPE_CHECKING, Annotated

import typer

from minitaur_hil.cli.common import (
    BusOpt,
    DeviceRobotOpt,
    ExitCode,
    YesOpt,
    connected,
    fail,
    reply_timeout_option,
    resolve,
)

if TYPE_CHECKING:
    from rich.table import Table

    from minitaur_hil.can.motor_bus import MotorBusStats, MotorState

ReplyTimeoutOpt = Annotated[float, reply_timeout_option()]


def state_table(
    states: "list[MotorState]", stats: "MotorBusStats | None" = None, title: str = "motors"
) -> "Table":
    """A rich table of motor states (q rad, q̇ rad/s, τ N·m, °C, fault, reply age ms)."""
    from rich.table import Table

    table = Table(title=title)
    for col in ("motor", "q (rad)", "q̇ (rad/s)", "τ (N·m)", "temp (°C)", "fault", "age (ms)", "fresh"):
        table.add_column(col, justify="left" if col in ("motor", "fault") else "right")
    for s in states:
        age = "never" if s.age_s == float("inf") else f"{s.age_s * 1e3:.1f}"
        temp = "-" if s.temperature is None else f"{s.temperature:.0f}"
        fault = s.fault_name if s.fault else "ok"
        table.add_row(
            s.name,
            f"{s.q:+.4f}",
            f"{s.qd:+.3f}",
            f"{s.tau:+.3f}",
            temp,
            f"[red]{fault}[/red]" if s.fault else fault,
            age,
            "[green]yes[/green]" if s.fresh else "[red]no[/red]",
        )
    if stats is not None:
        table.caption = (
            f"cycles {stats.cycles}  missing {stats.missing}  late {stats.late}  "
            f"bad frames {stats.bad_input()}  round trip {stats.last_round_trip_s * 1e3:.2f} ms"
        )
    return table


def scan(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    first: Annotated[int, typer.Option(min=0, max=127, help="First CAN ID to probe.")] = 1,
    last: Annotated[int, typer.Option(min=0, max=127, help="Last CAN ID to probe.")] = 32,
    reply_timeout_ms: ReplyTimeoutOpt = 20.0,
    yes: YesOpt = False,
) -> None:
    """Probe CAN IDs FIRST..LAST with a zero-gain (limp) command and list every motor that answers.

    An enabled motor that receives the probe goes limp. Exit 1 if a configured motor did not answer.
    """
    from rich.console import Console
    from rich.table import Table

    from minitaur_hil.can.probe import scan_ids

    target = resolve(robot, bus)
    if not yes:
        typer.confirm(
            f"Send limp commands to CAN IDs {first}..{last}? Enabled motors will go limp.", abort=True
        )
    configured = {m.can_id: m for m in target.motors}
    ranges = {can_id: m.ranges for can_id, m in configured.items()}
    with connected(target) as conn:
        found = scan_ids(
            conn.bus, range(first, last + 1), ranges=ranges, reply_timeout_s=reply_timeout_ms / 1e3
        )
    table = Table(title=f"motor scan {first}..{last}")
    for col in ("CAN ID", "name", "reply ID", "DLC", "position (rad, motor side)", "status"):
        table.add_column(col)
    missing = []
    for can_id in sorted(set(found) | {i for i in configured if first <= i <= last}):
        name = configured[can_id].name if can_id in configured else "-"
        if can_id in found:
            reply = found[can_id]
            table.add_row(
                f"{can_id:#04x}",
                name,
                f"{reply.reply_id:#05x}",
                str(reply.dlc),
                f"{reply.position:+.4f}",
                "[green]configured[/green]" if can_id in configured else "[yellow]not configured[/yellow]",
            )
        else:
            missing.append(name)
            table.add_row(f"{can_id:#04x}", name, "-", "-", "-", "[red]no reply[/red]")
    Console().print(table)
    if missing:
        fail(f"no reply from configured motor(s) {missing}", ExitCode.FAILURE)


def status(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    duration_s: Annotated[
        float,
        typer.Option(min=0.0, help="How long to show the live table, in seconds (Ctrl-C stops)."),
    ] = 10.0,
    rate_hz: Annotated[float, typer.Option(min=0.5, max=500.0, help="Poll rate, Hz.")] = 20.0,
    once: Annotated[bool, typer.Option("--once", help="Print one table and exit.")] = False,
    reply_timeout_ms: ReplyTimeoutOpt = 20.0,
) -> None:
    """Live table of q, q̇, τ, temperature, fault and reply age of every motor.

    Reads the state by sending zero-gain (limp) commands: use it while the motors are disabled or idle.
    Exit 1 if a motor never replied.
    """
    from rich.console import Console
    from rich.live import Live

    from minitaur_hil.can.motor_bus import MotorCommand

    target = resolve(robot, bus)
    with connected(target) as conn, conn.motor_bus(reply_timeout_ms / 1e3) as mb:
        limp = [MotorCommand.limp()] * len(target.motors)
        states = mb.cycle(limp)
        if once:
            Console().print(state_table(states, mb.stats))
        else:
            t_end = time.monotonic() + duration_s
            try:
                with Live(state_table(states, mb.stats), refresh_per_second=min(rate_hz, 10.0)) as live:
                    while time.monotonic() < t_end:
                        time.sleep(1.0 / rate_hz)
                        states = mb.cycle(limp)
                        live.update(state_table(states, mb.stats))
            except KeyboardInterrupt:
                pass
    never = [s.name for s in states if s.age_s == float("inf")]
    if never:
        fail(f"no reply from {never}", ExitCode.FAILURE)


def enable(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    hold_s: Annotated[
        float,
        typer.Option(min=0.0, help="Hold the pose this long, in seconds, then disable again."),
    ] = 3.0,
    kp: Annotated[float, typer.Option(min=0.0, max=50.0, help="Holding stiffness, N·m/rad.")] = 2.0,
    kd: Annotated[float, typer.Option(min=0.0, max=5.0, help="Holding damping, N·m·s/rad.")] = 0.1,
    rate_hz: Annotated[
        float,
        typer.Option(
            min=50.0,
            max=1000.0,
            help="Bus rate while holding, Hz (the motors' watchdog needs > 40 Hz).",
        ),
    ] = 200.0,
    reply_timeout_ms: ReplyTimeoutOpt = 20.0,
    yes: YesOpt = False,
) -> None:
    """Enable the motors (limp command, fresh reply, enter motor mode), hold the current pose, disable.

    The motors are always disabled again on exit (also on Ctrl-C). Exit 1 if a motor does not confirm,
    3 if a motor reports a fault while enabled.
    """
    from rich.console import Console
    from rich.live import Live

    from minitaur_hil.can.motor_bus import MotorBusError
    from minitaur_hil.can.probe import hold_pose

    target = resolve(robot, bus)
    if not yes:
        typer.confirm(
            f"Enable {len(target.motors)} motors and hold the current pose (kp={kp}, kd={kd}) "
            f"for {hold_s} s?",
            abort=True,
        )
    with connected(target) as conn, conn.motor_bus(reply_timeout_ms / 1e3) as mb:
        try:
            with Live(state_table(mb.states(), mb.stats, "enabled"), refresh_per_second=10) as live:
                result = hold_pose(
                    mb,
                    kp=kp,
                    kd=kd,
                    duration_s=hold_s,
                    rate_hz=rate_hz,
                    on_cycle=lambda states: live.update(state_table(states, mb.stats, "enabled")),
                )
        except MotorBusError as err:
            fail(str(err), ExitCode.FAILURE)
        Console().print(state_table(mb.states(), mb.stats, "disabled"))
    if result.faults:
        fail(f"fault while enabled: {result.faults}; motors disabled", ExitCode.STOPPED)
    if result.unconfirmed:
        fail(f"{result.unconfirmed} did not confirm the exit from motor mode", ExitCode.FAILURE)


def disable(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    kd: Annotated[float, typer.Option(min=0.0, max=5.0, help="Damping first, N·m·s/rad.")] = 0.5,
    damp_s: Annotated[
        float,
        typer.Option(min=0.0, max=10.0, help="How long to damp before the exit, in seconds."),
    ] = 0.5,
    reply_timeout_ms: ReplyTimeoutOpt = 20.0,
) -> None:
    """Damping (kp = 0), a physical-zero command, then exit motor mode. Exit 1 if a motor does not confirm."""
    target = resolve(robot, bus)
    with connected(target) as conn, conn.motor_bus(reply_timeout_ms / 1e3) as mb:
        unconfirmed = mb.disable(kd=kd, damp_s=damp_s)
    if unconfirmed:
        fail(f"{unconfirmed} did not confirm the exit from motor mode", ExitCode.FAILURE)
    typer.secho(f"{len(target.motors)} motors disabled", fg=typer.colors.GREEN)


def zero(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    motor: Annotated[
        list[str] | None,
        typer.Option("--motor", "-m", help="Motor name to zero (repeat for several). Default: all."),
    ] = None,
    timeout_s: Annotated[
        float,
        typer.Option(
            min=0.1,
            max=30.0,
            help="How long to wait for each motor to come back after its flash write, seconds.",
        ),
    ] = 3.0,
    tolerance_rad: Annotated[
        float,
        typer.Option(min=0.0, max=0.5, help="Largest |position| accepted after zeroing, rad."),
    ] = 0.02,
    reply_timeout_ms: ReplyTimeoutOpt = 20.0,
    yes: YesOpt = False,
) -> None:
    """Set the motors' current position as their zero (firmware set-zero), then verify it.

    Only while disabled, with every motor answering, fault-free and still; the warnings (flash write, the
    motor's silence afterwards, stale calibration offsets) are shown before anything is sent. Exit 1 if a
    check fails, the operator declines or a motor does not verify.
    """
    from rich.console import Console
    from rich.table import Table

    from minitaur_hil.calibration.refusal import CalibrationRefusedError
    from minitaur_hil.calibration.zeroing import ZERO_WARNINGS, ZeroSettings, safe_zero

    target = resolve(robot, bus)
    names = motor or [m.name for m in target.motors]
    unknown = [n for n in names if n not in {m.name for m in target.motors}]
    if unknown:
        fail(f"unknown motor(s) {unknown}; configured: {[m.name for m in target.motors]}", ExitCode.USAGE)

    def confirm(message: str) -> bool:
        if yes:
            typer.echo("\n".join(ZERO_WARNINGS))
            return True
        return typer.confirm(f"{message}\nThe robot must be in its calibration pose.", default=False)

    with connected(target) as conn, conn.motor_bus(reply_timeout_ms / 1e3) as mb:
        try:
            reports = safe_zero(
                mb,
                names,
                confirm=confirm,
                settings=ZeroSettings(timeout_s=timeout_s, tolerance_rad=tolerance_rad),
            )
        except CalibrationRefusedError as err:
            fail(str(err), ExitCode.FAILURE)
    table = Table(title="zeroed")
    table.add_column("motor")
    table.add_column("raw before (rad)", justify="right")
    table.add_column("after zero (rad)", justify="right")
    table.add_column("verified")
    for r in reports:
        table.add_row(r.name, f"{r.before:+.5f}", f"{r.after:+.5f}", "yes" if r.verified else "NO")
    Console().print(table)


def register(app: typer.Typer) -> None:
    """Add the ``motors`` command group to the root app."""
    sub = typer.Typer(
        help="MIT-mode motors on the CAN bus (the light rig when no robot is configured).",
        no_args_is_help=True,
    )
    for fn in (scan, status, enable, disable, zero):
        sub.command()(fn)
    app.add_typer(sub, name="motors")
