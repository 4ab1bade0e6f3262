"""CLI commands ``stand`` and ``walk``: run the robot (or the built-in emulator) with a live view of its state and
of the safety supervisor.

Exit codes: 0 ok (time limit, operator stop), 1 failure (pre-flight failed, an error), 2 usage or config error,
3 safety trip (a watchdog ended an episode, or a SafeStop could not confirm every motor disabled).
"""

import contextlib
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table

from minitaur_hil.cli.common import (
    ExitCode,
    FoxgloveOpt,
    ResetCommandOpt,
    ResetTimeoutOpt,
    RobotOpt,
    VideoOpt,
    fail,
    live_view,
    load_robot,
    require_auto_reset_allowed,
    reset_command,
    video_tape,
)

if TYPE_CHECKING:
    from minitaur_hil.config import RobotConfig
    from minitaur_hil.control.loop import ControlLoop
    from minitaur_hil.control.opened_robot import OpenedRobot
    from minitaur_hil.control.preflight import PreflightReport
    from minitaur_hil.safety.operator import OperatorStop

PriorityOption = Annotated[
    int,
    typer.Option(
        "--rt-priority",
        min=0,
        max=99,
        help="Linux: run the control loop under SCHED_FIFO at this priority (1..99; needs root or "
        "CAP_SYS_NICE), as on the robot's computer. Default: 0 = normal scheduling.",
    ),
]
ClockOption = Annotated[
    str | None,
    typer.Option(
        "--clock",
        help="Emulator only: 'lockstep' (as fast as physics) or 'realtime'. Default: the robot file's.",
    ),
]


def _console() -> Console:
    return Console(highlight=False)


def _load(robot: Path | None, clock: str | None) -> "RobotConfig":
    """The robot file's config with ``--clock`` applied; exit 2 with the reason for a bad file or option."""
    config = load_robot(robot)
    if clock is not None:
        if not config.is_emulated:
            fail(f"--clock: only for the emulator (mode = 'emulator'), not {robot}", ExitCode.USAGE)
        if clock not in ("lockstep", "realtime"):
            fail(f"--clock: {clock!r} is not 'lockstep' or 'realtime'", ExitCode.USAGE)
        emulator = config.emulator.model_copy(update={"clock": clock})
        config = config.model_copy(update={"emulator": emulator})
    return config


def _open(config: "RobotConfig") -> "OpenedRobot":
    """Open the robot target of ``config`` (the pybullet emulator without a robot file); exit 1 if it will not."""
    from minitaur_hil.control.opened_robot import describe, open_robot

    try:
        session = open_robot(config)
    except Exception as err:  # noqa: BLE001 - a bus that will not open, a bad calibration file
        fail(f"cannot open the robot: {err}", ExitCode.FAILURE)
    facts = describe(session)
    _console().print("  ".join(f"[bold]{k}[/bold] {v}" for k, v in facts.items()))
    return session


def _priority(priority: int, session: "OpenedRobot") -> None:
    """Raise the control thread's priority (after the emulator's threads started, so they keep theirs). Not in
    lockstep: a loop that never sleeps must not run under SCHED_FIFO."""
    from minitaur_hil.control.clock import request_realtime_priority

    if not priority:
        return
    if not session.clock.realtime:
        _console().print(
            "[yellow]--rt-priority ignored in lockstep (no deadline, the loop never sleeps)[/yellow]"
        )
        return
    if not request_realtime_priority(priority):
        _console().print(f"[yellow]SCHED_FIFO {priority} not permitted: running at normal priority[/yellow]")


def _preflight_table(report: "PreflightReport") -> Table:
    from minitaur_hil.control.operator_flow import preflight_table

    table: Table = preflight_table(report)
    return table


