"""``minitaur-hil calibrate motors | imu | show``: calibration from the CLI, interactively or scripted.

Without ``--robot`` (and without ``--bus``) the commands run against the built-in emulated robot as the light
rig: the drivers' device models on a virtual bus, with leg physics, so they can be tried anywhere;
``--demo-seed`` hides random offsets and biases for the procedure to find, ``--demo-flip`` mounts motors the
wrong way round.

Exit codes: 0 written, 1 refused (noisy, moving, out of range, fault, no reply) or declined, 2 usage or
config error (bad robot file, output exists, a shipped file named as output), 3 safety stop during the
direction check (a fault or a silent motor stopped the motion; the motors were disabled).
"""

import math
import random
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, NoReturn

import typer

from minitaur_hil.cli.common import (
    BusOpt,
    DeviceRobotOpt,
    ExitCode,
    YesOpt,
    connected,
    fail,
    info,
    reply_timeout_option,
    resolve,
)

if TYPE_CHECKING:
    from collections.abc import Callable

    from rich.console import Console

    from minitaur_hil.calibration.model import Calibration
    from minitaur_hil.calibration.refusal import CalibrationRefusedError
    from minitaur_hil.can.motor_bus import MotorBus
    from minitaur_hil.can.stand_rig import StandRig
    from minitaur_hil.target import RobotTarget

FromOpt = Annotated[
    Path | None,
    typer.Option(
        "--from",
        help="Calibration to start from (CAN IDs, range sets, assumed directions, IMU axis mapping). Default: "
        "the robot file's calibration, else its motor configs; without a robot the shipped emulated one.",
        exists=True,
        dir_okay=False,
    ),
]
OutputOpt = Annotated[
    Path,
    typer.Option(
        "--output",
        "-o",
        help="Where to write the calibration TOML (required; never a shipped file).",
        dir_okay=False,
    ),
]
ForceOpt = Annotated[
    bool,
    typer.Option(
        "--force",
        help="Replace an existing output even when starting --from another file (an existing output is "
        "otherwise updated in place, after a confirmation).",
    ),
]
ReplyTimeoutOpt = Annotated[float, reply_timeout_option()]
DemoSeedOpt = Annotated[
    int | None,
    typer.Option("--demo-seed", help="Light rig only: hide random offsets / biases drawn with this seed."),
]


def _console() -> "Console":
    from rich.console import Console

    return Console()


def _check_output(output: Path, force: bool, start_from: Path | None, yes: bool, section: str) -> Path | None:
    """Exit 2 before any motor is touched if the result could not be written; return where to start from.

    An existing output without ``--from`` is updated in place: it is the starting calibration and only the
    ``section`` this command measures changes. Replacing it with a result started from another file needs
    ``--force``.
    """
    from minitaur_hil.calibration.model import is_shipped_file

    if is_shipped_file(output):
        fail(f"{output} is a shipped read-only calibration file: name a path of your own", ExitCode.USAGE)
    if not output.exists():
        return start_from
    same = start_from is not None and start_from.resolve() == output.resolve()
    if start_from is not None and not same and not force:
        fail(
            f"{output} exists: pass --force to replace it with a result started from {start_from}",
            ExitCode.USAGE,
        )
    if start_from is None or same:
        if not (force or _ask(f"{output} exists: update its {section} section in place?", yes)):
            fail("declined; nothing was written", ExitCode.FAILURE)
        return output
    return start_from


def _target(robot: Path | None, bus: str | None, start_from: Path | None) -> "RobotTarget":
    """The target with its starting calibration: ``--from``, else the robot file's (if written yet), else the
    robot's motor configs (on a bus) or the shipped emulated one (the emulated robot)."""
    return resolve(robot, bus, start_from, uncalibrated_ok=True)


