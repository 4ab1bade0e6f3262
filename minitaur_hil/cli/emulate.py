"""CLI: ``minitaur-hil emulate`` — the emulated Minitaur as its own process; ``emulate reset|push|fault|status``
talk to a running one over its emulator-only control channel (never the CAN bus)."""

import json
import signal
import sys
import time
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from minitaur_hil.cli.common import ExitCode, FoxgloveOpt, fail, live_view

if TYPE_CHECKING:
    from minitaur_hil.logs.live import LiveView

DEFAULT_SOCKETCAND_PORT = 29536
DEFAULT_CONTROL_PORT = 29537
DEFAULT_NATNET_PORT = 1510

emulate_app = typer.Typer(
    name="emulate",
    help="Run the emulated Minitaur (pybullet behind the robot's CAN and NatNet protocols), or control a "
    "running one.",
    rich_markup_mode="rich",
    invoke_without_command=True,
)


class ClockChoice(StrEnum):
    lockstep = "lockstep"
    realtime = "realtime"


ControlOption = Annotated[
    str,
    typer.Option(
        "--control",
        help=f"HOST:PORT of the emulator's control channel (default 127.0.0.1:{DEFAULT_CONTROL_PORT}).",
    ),
]


def _auto_can() -> str:
    from minitaur_hil.can.spec import kernel_has_can

    has_can, _ = kernel_has_can()
    if has_can and Path("/sys/class/net/vcan0").exists():
        return "socketcan:vcan0"
    return f"socketcand:127.0.0.1:{DEFAULT_SOCKETCAND_PORT}"


@emulate_app.callback()
def emulate(
    ctx: typer.Context,
    *,
    can: Annotated[
        str,
        typer.Option(
            help="CAN transport: 'auto' (socketcan:vcan0 where the kernel has it, else the socketcand "
            f"server on 127.0.0.1:{DEFAULT_SOCKETCAND_PORT}), socketcan:CHANNEL, socketcand:HOST:PORT "
            "(served here; PORT 0 = free), or virtual:NAME (in-process only).",
        ),
    ] = "auto",
    clock: Annotated[
        ClockChoice,
        typer.Option(
            help="lockstep: physics advances one control period per full set of 8 motor "
            "commands; realtime: physics paced to the wall clock at 1 kHz."
        ),
    ] = ClockChoice.realtime,
    control_period: Annotated[
        float,
        typer.Option(help="Lockstep: sim seconds advanced per full command set (the bus cycle period), s."),
    ] = 0.02,
    terrain: Annotated[
        str, typer.Option(help="flat, slope:DEG (ramp up; negative = down), blocks:N, steps:H (metres).")
    ] = "flat",
    seed: Annotated[int, typer.Option(help="Seed of the terrain layout, randomisation and faults.")] = 0,
    randomize: Annotated[
        bool, typer.Option(help="Randomise masses, friction, battery voltage, motor strength per reset.")
    ] = False,
    gui: Annotated[bool, typer.Option(help="Open the pybullet window to watch the robot.")] = False,
    natnet: Annotated[bool, typer.Option(help="Stream the base pose over NatNet (Y-up, 120 Hz).")] = True,
    natnet_host: Annotated[str, typer.Option(help="Address the NatNet server binds to.")] = "127.0.0.1",
    natnet_port: Annotated[
        int, typer.Option(help=f"NatNet command port (Motive's is {DEFAULT_NATNET_PORT}; 0 = free).")
    ] = DEFAULT_NATNET_PORT,
    control_port: Annotated[
        int, typer.Option(help="Port of the emulator-only control channel on 127.0.0.1 (0 = free).")
    ] = DEFAULT_CONTROL_PORT,
    held: Annotated[
        bool,
        typer.Option(
            "--held/--not-held",
            help="After start and every `emulate reset`, hold the robot still in its start pose (standing, as "
            "an operator holds a robot that is switched off) until a motor is enabled, then let go; disabled "
            "again, it falls as a real one would, until the next reset. --not-held: it collapses at once.",
        ),
    ] = True,
    write_robot: Annotated[
        Path | None,
        typer.Option(
            "--write-robot",
            help="Write a robot file (mode hardware) for this emulator's addresses and exit with it serving: "
            "`--robot FILE` then runs any command against it over the real protocols.",
            dir_okay=False,
        ),
    ] = None,
    duration: Annotated[
        float, typer.Option(help="Stop after this many wall-clock seconds (0 = run until Ctrl-C).")
    ] = 0.0,
    json_out: Annotated[
        bool, typer.Option("--json", help="Print the addresses as one JSON line (for scripts).")
    ] = False,
    foxglove: FoxgloveOpt = None,
) -> None:
    """Run the emulated robot until Ctrl-C, printing where to connect (CAN, NatNet, control).

    The robot on the bench: real time (the clock a robot file's loop runs on), held in its start pose while its
    motors are off (--held), put back there by `emulate reset`. --clock lockstep advances the physics per full
    set of motor commands instead: for scripts that drive the bus themselves, not for a robot file's real-time
    loop (refused over a socket transport for that reason)."""
    if ctx.invoked_subcommand is not None:
        return
    from minitaur_hil.emulator import Emulator, EmulatorConfig
    from minitaur_hil.emulator.randomization import RandomizationRanges

    spec = _auto_can() if can == "auto" else can
    if clock is ClockChoice.lockstep and write_robot is not None:
        fail(
            "--write-robot needs --clock realtime: a robot file runs the real-time loop (a command every "
            "5 ms), and lockstep steps the physics on the bus thread per command set, slower than that",
            ExitCode.USAGE,
        )
    try:
        config = EmulatorConfig(
            can=spec,
            clock=clock.value,
            seed=seed,
            terrain=terrain,
            gui=gui,
            natnet=natnet,
            natnet_host=natnet_host,
            natnet_port=natnet_port,
            control_period_s=control_period,
            control_port=control_port,
            randomization=RandomizationRanges.minitaur_v0() if randomize else RandomizationRanges(),
            held_until_enabled=held,
        )
        emulator = Emulator(config)
    except ValueError as exc:
        from pydantic import ValidationError

        from minitaur_hil.rl.config import describe_errors

        fail(f"{describe_errors(exc) if isinstance(exc, ValidationError) else exc}", ExitCode.USAGE)
    try:
        emulator.start()
    except OSError as exc:
        emulator.close()
        fail(f"cannot serve the emulator: {exc}", ExitCode.FAILURE)
    previous: dict[int, Any] = {}
    try:  # `kill` or a hangup stops it as cleanly as Ctrl-C
        for sig in (signal.SIGTERM, signal.SIGHUP):
            previous[sig] = signal.signal(sig, _stop_on_signal)
    except ValueError:  # not the main thread: leave signals alone
        pass
    try:
        if write_robot is not None:
            write_robot.write_text(robot_file_for(emulator), encoding="utf-8")
        _announce(emulator, json_out)
        if write_robot is not None and not json_out:
            typer.echo(f"robot file: {write_robot} (try: minitaur-hil stand --robot {write_robot})")
        with live_view(foxglove) as view:
            mirror = _Mirror(emulator, view) if view is not None else None
            try:
                _run(emulator, duration, live=not json_out and sys.stdout.isatty())
            finally:
                if mirror is not None:
                    mirror.stop()
    except KeyboardInterrupt:
        pass
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)
        emulator.close()


