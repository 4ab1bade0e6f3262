"""What every command shares: the exit codes, ``fail()``, the common options, and opening the robot target.

Exit codes (README, "What is inside"): 0 ok, 1 failure, 2 usage or configuration error, 3 stopped by a safety
trip or the operator. Errors go to stderr, always through :func:`fail`.

Without ``--robot`` every command runs the same built-in emulated robot, in the form the command needs
(``minitaur_hil.target.Emulation``): :data:`RobotOpt` says so for the commands that need physics,
:data:`DeviceRobotOpt` for those that only talk to the bus.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, NoReturn

import typer

from minitaur_hil.exit_codes import ExitCode
from minitaur_hil.target import Emulation

if TYPE_CHECKING:
    from minitaur_hil.can.stand_rig import StandRig
    from minitaur_hil.config import RobotConfig
    from minitaur_hil.control.reset_command import ResetCommand
    from minitaur_hil.emulator.render import VideoTape
    from minitaur_hil.logs.live import LiveView
    from minitaur_hil.target import BusConnection, RobotTarget

__all__ = [
    "BusOpt",
    "DeviceRobotOpt",
    "ExitCode",
    "FoxgloveOpt",
    "RobotOpt",
    "VideoOpt",
    "YesOpt",
    "connected",
    "fail",
    "finite",
    "info",
    "live_view",
    "load_robot",
    "reply_timeout_option",
    "require_auto_reset_allowed",
    "resolve",
    "video_tape",
    "warn",
]


def fail(message: str, code: ExitCode | int = ExitCode.FAILURE) -> NoReturn:
    """Print ``error: message`` on stderr and exit with ``code`` (the message is plain text, not markup)."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(int(code))


ResetCommandOpt = Annotated[
    str | None,
    typer.Option(
        "--reset-command",
        help="Between episodes, run this shell command instead of asking: a gantry, a stand-up routine, or "
        "`minitaur-hil emulate reset --control HOST:PORT` for a separate emulator. Exit 0 means the robot is "
        "back (the pre-flight then checks it); anything else, or a failed pre-flight, brings the prompt back. "
        "Refused with --auto-reset.",
    ),
]
ResetTimeoutOpt = Annotated[
    float,
    typer.Option(
        "--reset-timeout",
        min=0.1,
        max=3600.0,
        help="Seconds the reset command may take before the prompt takes over.",
    ),
]


FoxgloveOpt = Annotated[
    str | None,
    typer.Option(
        "--foxglove",
        metavar="[HOST:]PORT",
        help="Serve the live view on a Foxglove WebSocket server (Foxglove: Open connection, ws://HOST:PORT): the "
        "channels the episode logs carry, as the robot runs. PORT alone listens on 127.0.0.1 only; "
        "0.0.0.0:PORT on every interface; port 0 picks a free one (printed). Off by default; needs the "
        "'live' extra (foxglove-sdk). The control loop never waits on a viewer (a slow one loses steps, counted).",
    ),
]


@contextmanager
def live_view(address: str | None) -> Iterator[LiveView | None]:
    """The ``--foxglove`` live view while the command runs (None without the option); exit 2 for a bad
    address, a port in use or the SDK missing. Says where to connect and, at the end, what it dropped."""
    if address is None:
        yield None
        return
    from minitaur_hil.logs.live import LiveView, LiveViewError, parse_address

    try:
        view = LiveView(*parse_address(address))
    except LiveViewError as exc:
        fail(str(exc), ExitCode.USAGE)
    info(f"live view: {view.url} (Foxglove: Open connection)")
    if view.host not in ("127.0.0.1", "localhost", "::1"):
        # Foxglove's WebSocket protocol has no authentication: off loopback, anyone who reaches the port watches.
        warn(f"live view on {view.host}: no authentication, anyone on that network can watch the robot; "
             "use PORT alone (loopback) and an SSH tunnel where the network is not yours")  # fmt: skip
    try:
        yield view
    finally:
        view.close()
        if view.drops:
            warn(f"live view: {view.drops} steps dropped (the viewer fell behind; the logs have them all)")


VideoOpt = Annotated[
    Path | None,
    typer.Option(
        "--video",
        metavar="FILE.mp4",
        dir_okay=False,
        help="Also write a video of every episode, in order (H.264 MP4, 480x360, real time at 50 fps): the "
        "robot replayed from each step's measured pose and joint angles in pybullet's headless renderer, as "
        "`minitaur-hil render` draws an episode log; rendered after the episodes, so the loop never waits on "
        "it. Needs the 'video' extra (imageio-ffmpeg).",
    ),
]


@contextmanager
def video_tape(path: Path | None) -> Iterator[VideoTape | None]:
    """The ``--video`` sink while the command runs (None without the option); at the end, the video."""
    if path is None:
        yield None
        return
    from minitaur_hil.emulator.render import RenderError, VideoTape, write_video

    tape = VideoTape()
    try:
        yield tape
    finally:
        stills = tape.stills()
        if stills:
            info(f"rendering {len(stills)} steps to {path} ...")
            try:
                video = write_video(stills, path)
            except RenderError as exc:
                warn(f"no video: {exc}")
            else:
                info(f"{video.path}: {video.frames} frames, {video.frames / video.fps:.1f} s "
                     f"(rendered in {video.seconds:.1f} s)")  # fmt: skip
        else:
            warn(f"no video written to {path}: no step had a tracked pose")


