"""`minitaur-hil log`: look at, salvage and export episode logs (MCAP)."""

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from minitaur_hil.cli.common import ExitCode, fail

log_app = typer.Typer(
    help="Episode logs (MCAP): info, recover, export, the Foxglove layout.", no_args_is_help=True
)
console = Console()
err = Console(stderr=True)


def _when(t_ns: int | None) -> str:
    if t_ns is None:
        return "-"
    return datetime.fromtimestamp(t_ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]


def _files(path: Path, include_partial: bool) -> list[Path]:
    from minitaur_hil.logs.reader import log_files

    if not path.exists():
        fail(f"{path} does not exist", ExitCode.USAGE)
    try:
        return log_files(path, include_partial=include_partial)
    except FileNotFoundError as exc:
        fail(str(exc), ExitCode.USAGE)


def _status(log: Any) -> str:
    if log.finished:
        return "complete"
    if log.complete:
        return "cut short (summary lost, data intact)"
    return f"cut short ({log.error})"


def _file_facts(path: Path) -> dict[str, Any]:
    from minitaur_hil.logs import channels
    from minitaur_hil.logs.reader import read_episode

    log = read_episode(path, topics=[channels.EPISODE, channels.SAFETY])
    trips = [m for m in log.topic(channels.SAFETY) if m.get("level") == "trip"]
    return {
        "log": log,
        "file": path.name,
        "status": _status(log),
        "episodes": [span.index for span in log.episodes],
        "duration_s": log.duration_s,
        "messages": log.message_count,
        "drops": log.recorder_drops,
        "safety_events": len(log.topic(channels.SAFETY)),
        "trips": sorted({str(m.get("reason")) for m in trips}),
    }


def _print_file(facts: dict[str, Any]) -> None:
    from minitaur_hil.logs import channels

    log = facts["log"]
    console.print(f"[bold]{log.path}[/bold]  {facts['status']}")
    console.print(
        f"{len(facts['episodes'])} episode(s), {facts['messages']} messages, {facts['duration_s']:.3f} s, "
        f"{_when(log.start_ns)} .. {_when(log.end_ns)} UTC, recorder drops: {facts['drops']}"
    )
    table = Table(title="channels")
    for column in ("topic", "schema", "messages", "duration s", "rate Hz"):
        table.add_column(
            column, justify="right" if column in ("messages", "duration s", "rate Hz") else "left"
        )
    for topic, info in sorted(log.channels.items()):
        count = log.counts.get(topic, 0)
        first, last = log.time_range.get(topic, (0, 0))
        span = (last - first) / 1e9
        rate = f"{(count - 1) / span:.1f}" if count > 1 and span > 0 else "-"
        table.add_row(topic, info.schema_name or "(schemaless)", str(count), f"{span:.3f}", rate)
    console.print(table)

    episodes = Table(title="episodes")
    for column in ("episode", "start (UTC)", "length s", "summary"):
        episodes.add_column(column)
    for span in log.episodes:
        length = "(end lost)" if span.end_ns is None else f"{(span.end_ns - span.start_ns) / 1e9:.3f}"
        summary = ", ".join(f"{k}={v}" for k, v in span.summary.items())
        episodes.add_row(str(span.index), _when(span.start_ns), length, summary)
    console.print(episodes)

    events = log.topic(channels.SAFETY)
    if events:
        safety = Table(title="safety events")
        for column in ("time (UTC)", "level", "reason", "message", "value", "threshold"):
            safety.add_column(column)
        for message in log.messages.get(channels.SAFETY, []):
            data = message.data
            safety.add_row(
                _when(message.log_time_ns),
                str(data.get("level", "")),
                str(data.get("reason", "")),
                str(data.get("message", "")),
                str(data.get("value", "")),
                str(data.get("threshold", "")),
            )
        console.print(safety)
    if log.attachments:
        names = ", ".join(f"{name} ({len(data)} B)" for name, data in log.attachments.items())
        console.print(f"attachments: {names}")