def _status_view(loop: "ControlLoop") -> Group:
    """The live table: motors, IMU, mocap, safety and timing, from the loop's latest status."""
    status = loop.status
    motors = Table(title="motors", title_justify="left")
    for column in ("motor", "q rad", "q_des rad", "qd rad/s", "tau N·m", "temp °C", "fault", "reply"):
        motors.add_column(column, justify="right")
    if status is not None:
        m = status.motors
        names = [c.name for c in loop.config.motors]
        for i, name in enumerate(names):
            motors.add_row(
                name,
                f"{m.q[i]:+.3f}",
                f"{status.q_des[i]:+.3f}",
                f"{m.qd[i]:+.2f}",
                f"{m.tau[i]:+.2f}",
                f"{m.temperature[i]:.0f}",
                str(m.fault[i]) if m.fault[i] else "-",
                "ok" if m.fresh[i] else "[red]missed[/red]",
            )
    state = Table(title="state and safety", title_justify="left", show_header=False)
    state.add_column("what")
    state.add_column("value")
    if status is not None:
        imu = status.imu
        state.add_row(
            "mode", f"{status.mode}  episode {status.episode}  step {max(status.step, 0)}  t {status.t:.2f} s"
        )
        state.add_row(
            "IMU",
            f"roll {imu.roll:+.3f}  pitch {imu.pitch:+.3f} rad  rates {imu.roll_rate:+.2f} {imu.pitch_rate:+.2f} rad/s",
        )
        pose = status.pose
        state.add_row(
            "mocap",
            "-"
            if pose is None
            else f"x {pose.pos[0]:+.3f}  y {pose.pos[1]:+.3f}  z {pose.pos[2]:.3f} m"
            f"  {'tracked' if pose.tracked else '[red]untracked[/red]'}",
        )
        state.add_row("safety", "ok" if status.event is None else f"[red]{status.event.reason.value}[/red]")
    timing = loop.timing.summary(last=250)
    state.add_row(
        "timing",
        f"software p50 {timing.software_p50 * 1e3:.2f} / p99 {timing.software_p99 * 1e3:.2f} ms  "
        f"jitter p99 {timing.jitter_p99 * 1e3:.2f} ms  overruns {loop.timing.total_overruns}",
    )
    state.add_row("stop", "q or Ctrl-C: damp, then disable")
    return Group(motors, state)


@contextlib.contextmanager
def _key_stop(operator: "OperatorStop") -> Iterator[None]:
    """On a terminal, 'q' or space requests an operator stop (cbreak mode, restored on exit)."""
    if not sys.stdin.isatty():
        yield
        return
    import select
    import termios
    import tty

    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            ready, _, _ = select.select([sys.stdin], [], [], 0.1)
            if ready and sys.stdin.read(1) in ("q", " "):
                operator.request("key")

    tty.setcbreak(fd)
    thread = threading.Thread(target=watch, name="key-stop", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join(1.0)
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def _ask(console: Console, operator: "OperatorStop") -> Any:
    """The reset prompt's reader: on a terminal it also returns "s" when Ctrl-C or SIGTERM arrives meanwhile
    (the signal handlers only set the operator flag, so a plain input() would wait for Enter)."""

    def ask(text: str) -> str:
        if not sys.stdin.isatty():
            return console.input(text, markup=False)
        import select

        console.print(text, end="", markup=False)
        while not operator.requested:
            ready, _, _ = select.select([sys.stdin], [], [], 0.2)
            if ready:
                return sys.stdin.readline()
        console.print()
        return "s"

    return ask


def _live(loop: "ControlLoop") -> contextlib.AbstractContextManager[Any]:
    stack = contextlib.ExitStack()
    stack.enter_context(_key_stop(loop.operator))
    stack.enter_context(
        Live(get_renderable=lambda: _status_view(loop), refresh_per_second=4, console=_console())
    )
    return stack


def stand(
    robot: RobotOpt = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Seconds to hold the pose. Default: until q or Ctrl-C.")
    ] = None,
    clock: ClockOption = None,
    rt_priority: PriorityOption = 0,
    foxglove: FoxgloveOpt = None,
) -> None:
    """Stand: hold the nominal pose with the paper's gains, with a live view of the robot.

    The nominal pose is swing 0, extension 2.0 rad; the view shows the motors, the IMU, mocap and the safety
    supervisor. Ends with damping, then disable."""
    from minitaur_hil.control.loop import ControlLoop
    from minitaur_hil.control.preflight import run_preflight
    from minitaur_hil.safety.operator import OperatorStop
    from minitaur_hil.safety.reasons import ReasonCode

    config = _load(robot, clock)
    console = _console()
    operator = OperatorStop()
    # From the start: a Ctrl-C, kill or hangup during the opening or the pre-flight must not kill the process
    # while it holds the bus, and a stop asked for then means the stand never begins.
    with operator.signals(), live_view(foxglove) as live, _open(config) as session:
        if session.is_emulated:
            session.reset_robot()
        report = run_preflight(session)
        console.print(_preflight_table(report))
        if not report.ok:
            raise typer.Exit(ExitCode.FAILURE)
        if operator.requested:
            fail(f"stopped before the stand began ({operator.reason}): the motors were never enabled",
                 ExitCode.STOPPED)  # fmt: skip
        loop = ControlLoop(config, session.io, session.clock, operator=operator, sink=live)
        _priority(rt_priority, session)
        if session.is_emulated:
            session.reset_robot()
        if not console.is_terminal:  # a log file or CI has no live view: say that it began
            console.print(f"standing: {'until stopped' if duration is None else f'{duration:g} s'}")
        with _live(loop):
            result = loop.stand(duration_s=duration)
    reason = result.reason
    console.print()
    console.print(f"stand ended: {reason.value}" + (f" — {result.event.message}" if result.event else ""))
    if result.safe_stop is None or not result.safe_stop.confirmed:
        fail("SafeStop did not confirm every motor disabled: cut motor power.", ExitCode.STOPPED)
    if reason not in (ReasonCode.TIME_LIMIT, ReasonCode.OPERATOR_STOP):
        raise typer.Exit(ExitCode.STOPPED)
    if loop.operator.by_signal and loop.operator.reason != "ctrl-c":  # ended from outside: kill, a lost ssh
        raise typer.Exit(ExitCode.STOPPED)


