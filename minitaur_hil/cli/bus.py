"""``minitaur-hil bus monitor | budget | serve``: look at the CAN bus, size it, share it across processes.

With no ``--robot`` and no ``--bus``, ``monitor`` and ``serve`` use the built-in emulated robot as the light
rig (device models on a virtual bus). Exit codes:
0 ok, 1 failure (``budget``: the bus would be over 100 % loaded), 2 bad config or bus spec.
"""

import time
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    import can

    from minitaur_hil.target import RobotTarget

from minitaur_hil.cli.common import BusOpt, DeviceRobotOpt, ExitCode, connected, fail, resolve, warn


def _decoders(target: "RobotTarget") -> tuple[dict[int, Any], dict[int, Any]]:
    from minitaur_hil.can.dbc import imu_dbc_text, load_text, mit_dbc_text, mit_special_dbc_text

    messages: dict[int, Any] = {}
    for db in (load_text(mit_dbc_text(target.motors)), load_text(imu_dbc_text(target.imu))):
        for m in db.messages:
            messages.setdefault(m.frame_id, m)
    specials = {m.frame_id: m for m in load_text(mit_special_dbc_text(target.motors)).messages}
    return messages, specials


def _decode(messages: dict[int, Any], specials: dict[int, Any], msg: "can.Message") -> tuple[str, str]:
    """(message name, decoded signals) through the DBC; bad frames are shown, never raised."""
    data = bytes(msg.data)
    if msg.is_error_frame:
        return "error frame", ""
    m = messages.get(msg.arbitration_id)
    if msg.arbitration_id in specials and len(data) == 8 and data[:7] == b"\xff" * 7:
        m = specials[msg.arbitration_id]
    if m is None:
        return "unknown", ""
    try:
        values = m.decode(data, decode_choices=True, allow_truncated=True)
    except Exception as err:  # noqa: BLE001 -- any malformed frame: show why, keep monitoring
        return m.name, f"[red]cannot decode: {err}[/red]"
    parts = []
    for key, value in values.items():
        parts.append(f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}")
    return m.name, " ".join(parts)


def monitor(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    duration_s: Annotated[
        float, typer.Option(min=0.0, help="How long to watch, in seconds (Ctrl-C stops).")
    ] = 10.0,
    count: Annotated[int, typer.Option(min=0, help="Stop after this many frames (0 = no limit).")] = 0,
) -> None:
    """Live table of every CAN ID seen: message name, count, rate (Hz), last data, decoded signals."""
    from rich.console import Console
    from rich.live import Live
    from rich.table import Table

    target = resolve(robot, bus)
    messages, specials = _decoders(target)
    rows: dict[tuple[int, str], list[Any]] = {}

    def table() -> Table:
        t = Table(title="CAN bus monitor")
        for col in ("ID", "message", "count", "rate (Hz)", "data", "decoded"):
            t.add_column(col, overflow="fold")
        for (ident, name), (n, first, last, data, decoded) in sorted(rows.items()):
            rate = (n - 1) / (last - first) if n > 1 and last > first else 0.0
            t.add_row(f"{ident:#05x}", name, str(n), f"{rate:.1f}", data, decoded)
        return t

    total = 0
    with connected(target) as conn:
        conn.start_background_traffic(50.0)
        t_end = time.monotonic() + duration_s
        try:
            with Live(table(), refresh_per_second=5) as live:
                last_draw = 0.0
                while time.monotonic() < t_end and not (count and total >= count):
                    msg = conn.bus.recv(timeout=0.05)
                    now = time.monotonic()
                    if msg is not None:
                        total += 1
                        name, decoded = _decode(messages, specials, msg)
                        key = (msg.arbitration_id, name)
                        old = rows.get(key)
                        rows[key] = [
                            (old[0] + 1) if old else 1,
                            old[1] if old else now,
                            now,
                            bytes(msg.data).hex(" "),
                            decoded,
                        ]
                    if now - last_draw > 0.2:
                        live.update(table())
                        last_draw = now
                live.update(table())
        except KeyboardInterrupt:
            pass
    Console().print(f"{total} frames")


