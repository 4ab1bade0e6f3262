"""CLI: ``minitaur-hil mocap status|echo|serve`` — check a motion-capture set-up by source URL.

Sources are URLs: ``natnet://HOST[:CMDPORT]``, ``natnet+multicast://GROUP[:DATAPORT]?server=HOST&
interface=LOCAL_IP``, ``vicon://[BIND_IP][:PORT]`` (see :mod:`minitaur_hil.mocap.urls`). The sub-typer is
``mocap_app``, so other modules (the distributed system's ``mocap stream``) can add commands to it.
"""

import json
import sys
import time
from enum import StrEnum
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from minitaur_hil.cli.common import ExitCode, fail, finite
from minitaur_hil.mocap.monitor import SourceMonitor
from minitaur_hil.mocap.scripted import CirclingBody
from minitaur_hil.mocap.source import MocapSource
from minitaur_hil.mocap.urls import SourceURLError, open_source

mocap_app = typer.Typer(
    name="mocap",
    help="Motion capture: check a NatNet (OptiTrack) or Vicon source, print its samples, or serve one.",
    no_args_is_help=True,
    rich_markup_mode="rich",
)

SourceOption = Annotated[
    str,
    typer.Option(
        "--source",
        "-s",
        help="Mocap source URL: natnet://HOST[:CMDPORT] (command port 1510 by default), "
        "natnet+multicast://GROUP[:DATAPORT]?server=HOST&interface=LOCAL_IP (data port 1511), "
        "or vicon://[BIND_IP][:PORT] (127.0.0.1:51001 by default).",
    ),
]


class EchoFormat(StrEnum):
    jsonl = "jsonl"
    table = "table"


def _open(url: str) -> MocapSource:
    try:
        source = open_source(url)
        source.start()
    except SourceURLError as exc:
        fail(f"{exc}", ExitCode.USAGE)
    except OSError as exc:
        fail(f"cannot open {url}: {exc}", ExitCode.FAILURE)
    return source


