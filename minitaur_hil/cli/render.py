"""``minitaur-hil render``: a video of a logged episode."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from minitaur_hil.cli.common import ExitCode, fail, info

__all__ = ["register", "render"]


def render(
    episode: Annotated[
        Path,
        typer.Argument(
            help="An episode log (runs/NAME/episodes/NNNNNN.mcap; a .part or cut file works too).",
            exists=True,
            dir_okay=False,
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="The MP4 file to write (H.264).", dir_okay=False)],
    width: Annotated[int, typer.Option(help="Frame width, pixels (even).", min=16, max=3840)] = 480,
    height: Annotated[int, typer.Option(help="Frame height, pixels (even).", min=16, max=2160)] = 360,
    shadows: Annotated[bool, typer.Option(help="Draw shadows (about 1.6 times the rendering time).")] = False,
    workers: Annotated[
        int | None,
        typer.Option(help="Rendering processes [default: one per core, at most 4].", min=1, max=64),
    ] = None,
    fps: Annotated[
        float,
        typer.Option(help="Frames per second; the default, the policy rate, plays in real time.", min=1.0),
    ] = 50.0,
) -> None:
    """Render a logged episode as a video: the robot replayed from its logged base pose and joint angles in
    pybullet's headless renderer, a camera following it, one frame per control step.

    Exit codes: 0 written, 1 the video could not be written, 2 a log with nothing to render."""
    from minitaur_hil.emulator.render import RenderError, episode_stills, write_video
    from minitaur_hil.logs import channels
    from minitaur_hil.logs.reader import read_episode

    if width % 2 or height % 2:
        fail(f"--width {width} --height {height}: H.264 needs even frame sizes", ExitCode.USAGE)
    try:
        log = read_episode(episode, topics=[channels.MOTORS, channels.BASE_POSE])
        stills = episode_stills(log)
    except (OSError, ValueError) as exc:
        fail(f"cannot read {episode}: {exc}", ExitCode.USAGE)
    except RenderError as exc:
        fail(str(exc), ExitCode.USAGE)
    if not stills:
        fail(f"{episode}: no steps with a tracked pose to render", ExitCode.USAGE)
    try:
        video = write_video(
            stills, out, fps=fps, width=width, height=height, shadows=shadows, workers=workers
        )
    except RenderError as exc:
        fail(str(exc), ExitCode.FAILURE)
    info(
        f"{video.path}: {video.frames} frames, {video.frames / video.fps:.1f} s at {video.fps:g} fps "
        f"(rendered in {video.seconds:.1f} s)"
    )


def register(app: typer.Typer) -> None:
    app.command("render")(render)
