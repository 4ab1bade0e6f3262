"""CLI command ``plot``: the figures of one or more training runs, and the gait of one episode.

Exit codes: 0 ok, 2 usage error (no run, an unreadable file; the message names it).
"""

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

from minitaur_hil.cli.common import ExitCode, fail

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def plot(
    runs: Annotated[
        list[Path] | None,
        typer.Argument(
            help="Training run folders (runs/NAME). Several: drawn as seeds, mean ± std and each run."
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Folder for the figures. Default: the first run's plots/ (or the episode's folder)."
        ),
    ] = None,
    episode: Annotated[
        Path | None,
        typer.Option("--episode", help="An episode's MCAP log (runs/NAME/episodes/N.mcap): draw its gait."),
    ] = None,
    seconds: Annotated[float, typer.Option("--seconds", min=0.1, help="Gait window length, s.")] = 3.0,
    start: Annotated[
        float | None,
        typer.Option("--start", min=0.0, help="Gait window start, s after the episode start. Default: 1 s."),
    ] = None,
    formats: Annotated[str, typer.Option("--formats", help="Comma-separated file types.")] = "png,svg",
) -> None:
    """Draw the figures of training runs (learning curves, SAC internals, falls, a summary), or one episode's gait.

    Per run: return and forward speed against steps and episodes (with the deterministic speed of `evaluate
    --checkpoints --json > RUN/evaluation.json` where present), SAC's temperature, entropy against its target,
    Q values and losses, falls and end reasons, and a one-page summary.png; with --episode, the gait of that
    episode (swing, extension and footfalls of the four legs). Writes PNG and SVG files."""
    from minitaur_hil.plots.curves import episodes_figure, learning_figure, summary_figure, training_figure
    from minitaur_hil.plots.gait import gait_figure, read_leg_trace
    from minitaur_hil.plots.runs import RunDataError, load_run

    console = Console(highlight=False)
    runs = runs or []
    if not runs and episode is None:
        fail("give one or more run folders, or --episode FILE.mcap", ExitCode.USAGE)
    kinds = [k.strip().lower() for k in formats.split(",") if k.strip()]
    if not kinds or any(k not in ("png", "svg", "pdf") for k in kinds):
        fail(f"--formats: {formats!r}; use png, svg or pdf, comma-separated", ExitCode.USAGE)
    target = out or (runs[0] / "plots" if runs else Path(episode).parent)  # type: ignore[arg-type]
    figures: dict[str, Figure] = {}
    try:
        if runs:
            series = [load_run(r) for r in runs]
            figures.update(
                learning=learning_figure(series),
                training=training_figure(series),
                episodes=episodes_figure(series),
                summary=summary_figure(series),
            )
        if episode is not None:
            name = f"gait_{episode.stem}"
            figures[name] = gait_figure(read_leg_trace(episode), start_s=start, seconds=seconds)
    except RunDataError as exc:
        fail(f"{exc}", ExitCode.USAGE)
    try:
        target.mkdir(parents=True, exist_ok=True)
        for name, figure in figures.items():
            for kind in kinds:
                path = target / f"{name}.{kind}"
                figure.savefig(path, dpi=110)
                console.print(f"wrote {path}")
    except OSError as exc:
        fail(f"cannot write the figures to {target}: {exc}", ExitCode.USAGE)


def register(app: typer.Typer) -> None:
    app.command("plot")(plot)