def _fmt(value: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if value is None else f"{value * scale:.{digits}f}"


def _status_table(url: str, source: MocapSource, monitor: SourceMonitor, elapsed: float) -> Table:
    table = Table(title=f"{url}  ({elapsed:.1f} s, {monitor.samples} samples)")
    for column in (
        "id",
        "name",
        "rate (Hz)",
        "latency (ms)",
        "tracked",
        "frame",
        "x y z (m)",
        "qx qy qz qw",
    ):
        table.add_column(column, no_wrap=True)
    for body_id, stats in sorted(monitor.bodies.items()):
        last = stats.last
        table.add_row(
            str(body_id),
            last.name or "-",
            _fmt(stats.rate_hz, digits=1),
            _fmt(stats.latency_median, 1e3),
            f"{stats.tracked_fraction:.0%}" + ("" if last.tracked else " (lost)"),
            str(last.frame),
            " ".join(f"{c:+.3f}" for c in last.pos),
            " ".join(f"{c:+.3f}" for c in last.quat),
        )
    drops = source.drops
    table.caption = "drops: " + (", ".join(f"{k}={v}" for k, v in sorted(drops.items())) or "none")
    return table


@mocap_app.command()
def status(
    source: SourceOption,
    duration: Annotated[
        float,
        typer.Option(help="Seconds to watch; 0 watches until Ctrl-C. Default 0.", min=0.0, callback=finite),
    ] = 0.0,
    refresh_hz: Annotated[
        float,
        typer.Option(help="Display refresh rate in Hz. Default 4.", min=0.5, max=100.0, callback=finite),
    ] = 4.0,
) -> None:
    """Watch a mocap source live: sample rate, latency, tracked bodies, last pose and drop counters.

    Exits 0 if at least one sample arrived, 1 if none did, 2 for a bad URL.
    """
    from rich.live import Live

    mocap = _open(source)
    monitor = SourceMonitor()
    console = Console()
    if not console.is_terminal:  # a log or a pipe: print the whole table once, unwrapped
        console = Console(width=max(console.width, 160))
    start = time.monotonic()
    try:
        with mocap, Live(console=console, auto_refresh=False, transient=not console.is_terminal) as live:
            while duration == 0 or time.monotonic() - start < duration:
                time.sleep(1.0 / refresh_hz)
                monitor.update(mocap.drain())
                live.update(_status_table(source, mocap, monitor, time.monotonic() - start), refresh=True)
    except KeyboardInterrupt:
        pass
    if not console.is_terminal:
        console.print(_status_table(source, mocap, monitor, time.monotonic() - start))
    raise typer.Exit(ExitCode.OK if monitor.samples else ExitCode.FAILURE)


@mocap_app.command()
def echo(
    source: SourceOption,
    format: Annotated[
        EchoFormat, typer.Option("--format", "-f", help="jsonl: one JSON object per sample (default); table.")
    ] = EchoFormat.jsonl,
    count: Annotated[
        int, typer.Option(help="Stop after this many samples; 0 = never. Default 0.", min=0)
    ] = 0,
    timeout: Annotated[
        float,
        typer.Option(help="Give up after this many seconds; 0 = never. Default 0.", min=0.0, callback=finite),
    ] = 0.0,
) -> None:
    """Print every decoded sample, one JSON object per line, for scripts and for checking a lab's set-up.

    Keys: frame, body, name, pos (x, y, z in metres, Z-up), quat (x, y, z, w), tracked, valid, mean_error,
    t_mocap, t_local, t_receive, latency (seconds; null when unknown), flags.

    Exits 0 when --count samples were printed (or on Ctrl-C), 1 on --timeout first, 2 for a bad URL.
    """
    mocap = _open(source)
    printed = 0
    start = time.monotonic()
    console = Console()
    try:
        with mocap:
            while count == 0 or printed < count:
                if timeout and time.monotonic() - start > timeout:
                    typer.echo(
                        f"timeout: {printed} of {count or 'unlimited'} samples; drops {mocap.drops}", err=True
                    )
                    raise typer.Exit(ExitCode.FAILURE)
                mocap.wait_for_sample(0.1)
                for sample in mocap.drain():
                    if format is EchoFormat.jsonl:
                        sys.stdout.write(json.dumps(sample.to_json_dict(), allow_nan=False) + "\n")
                    else:
                        console.print(
                            f"{sample.frame:>8} {sample.body_id:>3} {sample.name or '-':<12} "
                            + " ".join(f"{c:+8.4f}" for c in sample.pos)
                            + "  "
                            + " ".join(f"{c:+.4f}" for c in sample.quat)
                            + f"  {'tracked' if sample.tracked else 'LOST':<7} latency {_fmt(sample.latency, 1e3)} ms"
                        )
                    printed += 1
                    if count and printed >= count:
                        break
                sys.stdout.flush()
    except KeyboardInterrupt:
        pass
    raise typer.Exit(ExitCode.OK)


class ServeProtocol(StrEnum):
    natnet = "natnet"
    vicon = "vicon"


@mocap_app.command()
def serve(
    host: Annotated[
        str, typer.Option(help="Address to bind (and multicast from). Default 127.0.0.1.")
    ] = "127.0.0.1",
    port: Annotated[
        int, typer.Option(help="NatNet command port; 0 picks a free one. Default 1510.", min=0, max=65535)
    ] = 1510,
    data_port: Annotated[
        int,
        typer.Option(
            help="NatNet data port (multicast destination); 0 = free one. Default 1511.", min=0, max=65535
        ),
    ] = 1511,
    profile: Annotated[str, typer.Option(help="NatNet bitstream: 4.1 or 3.1. Default 4.1.")] = "4.1",
    multicast: Annotated[
        str | None, typer.Option(help="Multicast group (e.g. 239.255.42.99); default: unicast to clients.")
    ] = None,
    rate: Annotated[
        float, typer.Option(help="Frame rate in Hz. Default 120.", min=1.0, max=2000.0, callback=finite)
    ] = 120.0,
    radius: Annotated[
        float,
        typer.Option(
            help="Radius of the body's circle in metres (0 = still; at most 100, a large capture volume). "
            "Default 1.0.",
            min=0.0,
            max=100.0,
            callback=finite,
        ),
    ] = 1.0,
    speed: Annotated[
        float,
        typer.Option(
            help="Speed along the circle in m/s (negative: clockwise; at most 20). Default 0.3.",
            min=-20.0,
            max=20.0,
            callback=finite,
        ),
    ] = 0.3,
    name: Annotated[str, typer.Option(help="Rigid-body name. Default 'robot'.")] = "robot",
    body_id: Annotated[
        int, typer.Option(help="Rigid-body streaming id (int32). Default 1.", min=0, max=2**31 - 1)
    ] = 1,
    drop_rate: Annotated[
        float,
        typer.Option(help="Fraction of frames to drop (0..1). Default 0.", min=0, max=1, callback=finite),
    ] = 0.0,
    protocol: Annotated[
        ServeProtocol, typer.Option(help="natnet (a Motive stand-in, default) or vicon (UDP object stream).")
    ] = ServeProtocol.natnet,
    vicon_target: Annotated[
        str, typer.Option(help="vicon only: HOST:PORT to send to. Default 127.0.0.1:51001.")
    ] = "127.0.0.1:51001",
    duration: Annotated[
        float,
        typer.Option(help="Seconds to serve; 0 = until Ctrl-C. Default 0.", min=0.0, callback=finite),
    ] = 0.0,
) -> None:
    """Serve a scripted body circling at --radius and --speed (a NatNet server, or a Vicon stream).

    For testing a lab network or a client without the emulator. Prints the source URL to give
    `mocap echo --source`.
    """
    body = CirclingBody(body_id, name, radius_m=radius, speed_mps=speed)
    if protocol is ServeProtocol.vicon:
        _serve_vicon(body, vicon_target, rate, duration)
        return
    from minitaur_hil.mocap.natnet_server import NatNetFaults, NatNetServer

    if profile not in ("4.1", "3.1"):
        fail(f"--profile must be 4.1 or 3.1, got {profile!r}", ExitCode.USAGE)
    server = NatNetServer(
        host,
        port,
        data_port,
        "4.1" if profile == "4.1" else "3.1",
        multicast_group=multicast,
        rate_hz=rate,
        pose_provider=body,
        faults=NatNetFaults(drop_rate=drop_rate),
    )
    try:
        server.start()
    except OSError as exc:
        fail(f"cannot bind {host}:{port}/{data_port}: {exc}", ExitCode.FAILURE)
    typer.echo(server.url)
    sys.stdout.flush()
    _wait(duration)
    server.close()
    typer.echo(f"served {server.frames_sent} frames", err=True)


def _serve_vicon(body: CirclingBody, target: str, rate: float, duration: float) -> None:
    from minitaur_hil.mocap.vicon import ViconSender

    target_host, _, target_port = target.rpartition(":")
    if not target_host or not target_port.isdigit():
        fail(f"--vicon-target must be HOST:PORT, got {target!r}", ExitCode.USAGE)
    sender = ViconSender((target_host, int(target_port)))
    typer.echo(f"vicon://{target_host}:{target_port}")
    sys.stdout.flush()
    start = time.monotonic()
    frame = 0
    try:
        while duration == 0 or time.monotonic() - start < duration:
            frame += 1
            sender.send(frame, [body.vicon_object()])
            time.sleep(max(0.0, start + frame / rate - time.monotonic()))
    except KeyboardInterrupt:
        pass
    finally:
        sender.close()


def _wait(duration: float) -> None:
    start = time.monotonic()
    try:
        while duration == 0 or time.monotonic() - start < duration:
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass


def register(app: typer.Typer) -> None:
    """Add the ``mocap`` sub-typer to the root app."""
    app.add_typer(mocap_app, name="mocap")