def reset_command(command: str | None, timeout_s: float, auto_reset: bool | None) -> ResetCommand | None:
    """The ``--reset-command`` of a command, checked (exit 2 for an empty one, or beside ``--auto-reset``)."""
    if command is None:
        return None
    if auto_reset:
        fail("--reset-command and --auto-reset: choose one", ExitCode.USAGE)
    from minitaur_hil.control.reset_command import ResetCommand

    try:
        return ResetCommand(command, timeout_s)
    except ValueError as exc:
        fail(f"--reset-command: {exc}", ExitCode.USAGE)


def require_auto_reset_allowed(auto_reset: bool, is_emulated: bool) -> None:
    """Exit (usage error, on stderr) for ``--auto-reset`` on hardware: the library's one check, before the
    command loads anything else."""
    from minitaur_hil.control.operator_flow import RunStopError, check_auto_reset

    try:
        check_auto_reset(auto_reset, is_emulated)
    except RunStopError as exc:
        fail(str(exc), exc.exit_code)


def warn(message: str) -> None:
    """Print ``warning: message`` on stderr."""
    typer.secho(f"warning: {message}", fg=typer.colors.YELLOW, err=True)


def info(message: str) -> None:
    """A line about what the command is doing (where it connects), on stderr, so stdout keeps the results."""
    typer.secho(message, fg=typer.colors.CYAN, err=True)


# -- options --------------------------------------------------------------------------------------------

RobotOpt = Annotated[
    Path | None,
    typer.Option(
        "--robot",
        help="Robot TOML file (see examples/). Default: none, i.e. the built-in emulated robot as "
        f"{Emulation.PHYSICS}.",
        exists=True,
        dir_okay=False,
    ),
]
DeviceRobotOpt = Annotated[
    Path | None,
    typer.Option(
        "--robot",
        help="Robot TOML file (its [bus], [[motors]], [imu] and calibration). Default: none, i.e. the built-in "
        f"emulated robot as {Emulation.DEVICES}.",
        exists=True,
        dir_okay=False,
    ),
]
BusOpt = Annotated[
    str | None,
    typer.Option(
        "--bus",
        envvar="MINITAUR_HIL_BUS",
        help="Bus spec, overrides the robot file: virtual:NAME, socketcan:can0, socketcand:HOST:PORT. "
        "Default: from --robot, else the light rig.",
    ),
]
YesOpt = Annotated[bool, typer.Option("--yes", "-y", help="Answer yes to every confirmation (scripted use).")]


def finite(value: float | None) -> float | None:
    """An option callback (``typer.Option(..., callback=finite)``): exit 2 naming the option for nan or ±inf.

    click's ``min``/``max`` let nan through (every comparison with it is false), so a range alone is not
    enough; give both."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"must be a finite number, got {value}")
    return value


def reply_timeout_option() -> typer.models.OptionInfo:
    """``--reply-timeout-ms``: the deadline for all replies of one bus cycle (each command sets its default)."""
    info: typer.models.OptionInfo = typer.Option(
        "--reply-timeout-ms",
        min=0.1,
        max=1000.0,
        help="Deadline for all replies of one bus cycle, in milliseconds.",
    )
    return info


# -- the robot target -----------------------------------------------------------------------------------


def load_robot(robot: Path | None) -> RobotConfig:
    """The robot file's config (None: the built-in emulated robot); exit 2 with the reason for a bad file."""
    from minitaur_hil.config import RobotConfigError, load_robot_config

    try:
        return load_robot_config(robot)
    except RobotConfigError as err:
        fail(str(err), ExitCode.USAGE)


def resolve(
    robot: Path | None,
    bus: str | None = None,
    calibration: Path | None = None,
    *,
    uncalibrated_ok: bool = False,
) -> RobotTarget:
    """``minitaur_hil.target.resolve_target``, or exit 2 with the reason (robot file, bus spec, calibration)."""
    from minitaur_hil.calibration.model import CalibrationError
    from minitaur_hil.can.spec import BusSpecError
    from minitaur_hil.config import RobotConfigError
    from minitaur_hil.target import resolve_target

    try:
        return resolve_target(robot, bus, calibration, uncalibrated_ok=uncalibrated_ok)
    except (RobotConfigError, BusSpecError, CalibrationError) as err:
        fail(str(err), ExitCode.USAGE)


@contextmanager
def connected(
    target: RobotTarget, *, prepare_rig: Callable[[StandRig], None] | None = None, announce: bool = True
) -> Iterator[BusConnection]:
    """``minitaur_hil.target.connect``, first saying where (on stderr, unless ``announce`` is False: the
    command said it already); a bus that cannot open is exit 2."""
    import can

    from minitaur_hil.can.spec import BusSpecError
    from minitaur_hil.target import connect

    if announce:
        info(target.description)
    with ExitStack() as stack:
        try:
            conn = stack.enter_context(connect(target, prepare_rig=prepare_rig))
        except (BusSpecError, OSError, can.CanError) as err:
            fail(f"cannot open the bus: {err}", ExitCode.USAGE)
        yield conn
