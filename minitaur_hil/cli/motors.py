"""``minitaur-hil motors scan | status | enable | disable | zero``: the MIT-mode motors on the CAN bus.

With no ``--robot`` and no ``--bus`` the commands talk to the built-in device models, so they can be tried
on any machine. Exit codes: 0 ok, 1 a motor did not answer or confirm, 2 bad config or bus spec, 3 a motor
reported a fault while enabled.
"""

import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from rich.table import Table

    from minitaur_hil.can.motor_bus import MotorBus, MotorBusStats, MotorState
    from minitaur_hil.can.session import CanTarget, Connection

RobotOpt = Annotated[
    Path | None,
    typer.Option(
        "--robot",
        help="Robot TOML file (its [bus] and [[motors]]). Default: none, i.e. the "
        "built-in device models on a virtual bus.",
        exists=True,
        dir_okay=False,
    ),
]
BusOpt = Annotated[
    str | None,
    typer.Option(
        "--bus",
        envvar="MINITAUR_HIL_BUS",
        help="Bus spec, overrides the robot file: "
        "virtual:NAME, socketcan:can0, socketcand:127.0.0.1:PORT. Default: from --robot, else the "
        "device models.",
    ),
]
ReplyTimeoutOpt = Annotated[
    float,
    typer.Option(
        "--reply-timeout-ms",
        min=0.1,
        max=1000.0,
        help="Deadline for all replies of one bus cycle, in milliseconds (default 20).",
    ),
]
YesOpt = Annotated[bool, typer.Option("--yes", "-y", help="Do not ask for confirmation.")]


def _target(robot: Path | None, bus: str | None) -> "CanTarget":
    """Resolve the target (with the robot file's calibration applied) or exit 2 with the reason."""
    import dataclasses

    from minitaur_hil.calibration.apply import apply_to_motor_configs
    from minitaur_hil.calibration.model import CalibrationError, load_calibration
    from minitaur_hil.can.session import resolve_target
    from minitaur_hil.can.spec import BusSpecError
    from minitaur_hil.config import RobotConfigError, load_robot_config

    try:
        target = resolve_target(robot, bus)
        if robot is not None:
            calibration = load_robot_config(robot).calibration
            if calibration is not None:
                motors = apply_to_motor_configs(load_calibration(calibration), target.motors)
                target = dataclasses.replace(target, motors=motors)
    except (RobotConfigError, BusSpecError, CalibrationError) as err:
        typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    return target


@contextmanager
def _connect(target: "CanTarget") -> Iterator["Connection"]:
    """Open the target's bus (starting the device models for the demo); a bus that cannot open is exit 2."""
    from minitaur_hil.can.session import connect
    from minitaur_hil.can.spec import BusSpecError

    typer.secho(target.description, fg=typer.colors.CYAN, err=True)
    try:
        cm = connect(target)
        conn = cm.__enter__()
    except (BusSpecError, OSError) as err:
        typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
        raise typer.Exit(2) from None
    try:
        yield conn
    except BaseException as exc:
        if not cm.__exit__(type(exc), exc, exc.__traceback__):
            raise
    else:
        cm.__exit__(None, None, None)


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


def _motor_bus(conn: "Connection", reply_timeout_ms: float) -> "MotorBus":
    from minitaur_hil.can.imu import Imu
    from minitaur_hil.can.motor_bus import MotorBus

    # The IMU shares the bus: give the bus's one reader its decoder, so IMU frames are not counted as bad.
    return MotorBus(
        conn.bus, conn.target.motors, reply_timeout_s=reply_timeout_ms / 1e3, imu=Imu(conn.target.imu)
    )


