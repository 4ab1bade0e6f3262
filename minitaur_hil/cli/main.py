"""The ``minitaur-hil`` command. Thin: each command module registers its commands here.

Every command module keeps heavy imports (torch, pybullet, cantools) inside the command functions, so
``minitaur-hil --help`` and the robot-side commands start fast and need neither torch nor pybullet.
"""

from __future__ import annotations

import os
import select
import sys
from typing import Annotated, Any

import typer
from typer.core import TyperGroup

from minitaur_hil import __version__
from minitaur_hil.cli import (
    bus,
    calibrate,
    curve_keys,
    doctor,
    emulate,
    evaluate,
    imu,
    log,
    mocap,
    motors,
    plot,
    render,
    robot,
    train,
)


def _stdout_closed() -> bool:
    """Whether stdout is a pipe or socket whose reader has gone (poll reports an error on its write end)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))


class _RootGroup(TyperGroup):
    """Every command runs inside this group's ``invoke``: the one place where a closed stdout is handled.

    ``minitaur-hil log info RUN | head -1`` closes the pipe after one line; that is the reader's choice, not
    a failure, so the command exits 0 without a word (click, and rich's Console, would exit 1). Only a
    broken *stdout* counts: a BrokenPipeError from a socket or a child's pipe stays the error it is.
    """

    def invoke(self, ctx: typer.Context) -> Any:  # type: ignore[override]
        try:
            try:
                return super().invoke(ctx)
            finally:
                # What is still buffered goes now, where a closed pipe is caught, not at interpreter exit.
                sys.stdout.flush()
        except BrokenPipeError:
            if not _stdout_closed():
                raise
            # Later flushes (interpreter exit) would fail again and print "Exception ignored": discard them.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        except SystemExit as exc:
            # rich's Console meets a closed pipe by pointing stdout at /dev/null and exiting 1.
            if not isinstance(exc.__context__, BrokenPipeError):
                raise
        raise typer.Exit(0)


app = typer.Typer(
    name="minitaur-hil",
    help="Teach a quadruped to walk with deep RL, on the robot or in the built-in emulator.",
    cls=_RootGroup,
    no_args_is_help=True,
    rich_markup_mode="markdown",
    pretty_exceptions_show_locals=False,
)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"minitaur-hil {__version__}")
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version_callback, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """Teach a quadruped to walk with deep RL, on the robot or in the built-in emulator."""


for _module in (
    doctor,
    motors,
    imu,
    bus,
    mocap,
    emulate,
    robot,
    evaluate,
    train,
    plot,
    render,
    log,
    calibrate,
    curve_keys,
):
    _module.register(app)


def main() -> None:
    app()