@log_app.command("info")
def info(
    path: Annotated[
        Path, typer.Argument(help="An .mcap (or .mcap.part) file, a run directory or its episodes/.")
    ],
    as_json: Annotated[
        bool, typer.Option("--json", help="Print machine-readable JSON instead of tables.")
    ] = False,
) -> None:
    """Show the episodes, channels, message counts, durations, recorder drops and safety events of a log or run.

    A run directory lists every file (unrecovered .part files included, marked "cut short"); exit 1 when
    any file is cut short, so scripts notice a crash that still needs `log recover`.
    """
    files = _files(path, include_partial=True)
    facts = [_file_facts(p) for p in files]
    if as_json:
        console.print_json(json.dumps([{k: v for k, v in f.items() if k != "log"} for f in facts]))
    elif path.is_file():
        _print_file(facts[0])
    else:
        table = Table(title=f"run {path}")
        for column in ("file", "episodes", "duration s", "messages", "drops", "safety", "trips", "status"):
            table.add_column(column)
        for f in facts:
            table.add_row(
                f["file"],
                ",".join(map(str, f["episodes"])) or "-",
                f"{f['duration_s']:.3f}",
                str(f["messages"]),
                str(f["drops"]),
                str(f["safety_events"]),
                ",".join(f["trips"]) or "-",
                f["status"],
            )
        console.print(table)
        episodes = sum(len(f["episodes"]) for f in facts)
        drops = sum(f["drops"] for f in facts)
        console.print(f"{len(files)} file(s), {episodes} episode(s), {drops} recorder drop(s)")
    if not files:
        err.print("[yellow]no log files found[/yellow]")
    raise typer.Exit(ExitCode.FAILURE if any(not f["log"].finished for f in facts) else ExitCode.OK)


@log_app.command("recover")
def recover(
    path: Annotated[Path, typer.Argument(help="A damaged .mcap/.mcap.part file, or a run/episodes folder.")],
    output: Annotated[
        Path | None,
        typer.Option(
            "--output", "-o", help="Output file (one input file only). Default: X.mcap.part -> X.mcap."
        ),
    ] = None,
    keep: Annotated[
        bool,
        typer.Option(
            "--keep-damaged/--move-damaged",
            help="Leave a recovered .part where it is, or move it into episodes/damaged/ (the default for a "
            "folder). The damaged original is never deleted.",
        ),
    ] = False,
    force: Annotated[
        bool,
        typer.Option(
            "--force",
            # 3 s: logs.recover.LIVE_WINDOW_S (not imported here: mcap stays out of the CLI's start-up)
            help="Also recover .part files modified in the last 3 s (normally skipped: a running recorder "
            "flushes its .part every 0.5 s, and moving it would lose its end).",
        ),
    ] = False,
) -> None:
    """Salvage logs cut short by a crash into valid, indexed MCAP files.

    Every complete chunk is kept (the recorder flushes at least once a second, so at most the last second of
    a kill -9 is lost). Given a folder, recovers every .mcap.part in it. Exit 0 when every input yielded a
    file, 1 when one yielded nothing (not even an MCAP header), 2 for a bad path.
    """
    from minitaur_hil.logs.recover import keep_damaged, plan_recovery, recover_file

    if path.is_dir() and output is not None:
        fail("--output needs a single input file", ExitCode.USAGE)
    try:
        plan = plan_recovery(path, include_live=force, output_given=output is not None)
    except FileNotFoundError as exc:
        fail(str(exc), ExitCode.USAGE)
    for p in plan.live:
        err.print(
            f"[yellow]skipping {p.name}: written to just now, a recorder may be running "
            "(--force to recover it anyway)[/yellow]"
        )
    if plan.finished:
        console.print(f"{path} is a finished, indexed log: nothing to recover")
        raise typer.Exit(ExitCode.OK)
    sources = plan.sources
    if not sources:
        console.print("nothing to recover: no .mcap.part files")
        raise typer.Exit(ExitCode.OK)
    table = Table(title="recovery")
    for column in ("source", "output", "messages", "attachments", "tail"):
        table.add_column(column)
    failed = False
    for source in sources:
        try:
            report = recover_file(source, output)
        except FileExistsError as exc:
            fail(str(exc), ExitCode.USAGE)
        if report.output is None:
            failed = True
        elif source.name.endswith(".part") and not keep and path.is_dir():
            keep_damaged(source)
        table.add_row(
            source.name,
            report.output.name if report.output else "[red]nothing recovered[/red]",
            str(report.messages),
            str(report.attachments),
            "complete" if report.complete else f"lost: {report.error}",
        )
    console.print(table)
    raise typer.Exit(ExitCode.FAILURE if failed else ExitCode.OK)


