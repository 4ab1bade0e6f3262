"""The ``minitaur-hil`` command. Thin: each command module registers its commands here.

Every command module keeps heavy imports (torch, pybullet, cantools) inside the command functions, so
``minitaur-hil --help`` and the robot-side commands start fast and need neither torch nor pybullet.
"""

from __future__ import annotations

from typing import Annotated

import typer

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
    robot,
    train,
)

app = typer.Typer(
    name="minitaur-hil",
    help="Teach a quadruped to walk with deep RL, on the robot or in the built-in emulator.",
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
    log,
    calibrate,
    curve_keys,
):
    _module.register(app)


def main() -> None:
    app()