class _Mirror:
    """The emulated robot's true pose and legs (``/base_pose``, ``/robot_scene``, ``/tf``) on the live view at 50 Hz, from
    a thread of its own: what the physics does, whoever drives the bus."""

    PERIOD_S = 0.02

    def __init__(self, emulator: Any, view: "LiveView") -> None:
        import threading

        self._emulator, self._view = emulator, view
        self._stopped = threading.Event()
        self._thread = threading.Thread(target=self._run, name="foxglove-mirror", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import numpy as np

        from minitaur_hil.logs import channels
        from minitaur_hil.robot.scene import base_transform, robot_scene

        while not self._stopped.wait(self.PERIOD_S):
            s = self._emulator.status()
            if s["base_pos"] is None:
                continue  # stopped physics: nothing true to show until `emulate reset`
            (x, y, z), (qx, qy, qz, qw) = s["base_pos"], s["base_quat"]
            pose = {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}
            self._view.publish(
                {
                    channels.BASE_POSE: {"frame_id": "world", "pose": pose},
                    channels.ROBOT_SCENE: robot_scene(
                        np.array(s["base_pos"]), np.array(s["base_quat"]), np.array(s["motor_q"])
                    ),
                    channels.TF: base_transform(np.array(s["base_pos"]), np.array(s["base_quat"])),
                }
            )

    def stop(self) -> None:
        self._stopped.set()
        self._thread.join(1.0)


def _stop_on_signal(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def robot_file_for(emulator: Any) -> str:
    """A robot file (mode hardware) that reaches this running emulator over its CAN transport and NatNet server,
    with the emulated robot's calibration: the bench recipe, same code path as the real robot."""
    from minitaur_hil.resources import data_dir

    calibration = data_dir("calibration").joinpath("emulated.toml")
    natnet = emulator.natnet_url
    lines = [
        "# Written by `minitaur-hil emulate --write-robot`: the emulator running as its own process.",
        'name = "emulated-minitaur"  # the name the emulated calibration was written for',
        'mode = "hardware"  # the real-robot code path: real time, prompts between episodes',
        f"calibration = {json.dumps(str(calibration))}",
        "",
        "[bus]",
        f"spec = {json.dumps(emulator.can_spec)}",
        "",
        "[mocap]",
        *([f"url = {json.dumps(natnet)}"] if natnet is not None else ["required = false"]),
        "",
        "[rates]",
        "bus_multiple = 4  # 200 Hz bus under the 50 Hz policy: well inside the motors' 25 ms watchdog",
        "",
        "[safety]",
        "# The emulator shares this computer's cores with the command (a robot's computer does not run the",
        "# physics): replies and poses come later than from a robot, so the timing watchdogs get a wider margin",
        "# here. On the robot, keep the defaults (3 cycles, 50 ms, 100 ms, 5 overruns).",
        "can_timeout_cycles = 10",
        "imu_timeout_s = 0.1",
        "mocap_max_age_s = 0.2",
        "overrun_streak = 50",
    ]
    control = emulator.control_address
    if control is not None:
        lines += [
            "",
            f"# Between episodes: --reset-command 'minitaur-hil emulate reset --control {control[0]}:{control[1]}'",
        ]
    return "\n".join(lines) + "\n"


def _announce(emulator: Any, json_out: bool) -> None:
    control = emulator.control_address
    info = {
        "can": emulator.can_spec,
        "natnet": emulator.natnet_url,
        "control": None if control is None else f"{control[0]}:{control[1]}",
        "clock": emulator.config.clock,
        "terrain": emulator.config.terrain,
        "seed": emulator.config.seed,
    }
    if json_out:
        typer.echo(json.dumps(info), nl=True)
        return
    table = Table(title="minitaur-hil emulator: connect here")
    table.add_column("what")
    table.add_column("address / value", no_wrap=True)
    for key, value in info.items():
        table.add_row(key, "-" if value is None else str(value))
    Console().print(table)
    typer.echo("robot config: bus.spec = the can address, mocap.url = the natnet address. Ctrl-C stops.")


def _run(emulator: Any, duration: float, live: bool) -> None:
    """Wait for Ctrl-C (or ``duration``); on a terminal, show a live view of the robot."""
    start = time.monotonic()

    def remaining() -> float:
        return 0.5 if duration <= 0.0 else max(0.0, duration - (time.monotonic() - start))

    if not live:
        while duration <= 0.0 or remaining() > 0.0:
            time.sleep(min(0.05, remaining()))
        return
    from rich.live import Live

    t_sim0, t0 = emulator.sim_time, time.monotonic()
    with Live(_live_table(emulator, 0.0), refresh_per_second=4) as view:
        while duration <= 0.0 or remaining() > 0.0:
            time.sleep(min(0.25, remaining()))
            elapsed = time.monotonic() - t0
            view.update(_live_table(emulator, (emulator.sim_time - t_sim0) / elapsed if elapsed > 0 else 0.0))


def _live_table(emulator: Any, rtf: float) -> Table:
    s = emulator.status()
    table = Table(title="emulator (Ctrl-C stops)")
    for column in (
        "sim time (s)",
        "real-time factor",
        "control steps",
        "base z (m)",
        "roll pitch (rad)",
        "NatNet clients",
        "overruns",
    ):
        table.add_column(column, justify="right")
    clients = len(emulator.natnet.clients) if emulator.natnet is not None else 0
    stopped = s["physics_error"] is not None
    table.add_row(
        f"{s['sim_time']:.2f}",
        f"{rtf:.2f}x",
        str(s["control_steps"]),
        "-" if stopped else f"{s['base_pos'][2]:.3f}",
        "-" if stopped else f"{s['roll']:+.2f} {s['pitch']:+.2f}",
        str(clients),
        str(s["realtime_overruns"]),
    )
    if stopped:
        table.caption = f"STOPPED until `emulate reset`: {s['physics_error']}"
    return table


def _client(control: str) -> Any:
    from minitaur_hil.emulator.control_channel import ControlClient, ControlError

    host, _, port_text = control.rpartition(":")
    try:
        port = int(port_text)
    except ValueError:
        fail(f"--control must be HOST:PORT, got {control!r}", ExitCode.USAGE)
    try:
        return ControlClient(host or "127.0.0.1", port)
    except ControlError as exc:
        fail(f"{exc}", ExitCode.FAILURE)


def _call(control: str, op: str, **args: Any) -> Any:
    from minitaur_hil.emulator.control_channel import ControlError

    with _client(control) as client:
        try:
            return client.request(op=op, **args)
        except ControlError as exc:
            fail(str(exc), ExitCode.USAGE if "Error:" in str(exc) else ExitCode.FAILURE)


_DEFAULT_CONTROL = f"127.0.0.1:{DEFAULT_CONTROL_PORT}"


@emulate_app.command()
def reset(control: ControlOption = _DEFAULT_CONTROL) -> None:
    """Put the emulated robot back in its start pose (re-randomised when --randomize is on)."""
    _call(control, "reset")
    typer.echo("reset")


@emulate_app.command()
def push(
    force: Annotated[float, typer.Argument(help="Force, N (the paper's test: 220).")],
    duration: Annotated[float, typer.Option(help="How long the force acts, sim seconds.")] = 0.5,
    direction: Annotated[
        str, typer.Option(help="left, right, forward or backward, relative to the robot's heading.")
    ] = "left",
    control: ControlOption = _DEFAULT_CONTROL,
) -> None:
    """Push the robot's base with FORCE newtons for --duration seconds."""
    _call(control, "push", force_n=force, duration_s=duration, direction=direction)
    typer.echo(f"pushing {force:g} N {direction} for {duration:g} s")


@emulate_app.command()
def fault(
    knob: Annotated[
        str,
        typer.Argument(
            help="drop_replies, drop_rate, reply_latency_s, corrupt, fault_code, silent, "
            "imu_dropout, imu_drop_next, mocap_loss, mocap_drop_rate, mocap_occluded, mocap_nan; "
            "or 'clear' to remove every fault."
        ),
    ],
    value: Annotated[str, typer.Argument(help="Value: a number, true/false, or a corrupt mode.")] = "",
    motor: Annotated[
        str | None, typer.Option(help="Motor name (FL-L ... BR-R) or index 0..7; default: all.")
    ] = None,
    control: ControlOption = _DEFAULT_CONTROL,
) -> None:
    """Inject a fault (or 'clear' them all) on the running emulator."""
    if knob == "clear":
        _call(control, "clear_faults")
        typer.echo("faults cleared")
        return
    _call(control, "fault", knob=knob, value=_parse_value(value), motor=motor)
    typer.echo(f"{knob} = {value}" + (f" on {motor}" if motor else ""))


def _parse_value(text: str) -> Any:
    lowered = text.strip().lower()
    if lowered in ("true", "on", "yes"):
        return True
    if lowered in ("false", "off", "no", ""):
        return False if lowered else None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


@emulate_app.command()
def status(
    control: ControlOption = _DEFAULT_CONTROL,
    json_out: Annotated[bool, typer.Option("--json", help="Print the raw status as JSON.")] = False,
) -> None:
    """Show sim time, base pose, steps and active faults of the running emulator."""
    result = _call(control, "status")
    if json_out:
        typer.echo(json.dumps(result))
        return
    table = Table(title="emulator status")
    table.add_column("field")
    table.add_column("value")
    for key in ("sim_time", "clock", "control_steps", "realtime_overruns", "can", "natnet", "terrain"):
        value = result.get(key)
        table.add_row(key, f"{value:.3f}" if isinstance(value, float) else str(value))
    if result.get("physics_error") is not None:
        table.add_row("physics", f"STOPPED until `emulate reset`: {result['physics_error']}")
    else:
        x, y, z = result["base_pos"]
        table.add_row("base x y z (m)", f"{x:.3f} {y:.3f} {z:.3f}")
        table.add_row("roll pitch (rad)", f"{result['roll']:.3f} {result['pitch']:.3f}")
    active = _active_faults(result["faults"])
    table.add_row("faults", ", ".join(active) if active else "none")
    Console().print(table)


def _active_faults(faults: dict[str, Any]) -> list[str]:
    out = []
    for name, knobs in faults.get("motors", {}).items():
        out += [f"{name}.{k}={v}" for k, v in knobs.items() if v not in (0, 0.0, False, "")]
    out += [f"{k}={v}" for k, v in faults.items() if k != "motors" and v not in (0, 0.0, False, "")]
    return out


def register(app: typer.Typer) -> None:
    """Add ``emulate`` (run) and its control sub-commands to the root app."""
    app.add_typer(emulate_app, name="emulate")