def budget(
    robot: DeviceRobotOpt = None,
    rate_hz: Annotated[float, typer.Option(min=1.0, max=10000.0, help="Bus cycle rate, Hz.")] = 200.0,
    bitrate: Annotated[
        int | None,
        typer.Option(
            min=10_000, max=1_000_000, help="Bit rate, bit/s (default: the robot file's, else 1000000)."
        ),
    ] = None,
    motors: Annotated[
        int | None, typer.Option(min=1, max=64, help="Motors on the bus (default: the robot file's, else 8).")
    ] = None,
    reply_len: Annotated[
        int | None,
        typer.Option(min=6, max=8, help="Reply DLC, 6 or 8 bytes (default: the robot file's, else 8)."),
    ] = None,
    imu_rate_hz: Annotated[
        float,
        typer.Option(min=0.0, max=2000.0, help="IMU output rate, Hz; 0 = no IMU on this bus."),
    ] = 100.0,
    ceiling: Annotated[
        float, typer.Option(min=0.05, max=1.0, help="Warn above this bus load, as a fraction.")
    ] = 0.7,
) -> None:
    """Frames per cycle, bus load and the highest cycle rate for a rate and bit rate (worst-case stuffing).

    Warns above the ceiling; exit 1 when the load exceeds 100 %.
    """
    from rich.console import Console
    from rich.table import Table

    from minitaur_hil.can.budget import motor_bus_budget

    target = resolve(robot) if robot is not None else None
    n = motors or (len(target.motors) if target else 8)
    rlen = reply_len or (max(m.reply_len for m in target.motors) if target else 8)
    rate_bits = bitrate or (target.bitrate if target else 1_000_000)
    b = motor_bus_budget(rate_hz, rate_bits, n, rlen, imu_rate_hz)
    table = Table(title=f"bus budget: {rate_hz:g} Hz cycle on {rate_bits / 1e3:g} kbit/s")
    for col in ("traffic", "frames/s", "bits/frame", "kbit/s", "load"):
        table.add_column(col, justify="left" if col == "traffic" else "right")
    for line in b.lines:
        table.add_row(
            line.what,
            f"{line.frames_per_s:g}",
            str(line.bits_per_frame),
            f"{line.bits_per_s / 1e3:.1f}",
            f"{line.bits_per_s / rate_bits:.1%}",
        )
    style = "red" if b.load > 1.0 else "yellow" if b.over(ceiling) else "green"
    table.add_row(
        "[b]total[/b]", "", "", f"{b.load * rate_bits / 1e3:.1f}", f"[{style}]{b.load:.1%}[/{style}]"
    )
    console = Console()
    console.print(table)
    console.print(
        f"{2 * n} frames per cycle, {b.cycle_time_s * 1e3:.2f} ms of bus time per cycle; "
        f"highest cycle rate at {ceiling:.0%} load: {b.max_rate_hz(ceiling):.0f} Hz"
    )
    if b.load > 1.0:
        fail(
            f"bus overloaded ({b.load:.0%}): lower the rate or split the motors over two buses",
            ExitCode.FAILURE,
        )
    if b.over(ceiling):
        warn(f"bus load {b.load:.0%} is above {ceiling:.0%}; leave headroom for latency and retransmissions")


def serve(
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    host: Annotated[
        str,
        typer.Option(
            help="Address to bind. The protocol has no "
            "authentication: bind another address only on a trusted network."
        ),
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535, help="TCP port (0 = any free port).")] = 29536,
    duration_s: Annotated[
        float, typer.Option(min=0.0, help="Serve this long, seconds (0 = until Ctrl-C).")
    ] = 0.0,
) -> None:
    """Serve the bus (default: the light rig) over the socketcand protocol for other processes.

    Clients use the bus spec socketcand:HOST:PORT, e.g. ``minitaur-hil motors status --bus
    socketcand:127.0.0.1:29536``.
    """
    from minitaur_hil.can.spec import SocketcandServer

    target = resolve(robot, bus)
    with connected(target) as conn:
        try:
            server = SocketcandServer(conn.bus, host=host, port=port).start()
        except OSError as err:
            fail(f"cannot listen on {host}:{port}: {err.strerror}", ExitCode.FAILURE)
        typer.secho(f"serving {target.description} as {server.spec}", fg=typer.colors.GREEN)
        t_end = time.monotonic() + duration_s if duration_s > 0 else float("inf")
        try:
            while time.monotonic() < t_end:
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
        finally:
            server.close()


def register(app: typer.Typer) -> None:
    """Add the ``bus`` command group to the root app."""
    sub = typer.Typer(
        help="The CAN bus: live decoded view, load budget, socketcand server.", no_args_is_help=True
    )
    for fn in (monitor, budget, serve):
        sub.command()(fn)
    app.add_typer(sub, name="bus")