def walk(
    policy: Annotated[
        Path, typer.Option("--policy", help="Exported policy file (minitaur-hil-policy .npz).")
    ],
    robot: RobotOpt = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Number of episodes. Default: 1.")] = 1,
    max_steps: Annotated[
        int | None,
        typer.Option("--max-steps", min=1, help="Policy steps per episode. Default: episode.max_steps."),
    ] = None,
    auto_reset: Annotated[
        bool,
        typer.Option("--auto-reset", help="Emulator only: reset the robot between episodes without asking."),
    ] = False,
    smoothing_episode: Annotated[
        int | None,
        typer.Option(
            "--smoothing-episode",
            min=0,
            help="Episode index for the action-smoothing schedule. Default: past the schedule (no smoothing).",
        ),
    ] = None,
    clock: ClockOption = None,
    rt_priority: PriorityOption = 0,
    reset_cmd: ResetCommandOpt = None,
    reset_timeout: ResetTimeoutOpt = 120.0,
    foxglove: FoxgloveOpt = None,
    video: VideoOpt = None,
) -> None:
    """Walk: run a trained policy for N episodes, with the live view of `stand`.

    The policy runs deterministically (numpy forward pass). Between episodes: Enter continues, s stops, r
    re-runs the pre-flight check."""
    from minitaur_hil.config import RobotConfig
    from minitaur_hil.control.loop import ControlLoop
    from minitaur_hil.control.operator_flow import run_episodes
    from minitaur_hil.control.records import fan_out
    from minitaur_hil.rl.numpy_policy import NumpyPolicy
    from minitaur_hil.robot.observation import ACT_DIM, INPUT_DIM
    from minitaur_hil.safety.reasons import ReasonCode

    resets = reset_command(reset_cmd, reset_timeout, auto_reset)
    config: RobotConfig = _load(robot, clock)
    console = _console()
    require_auto_reset_allowed(auto_reset, config.is_emulated)
    try:
        net = NumpyPolicy.load(policy)
    except (OSError, ValueError, KeyError) as err:
        fail(f"cannot load policy {policy}: {err}", ExitCode.USAGE)
    if net.obs_dim != INPUT_DIM or int(net.action_spec["dim"]) != ACT_DIM:
        fail(
            f"policy {policy} maps {net.obs_dim} → {net.action_spec['dim']}, need {INPUT_DIM} → 8",
            ExitCode.USAGE,
        )
    if max_steps is not None:
        config = config.model_copy(
            update={"episode": config.episode.model_copy(update={"max_steps": max_steps})}
        )
    first = config.legs.smoothing_episodes if smoothing_episode is None else smoothing_episode
    with video_tape(video) as tape, live_view(foxglove) as live, _open(config) as session:
        loop = ControlLoop(config, session.io, session.clock, sink=fan_out(live, tape))
        _priority(rt_priority, session)
        with loop.operator.signals():
            run = run_episodes(
                session,
                loop,
                lambda x: net(x).astype("float64"),
                episodes,
                auto_reset=auto_reset,
                first_index=first,
                say=lambda text: console.print(text, markup=False),
                ask=_ask(console, loop.operator),
                show_preflight=lambda report: console.print(_preflight_table(report)),
                episode_context=lambda index: _live(loop),
                reset_command=resets,
            )
    if run.preflight_failed:
        raise typer.Exit(ExitCode.FAILURE)
    if run.unsafe_stop:
        raise typer.Exit(ExitCode.STOPPED)
    trips = [r for r in run.results if r.reason not in (ReasonCode.TIME_LIMIT, ReasonCode.OPERATOR_STOP)]
    console.print(f"{len(run.results)} episode(s); {len(trips)} ended by a safety trip")
    if trips:
        raise typer.Exit(ExitCode.STOPPED)


def register(app: typer.Typer) -> None:
    """Add ``stand`` and ``walk`` to the root app."""
    app.command("stand")(stand)
    app.command("walk")(walk)