def _open(
    stack: ExitStack,
    target: "RobotTarget",
    reply_timeout_ms: float,
    prepare: "Callable[[StandRig], None]",
) -> "tuple[MotorBus, StandRig | None]":
    """Open the bus inside ``stack`` (exit 2 when it cannot be opened) and a ``MotorBus`` on raw motor configs
    (positions as the motors report them) with the IMU decoder; the light rig when there is no robot."""
    conn = stack.enter_context(connected(target, prepare_rig=prepare, announce=False))
    motor_bus = stack.enter_context(conn.motor_bus(reply_timeout_ms / 1e3, raw=True))
    return motor_bus, conn.rig


def _ask(question: str, yes: bool) -> bool:
    from rich.prompt import Confirm

    if yes:
        typer.echo(f"{question} [yes: --yes]")
        return True
    return Confirm.ask(question, default=False)


def _refused(err: "CalibrationRefusedError") -> NoReturn:
    from minitaur_hil.calibration.report import refusal_table

    _console().print(refusal_table(err.problems))
    stopped = any(p.reason == "aborted" for p in err.problems)
    fail(
        "calibration refused; nothing was written" + ("; motors disabled" if stopped else ""),
        ExitCode.STOPPED if stopped else ExitCode.FAILURE,
    )


def _save(calibration: "Calibration", output: Path) -> None:
    """Write the result; ``_check_output`` has already decided that an existing file may be replaced."""
    from minitaur_hil.calibration.model import CalibrationError, save_calibration

    try:
        written = save_calibration(calibration, output, overwrite=True)
    except (CalibrationError, OSError) as err:
        fail(str(err), ExitCode.USAGE)
    typer.secho(f"wrote {written}", fg=typer.colors.GREEN)


class _OperatorObserver:
    """The operator watches each leg during the direction check and says which way it moved."""

    def __init__(self, console: "Console") -> None:
        self.console = console

    def before(self, motor: str, expectation: str, step_rad: float) -> None:
        del step_rad  # the expectation says it in words
        self.console.print(f"[bold]Watch {motor}[/bold]. {expectation}.")

    def after(self, motor: str) -> int:
        from rich.prompt import Prompt

        answer = Prompt.ask(
            f"Did {motor}'s upper link move as described (yes), the other way (opposite), or not at all (none)?",
            choices=["yes", "opposite", "none"],
            default="none",
        )
        return {"yes": 1, "opposite": -1, "none": 0}[answer]