def scan(
    robot: RobotOpt = None,
    bus: BusOpt = None,
    first: Annotated[int, typer.Option(min=0, max=127, help="First CAN ID to probe (default 1).")] = 1,
    last: Annotated[int, typer.Option(min=0, max=127, help="Last CAN ID to probe (default 32).")] = 32,
    reply_timeout_ms: ReplyTimeoutOpt = 20.0,
    yes: YesOpt = False,
) -> None:
    """Probe CAN IDs FIRST..LAST with a zero-gain (limp) command and list every motor that answers.

    An enabled motor that receives the probe goes limp. Exit 1 if a configured motor did not answer.
    """
    import can
    from rich.console import Console
    from rich.table import Table

    from minitaur_hil.can.config import MitRanges
    from minitaur_hil.can.mit import MitCodec

    target = _target(robot, bus)
    if not yes:
        typer.confirm(
            f"Send limp commands to CAN IDs {first}..{last}? Enabled motors will go limp.", abort=True
        )
    configured = {m.can_id: m for m in target.motors}
    found: dict[int, tuple[int, int, float]] = {}
    with _connect(target) as conn:
        for can_id in range(first, last + 1):
            ranges = configured[can_id].ranges if can_id in configured else MitRanges()
            codec = MitCodec(ranges)
            conn.bus.send(
                can.Message(
                    arbitration_id=can_id, data=codec.pack_command(0, 0, 0, 0, 0), is_extended_id=False
                )
            )
            deadline = time.monotonic() + reply_timeout_ms / 1e3
            while (remaining := deadline - time.monotonic()) > 0:
                msg = conn.bus.recv(timeout=remaining)
                if msg is None:
                    break
                data = bytes(msg.data)
                if len(data) in (6, 7, 8) and data[0] == can_id and not msg.is_error_frame:
                    found[can_id] = (
                        msg.arbitration_id,
                        len(data),
                        codec.position(codec.unpack_reply(data).p_raw),
                    )
                    break
    table = Table(title=f"motor scan {first}..{last}")
    for col in ("CAN ID", "name", "reply ID", "DLC", "position (rad, motor side)", "status"):
        table.add_column(col)
    missing = []
    for can_id in sorted(set(found) | {i for i in configured if first <= i <= last}):
        name = configured[can_id].name if can_id in configured else "-"
        if can_id in found:
            rid, dlc, pos = found[can_id]
            table.add_row(
                f"{can_id:#04x}",
                name,
                f"{rid:#05x}",
                str(dlc),
                f"{pos:+.4f}",
                "[green]configured[/green]" if can_id in configured else "[yellow]not configured[/yellow]",
            )
        else:
            missing.append(name)
            table.add_row(f"{can_id:#04x}", name, "-", "-", "-", "[red]no reply[/red]")
    Console().print(table)
    if missing:
        typer.secho(f"no reply from configured motor(s) {missing}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1)


def status(
    robot: RobotOpt = None,
    bus: BusOpt = None,
    duration_s: Annotated[
        float,
        typer.Option(min=0.0, help="How long to show the live table, in seconds (default 10; Ctrl-C stops)."),
    ] = 10.0,
    rate_hz: Annotated[float, typer.Option(min=0.5, max=500.0, help="Poll rate in Hz (default 20).")] = 20.0,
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

    target = _target(robot, bus)
    with _connect(target) as conn, _motor_bus(conn, reply_timeout_ms) as mb:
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
        typer.secho(f"no reply from {never}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1)


def enable(
    robot: RobotOpt = None,
    bus: BusOpt = None,
    hold_s: Annotated[
        float,
        typer.Option(min=0.0, help="Hold the pose this long, in seconds, then disable again (default 3)."),
    ] = 3.0,
    kp: Annotated[
        float, typer.Option(min=0.0, max=50.0, help="Holding stiffness, N·m/rad (default 2).")
    ] = 2.0,
    kd: Annotated[
        float, typer.Option(min=0.0, max=5.0, help="Holding damping, N·m·s/rad (default 0.1).")
    ] = 0.1,
    rate_hz: Annotated[
        float,
        typer.Option(
            min=50.0,
            max=1000.0,
            help="Bus rate while holding, Hz (default 200; the motors' watchdog needs > 40 Hz).",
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

    from minitaur_hil.can.motor_bus import MotorBusError, MotorCommand

    target = _target(robot, bus)
    if not yes:
        typer.confirm(
            f"Enable {len(target.motors)} motors and hold the current pose (kp={kp}, kd={kd}) "
            f"for {hold_s} s?",
            abort=True,
        )
    tripped: list[str] = []
    with _connect(target) as conn, _motor_bus(conn, reply_timeout_ms) as mb:
        try:
            mb.enable()
        except MotorBusError as err:
            typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None
        try:
            pose = [s.q for s in mb.states()]
            commands = [MotorCommand.hold(q, kp, kd) for q in pose]
            states = mb.cycle(commands)
            t_end = time.monotonic() + hold_s
            with Live(state_table(states, mb.stats, "enabled"), refresh_per_second=10) as live:
                while time.monotonic() < t_end and not tripped:
                    time.sleep(1.0 / rate_hz)
                    states = mb.cycle(commands)
                    tripped = [f"{s.name}: {s.fault_name}" for s in states if s.fault]
                    live.update(state_table(states, mb.stats, "enabled"))
        except KeyboardInterrupt:
            pass
        finally:
            unconfirmed = mb.disable(kd=max(kd, 0.2), damp_s=0.2)
        Console().print(state_table(mb.states(), mb.stats, "disabled"))
    if tripped:
        typer.secho(f"fault while enabled: {tripped}; motors disabled", fg=typer.colors.RED, err=True)
        raise typer.Exit(3)
    if unconfirmed:
        typer.secho(f"{unconfirmed} did not confirm the exit from motor mode", fg=typer.colors.RED, err=True)
        raise typer.Exit(1)


def disable(
    robot: RobotOpt = None,
    bus: BusOpt = None,
    kd: Annotated[
        float, typer.Option(min=0.0, max=5.0, help="Damping first, N·m·s/rad (default 0.5).")
    ] = 0.5,
    damp_s: Annotated[
        float,
        typer.Option(min=0.0, max=10.0, help="How long to damp before the exit, in seconds (default 0.5)."),
    ] = 0.5,
    reply_timeout_ms: ReplyTimeoutOpt = 20.0,
) -> None:
    """Damping (kp = 0), a physical-zero command, then exit motor mode. Exit 1 if a motor does not confirm."""
    target = _target(robot, bus)
    with _connect(target) as conn, _motor_bus(conn, reply_timeout_ms) as mb:
        unconfirmed = mb.disable(kd=kd, damp_s=damp_s)
    if unconfirmed:
        typer.secho(f"{unconfirmed} did not confirm the exit from motor mode", fg=typer.colors.RED, err=True)
        raise typer.Exit(1)
    typer.secho(f"{len(target.motors)} motors disabled", fg=typer.colors.GREEN)


def zero(
    robot: RobotOpt = None,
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
            help="How long to wait for each motor to come back after its flash write, seconds (default 3).",
        ),
    ] = 3.0,
    tolerance_rad: Annotated[
        float,
        typer.Option(min=0.0, max=0.5, help="Largest |position| accepted after zeroing, rad (default 0.02)."),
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

    target = _target(robot, bus)
    names = motor or [m.name for m in target.motors]
    unknown = [n for n in names if n not in {m.name for m in target.motors}]
    if unknown:
        typer.secho(
            f"error: unknown motor(s) {unknown}; configured: {[m.name for m in target.motors]}",
            fg=typer.colors.RED,
            err=True,
        )
        raise typer.Exit(2)

    def confirm(message: str) -> bool:
        if yes:
            typer.echo("\n".join(ZERO_WARNINGS))
            return True
        return typer.confirm(f"{message}\nThe robot must be in its calibration pose.", default=False)

    with _connect(target) as conn, _motor_bus(conn, reply_timeout_ms) as mb:
        try:
            reports = safe_zero(
                mb,
                names,
                confirm=confirm,
                settings=ZeroSettings(timeout_s=timeout_s, tolerance_rad=tolerance_rad),
            )
        except CalibrationRefusedError as err:
            typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None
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
        help="MIT-mode motors on the CAN bus (the device models when no robot is configured).",
        no_args_is_help=True,
    )
    for fn in (scan, status, enable, disable, zero):
        sub.command()(fn)
    app.add_typer(sub, name="motors")