@log_app.command("export")
def export(
    path: Annotated[Path, typer.Argument(help="An .mcap file, a run directory or its episodes/ folder.")],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Output folder; one sub-folder per log file.")
    ] = Path("export"),
    csv: Annotated[bool, typer.Option("--csv/--no-csv", help="One CSV per channel (default: on).")] = True,
    candump: Annotated[
        bool,
        typer.Option("--candump/--no-candump", help="The /can frames as can.log, candump -L format (on)."),
    ] = True,
    interface: Annotated[str, typer.Option(help="Interface name written in the candump log.")] = "can0",
    direction: Annotated[
        bool,
        typer.Option("--direction/--no-direction", help="Append R/T (received/sent) to each candump line."),
    ] = True,
) -> None:
    """Export logs as CSV files, one per channel, and the raw CAN frames as a candump log.

    The CSV columns are log_time_ns and the flattened fields (Foxglove path names); python-can's
    can.LogReader and can-utils (canplayer, log2asc) read the candump log.

    A damaged file is exported as far as it can be read, and said so. Exit 0 when every file was exported
    whole, 1 when one was damaged (part of it exported), 2 when one could not be read at all (nothing of it
    exported) or for a bad path.
    """
    from minitaur_hil.logs.export import export_candump, export_csv
    from minitaur_hil.logs.reader import read_episode

    files = _files(path, include_partial=False)
    if not files:
        fail(f"no finished .mcap files in {path} (run `log recover` on .part files)", ExitCode.FAILURE)
    table = Table(title=f"export to {out}")
    for column in ("file", "csv files", "CAN frames", "status"):
        table.add_column(column)
    unreadable: list[Path] = []
    damaged: list[Path] = []
    for source in files:
        log = read_episode(source)
        if not log.complete and not log.message_count:
            err.print(
                f"[red]{source}: no message in it could be read ({log.error or 'no data'}); nothing exported "
                "from it[/red]"
            )
            unreadable.append(source)
            table.add_row(source.name, "-", "-", "[red]unreadable[/red]")
            continue
        target = out / source.name.removesuffix(".mcap")
        written = export_csv(log, target) if csv else {}
        frames = "-"
        if candump:
            try:
                frames = str(
                    export_candump(log, target / "can.log", interface=interface, direction=direction)
                )
            except ValueError as exc:
                fail(str(exc), ExitCode.USAGE)
        status = "complete"
        if not log.complete:
            damaged.append(source)
            status = "[yellow]damaged: partly exported[/yellow]"
            err.print(
                f"[yellow]{source} is damaged ({log.error}): exported the {log.message_count} messages read "
                "before the damage; the rest of the file is lost[/yellow]"
            )
        elif not log.finished:
            status = "summary lost, data complete"
        if log.undecodable:
            err.print(
                f"[yellow]{source}: {log.undecodable} message(s) could not be decoded, left out[/yellow]"
            )
            status += f"; {log.undecodable} undecodable"
        table.add_row(source.name, str(len(written)), frames, status)
    console.print(table)
    if unreadable:
        raise typer.Exit(ExitCode.USAGE)
    if damaged:
        raise typer.Exit(ExitCode.FAILURE)


@log_app.command("layout")
def layout() -> None:
    """Print the Foxglove layout for the episode logs, as JSON.

    Save it (`minitaur-hil log layout > minitaur.json`), then in Foxglove: Layouts → Import from file. It shows
    the 3D base pose and path, motor angles and torques, IMU roll and pitch, mocap position, reward, safety
    events and episode markers."""
    import json
    import sys

    from minitaur_hil.logs.foxglove_layout import layout as foxglove_layout

    sys.stdout.write(json.dumps(foxglove_layout(), indent=2) + "\n")


def register(app: typer.Typer) -> None:
    """Add the `log` command group to the root app."""
    app.add_typer(log_app, name="log")