def motors(
    output: OutputOpt,
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    start_from: FromOpt = None,
    force: ForceOpt = False,
    yes: YesOpt = False,
    direction_check: Annotated[
        bool,
        typer.Option(
            "--direction-check/--no-direction-check",
            help="After the offsets, enable the motors and move each one a little to check its direction "
            "(needs a person watching on a real robot).",
        ),
    ] = True,
    step_deg: Annotated[
        float,
        typer.Option(min=1.0, max=17.0, help="Direction-check motion, degrees of joint angle."),
    ] = 6.0,
    kp: Annotated[float, typer.Option(min=0.1, max=10.0, help="Direction-check stiffness, N·m/rad.")] = 2.0,
    kd: Annotated[float, typer.Option(min=0.0, max=1.0, help="Direction-check damping, N·m·s/rad.")] = 0.05,
    motion_s: Annotated[
        float, typer.Option(min=0.2, max=10.0, help="Duration of each motion (out, and back), s.")
    ] = 1.0,
    samples: Annotated[
        int,
        typer.Option(min=5, max=1000, help="Position polls per motor at the reference pose."),
    ] = 50,
    pose_rad: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=math.pi,
            help="Joint angle of the reference pose, rad (π/2 ≈ 1.5708: see calibration/FORMAT.md).",
        ),
    ] = math.pi / 2,
    reply_timeout_ms: ReplyTimeoutOpt = 50.0,
    demo_seed: DemoSeedOpt = None,
    demo_flip: Annotated[
        list[str] | None,
        typer.Option(
            "--demo-flip", help="Light rig only: mount this motor the wrong way round (repeatable)."
        ),
    ] = None,
) -> None:
    """Calibrate the motors: offsets from the reference pose, then a direction check.

    1. The motors stay disabled while you put every leg in the reference pose (calibration/FORMAT.md: both
       upper links horizontal, toe below the hip).
    2. Each motor is read with zero-gain polls (no torque); the tool refuses noisy, moving, out-of-range,
       faulted or silent motors.
    3. After your confirmation the motors are enabled at low gain and each moves a few degrees and back while
       you watch which way it goes.

    Exit 0 written, 1 refused or declined, 2 usage or config error, 3 a fault or a silent motor stopped the
    direction check (the motors were disabled).
    """
    from minitaur_hil.calibration.direction_check import RigObserver
    from minitaur_hil.calibration.motors import (
        DirectionCheckSettings,
        MotionObserver,
        ReadingLimits,
        calibrate_motors,
    )
    from minitaur_hil.calibration.refusal import CalibrationRefusedError
    from minitaur_hil.calibration.report import motor_table
    from minitaur_hil.can.motor_bus import MotorBusError

    start_from = _check_output(output, force, start_from, yes, "motor")
    target = _target(robot, bus, start_from)
    console = _console()
    info(target.description)
    if not target.is_emulated and yes and direction_check:
        fail(
            "--yes on a robot cannot watch the legs: add --no-direction-check (directions stay unverified)", 2
        )
    if demo_flip and not target.is_emulated:
        fail("--demo-flip is for the light rig only", ExitCode.USAGE)
    unknown = [n for n in demo_flip or [] if n not in target.calibration.motor_names()]
    if unknown:
        fail(
            f"--demo-flip: unknown motor(s) {unknown}; motors: {target.calibration.motor_names()}",
            ExitCode.USAGE,
        )
    console.print(
        f"Reference pose: every joint at {pose_rad:.4f} rad ({math.degrees(pose_rad):.0f}°): each leg's two upper "
        "links horizontal, inner one forward, outer one backward, toe plumb below the hip (calibration/FORMAT.md)."
    )
    if not _ask(
        "Are all legs in the reference pose, robot on its stand, hands off? Motors stay disabled.", yes
    ):
        fail("declined: put the legs in the reference pose and run again", ExitCode.FAILURE)

    def prepare(rig: "StandRig") -> None:
        rng = random.Random(demo_seed)
        for motor in target.calibration.motors:
            rig.set_joint(motor.name, noise_std=0.0002)  # a real encoder's jitter at rest
            if demo_seed is not None:
                rig.set_joint(motor.name, encoder_offset=round(rng.uniform(-0.5, 0.5), 4))
            if motor.name in (demo_flip or []):
                rig.set_joint(motor.name, direction=-motor.direction)
        rig.pose(pose_rad)

    pose = dict.fromkeys(target.calibration.motor_names(), pose_rad)
    settings = (
        DirectionCheckSettings(step_rad=math.radians(step_deg), duration_s=motion_s, kp=kp, kd=kd)
        if direction_check
        else None
    )
    with ExitStack() as stack:
        motor_bus, rig = _open(stack, target, reply_timeout_ms, prepare)
        observer: MotionObserver = RigObserver(rig) if rig is not None else _OperatorObserver(console)
        try:
            result = calibrate_motors(
                motor_bus,
                target.calibration,
                pose=pose,
                limits=ReadingLimits(samples=samples),
                direction_check=settings,
                observer=observer,
                confirm_motion=lambda message: _ask(message, yes),
            )
        except CalibrationRefusedError as err:
            _refused(err)
        except MotorBusError as err:
            fail(str(err), ExitCode.FAILURE)
        hidden = {n: rig.joints[n].truth for n in rig.joints} if rig is not None else None
    console.print(
        motor_table(target.calibration, result.calibration, result.readings, result.flipped(), hidden)
    )
    for warning in result.warnings:
        console.print(f"[yellow]warning:[/yellow] {warning}")
    _save(result.calibration, output)


def imu(
    output: OutputOpt,
    robot: DeviceRobotOpt = None,
    bus: BusOpt = None,
    start_from: FromOpt = None,
    force: ForceOpt = False,
    yes: YesOpt = False,
    duration_s: Annotated[
        float,
        typer.Option("--duration", min=0.5, max=120.0, help="How long to measure at rest, s."),
    ] = 5.0,
    reply_timeout_ms: ReplyTimeoutOpt = 50.0,
    demo_seed: DemoSeedOpt = None,
    demo_wobble_deg: Annotated[
        float,
        typer.Option("--demo-wobble-deg", min=0.0, max=10.0, help="Light rig only: rock the robot (deg)."),
    ] = 0.0,
) -> None:
    """Calibrate the IMU: the robot at rest on a level surface for --duration seconds.

    The mean roll and pitch become the offsets, the mean roll and pitch rates the gyro bias (after the
    starting calibration's axis mapping). Refuses when the robot moves, the surface is not level or the IMU
    sends no fresh samples. The motors stay disabled (zero-gain polls carry the bus).
    """
    from minitaur_hil.calibration.imu import RestLimits, calibrate_imu, pump_through_motor_bus
    from minitaur_hil.calibration.refusal import CalibrationRefusedError
    from minitaur_hil.calibration.report import imu_table
    from minitaur_hil.can.stand_rig import ImuTruth

    start_from = _check_output(output, force, start_from, yes, "IMU")
    target = _target(robot, bus, start_from)
    console = _console()
    info(target.description)
    console.print(
        "The motors get zero-gain polls while the IMU is read: an enabled motor would go limp, so the robot "
        "must rest on its body or a level stand, not stand on its legs."
    )
    if not _ask(f"Robot on a level surface, at rest, nobody touching it, for {duration_s:.1f} s?", yes):
        fail("declined", ExitCode.FAILURE)

    def prepare(rig: "StandRig") -> None:
        rng = random.Random(demo_seed)
        base = target.calibration.imu
        truth = ImuTruth(
            roll_offset=base.roll_offset,
            pitch_offset=base.pitch_offset,
            roll_rate_bias=base.roll_rate_bias,
            pitch_rate_bias=base.pitch_rate_bias,
            angle_noise_std=0.0003,
            rate_noise_std=0.004,
            wobble_rad=math.radians(demo_wobble_deg),
        )
        if demo_seed is not None:
            truth.roll_offset, truth.pitch_offset = rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03)
            truth.roll_rate_bias, truth.pitch_rate_bias = rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02)
        rig.set_imu(truth)

    with ExitStack() as stack:
        motor_bus, rig = _open(stack, target, reply_timeout_ms, prepare)
        try:
            result = calibrate_imu(
                pump_through_motor_bus(motor_bus),
                target.calibration,
                limits=RestLimits(duration_s=duration_s),
            )
        except CalibrationRefusedError as err:
            _refused(err)
        truth = rig.imu_truth if rig is not None else None
    console.print(imu_table(result.calibration, result.statistics, truth))
    _save(result.calibration, output)


def show(
    path: Annotated[
        Path, typer.Argument(help="Calibration TOML file to validate and print.", dir_okay=False)
    ],
) -> None:
    """Validate a calibration file and print it as tables. Exit 2 with the offending field if it is invalid."""
    from minitaur_hil.calibration.model import CalibrationError, load_calibration
    from minitaur_hil.calibration.report import calibration_view

    try:
        cal = load_calibration(path)
    except CalibrationError as err:
        fail(str(err), ExitCode.USAGE)
    _console().print(calibration_view(cal, str(path)))


def register(app: typer.Typer) -> None:
    """Add the ``calibrate`` command group to the root app."""
    sub = typer.Typer(
        help="Calibrate motor offsets and directions and the IMU (the light rig when no robot is configured).",
        no_args_is_help=True,
    )
    sub.command()(motors)
    sub.command()(imu)
    sub.command()(show)
    app.add_typer(sub, name="calibrate")
