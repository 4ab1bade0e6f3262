"""`minitaur-hil train | learn | collect`: the training system, in one process or as separate jobs.

Exit codes: 0 done, 1 failure, 2 configuration error, 3 stopped by a safety trip or the operator.
"""

import signal
import threading
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from minitaur_hil.cli.common import (
    ExitCode,
    FoxgloveOpt,
    ResetCommandOpt,
    ResetTimeoutOpt,
    RobotOpt,
    fail,
    live_view,
    load_robot,
    require_auto_reset_allowed,
    reset_command,
)
from minitaur_hil.rl.config import SEED_MAX

console = Console()

RunDirOpt = Annotated[Path | None, typer.Option("--run-dir", help="Run directory [default: runs/TIMESTAMP].")]
ConfigOpt = Annotated[
    Path | None,
    typer.Option("--config", help="Training TOML (seed, total_steps, reward_scale, [sac] overrides).",
                 exists=True, dir_okay=False),
]  # fmt: skip
StepsOpt = Annotated[int | None, typer.Option("--steps", help="Control steps to collect [default: 160000].")]
SeedOpt = Annotated[
    int | None,
    typer.Option("--seed", min=0, max=SEED_MAX, help="Seed of agent, replay and emulator [default: 0]."),
]
ResumeOpt = Annotated[bool, typer.Option("--resume", help="Continue the run in --run-dir where it stopped.")]
BaseOpt = Annotated[
    str,
    typer.Option("--learner", help="Learner host (bind address for `learn`, connect address for `collect`)."),
]
PortOpt = Annotated[int, typer.Option("--port", help="First of three TCP ports: episodes, weights, poses.")]
KeyOpt = Annotated[
    Path | None,
    typer.Option("--key", help="This host's CURVE secret key (NAME.key_secret); required off loopback."),
]
ServerKeyOpt = Annotated[
    Path | None,
    typer.Option("--server-key", help="The learner's CURVE public key (learner.key), for clients."),
]
AutoResetOpt = Annotated[
    bool | None,
    typer.Option(
        "--auto-reset/--prompt-reset",
        help="Reset without asking (emulator only; refused on hardware) [default: auto in the "
        "emulator, prompt on the robot].",
    ),
]
AllowOpt = Annotated[
    Path | None, typer.Option("--allow-dir", help="Learner: directory of the client public keys it accepts.")
]


def write_gym_run_config(run: Path, env: str, cfg: Any, resume: bool) -> str:
    """A gymnasium run's config.toml (the task, the training config and their hash), under the same identity
    rules as a robot run's; returns the hash.

    :raises TrainerError: another run there, or nothing to resume (exit 2).
    """
    import hashlib
    import json

    from minitaur_hil.system.config import NOT_HASHED
    from minitaur_hil.system.rundir import RunDir
    from minitaur_hil.system.trainer import claim_run_config

    train = cfg.model_dump(mode="json", exclude_none=True)
    hashed = {"env": env, "train": {k: v for k, v in train.items() if k not in NOT_HASHED}}
    run_hash = hashlib.sha256(json.dumps(hashed, sort_keys=True).encode()).hexdigest()[:16]
    claim_run_config(RunDir(run), {"run_config_hash": run_hash, "env": env, "train": train}, resume)
    return run_hash


def _default_run_dir(run_dir: Path | None) -> Path:
    if run_dir is not None:
        return run_dir
    import time

    return Path("runs") / time.strftime("%Y%m%d-%H%M%S")


def _load(robot: Path | None, config: Path | None, **overrides: Any) -> tuple[Any, Any]:
    from minitaur_hil.system.config import TrainConfigError, load_train_config

    robot_config = load_robot(robot)
    try:
        return robot_config, load_train_config(config, **overrides)
    except TrainConfigError as exc:
        fail(f"configuration: {exc}", ExitCode.USAGE)


def _auto_reset(requested: bool | None, robot: Any, by_command: bool = False) -> bool:
    if requested is None:
        return bool(robot.is_emulated) and not by_command
    require_auto_reset_allowed(requested, robot.is_emulated)
    return requested


def _client_keys(key: Path | None, server_key: Path | None) -> Any:
    from minitaur_hil.system.keys import CurveKeys, load_keypair, load_public_key

    if key is None:
        return None
    if server_key is None:
        fail("--key needs --server-key (the learner's public key)", ExitCode.USAGE)
    public, secret = load_keypair(key)
    return CurveKeys(public=public, secret=secret, server_public=load_public_key(server_key))


def _stop_on_signals() -> threading.Event:
    from minitaur_hil.safety.operator import STOP_SIGNALS

    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    for sig in STOP_SIGNALS:
        signal.signal(sig, handler)
    return stop


def train(
    robot: RobotOpt = None,
    run_dir: RunDirOpt = None,
    config: ConfigOpt = None,
    steps: StepsOpt = None,
    seed: SeedOpt = None,
    resume: ResumeOpt = False,
    env: Annotated[
        str | None,
        typer.Option(
            "--env", help="Train a gymnasium task instead of the robot, e.g. gymnasium:Pendulum-v1."
        ),
    ] = None,
    auto_reset: AutoResetOpt = None,
    sync: Annotated[
        bool,
        typer.Option(
            "--sync",
            help="The paper's strictly alternating schedule: collect an episode, then train on it, in one "
            "process. Default: the learner trains in a process of its own on each episode while the next one "
            "is collected (same updates per step; each episode runs the weights one training behind).",
        ),
    ] = False,
    reset_cmd: ResetCommandOpt = None,
    reset_timeout: ResetTimeoutOpt = 120.0,
    foxglove: FoxgloveOpt = None,
) -> None:
    """Train the robot (or the built-in emulator) to walk with SAC, the paper's Algorithm 1.

    Collect an episode, park the robot safely, run as many gradient steps as steps were collected, repeat; by
    default the learner trains on one episode while the next is collected (--sync: one after the other).
    Without --robot it trains the built-in emulator (pybullet, lockstep) through the same CAN and NatNet path
    as the real robot.

    Exit codes: 0 done, 1 failure, 2 configuration error, 3 stopped by a safety trip or the operator.
    """
    if env is not None:
        _train_gymnasium(env, run_dir, config, steps, seed, resume)
        return
    from minitaur_hil.system.trainer import TrainerError, train_in_process

    resets = reset_command(reset_cmd, reset_timeout, auto_reset)
    robot_cfg, train_cfg = _load(robot, config, total_steps=steps, seed=seed)
    run = _default_run_dir(run_dir)
    try:
        if resume:
            _check_run_logs(run)
        with live_view(foxglove) as live:
            summary = train_in_process(
                robot_cfg,
                train_cfg,
                run,
                resume=resume,
                auto_reset=_auto_reset(auto_reset, robot_cfg, resets is not None),
                console=console,
                schedule="sync" if sync else "overlap",
                reset_command=resets,
                live=live,
            )
    except TrainerError as exc:
        fail(str(exc), exc.exit_code)
    console.print(summary.text())
    if summary.stopped_by_operator:
        raise typer.Exit(ExitCode.STOPPED)


def _check_run_logs(run: Path) -> None:
    """Before resuming: the run's metrics.csv and updates.csv must be UTF-8 CSV with the learner's columns (the
    learner appends to them). A damaged one is a TrainerError (exit 2) naming it; nothing is changed."""
    import csv

    from minitaur_hil.system.learner import EPISODE_COLUMNS, UPDATE_COLUMNS
    from minitaur_hil.system.rundir import RunDir
    from minitaur_hil.system.trainer import TrainerError

    runs = RunDir(run)
    for path, columns in ((runs.metrics, EPISODE_COLUMNS), (runs.updates, UPDATE_COLUMNS)):
        if not path.is_file() or path.stat().st_size == 0:
            continue
        try:
            with path.open(newline="", encoding="utf-8") as fh:
                reader = csv.reader(fh)
                header = next(reader, [])
                for _ in reader:  # the learner reads every row on start: so must this check
                    pass
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            problem = (
                "is not UTF-8 text" if isinstance(exc, UnicodeDecodeError) else f"cannot be read ({exc})"
            )
        else:
            if tuple(header) == tuple(columns):
                continue
            found, wanted = ", ".join(header[:4]), ", ".join(columns[:4])
            problem = f"has the columns ({found}, ...), not the learner's ({wanted}, ...)"
        raise TrainerError(
            f"{path} {problem}. It is a log, not training data: the stored episodes in {runs.replay} and the "
            f"checkpoint are intact. Move it aside (e.g. to {path.name}.damaged) and --resume again; the learner "
            "starts a new one.",
            exit_code=2,
        )


def _train_gymnasium(
    env: str, run_dir: Path | None, config: Path | None, steps: int | None, seed: int | None, resume: bool
) -> None:
    from minitaur_hil.rl.gym_trainer import train_gymnasium
    from minitaur_hil.system.config import TrainConfigError, load_train_config

    if not env.startswith("gymnasium:"):
        fail(f"--env must look like gymnasium:ID, got {env!r}", ExitCode.USAGE)
    try:
        cfg = load_train_config(config, total_steps=steps or 20_000, seed=seed)
    except TrainConfigError as exc:
        fail(f"configuration: {exc}", ExitCode.USAGE)
    run = _default_run_dir(run_dir)
    from minitaur_hil.system.trainer import TrainerError

    try:
        run_hash = write_gym_run_config(run, env, cfg, resume)
    except TrainerError as exc:
        fail(str(exc), exc.exit_code)
    console.print(f"run directory: {run}")
    from rich.progress import Progress

    with Progress(console=console) as bar:
        task = bar.add_task(env, total=cfg.total_steps)

        def on_metrics(kind: str, metrics: Any) -> None:
            if kind == "episode":
                bar.update(task, completed=int(metrics.get("env_steps", 0)),
                           description=f"{env} return {metrics.get('return', float('nan')):.1f}")  # fmt: skip

        result = train_gymnasium(
            env.removeprefix("gymnasium:"), total_steps=cfg.total_steps, seed=cfg.seed, cfg=cfg.sac_config(),
            eval_every=max(cfg.total_steps // 10, 1000), device=cfg.device, precision=cfg.precision,
            torch_threads=cfg.torch_threads, run_dir=run, on_metrics=on_metrics,
            policy_snapshot_steps=cfg.policy_snapshot_steps, config_hash=run_hash,
        )  # fmt: skip
    for ev in result.evals:
        console.print(f"steps {ev.env_steps:>7d}: mean return {ev.mean_return:9.1f} ± {ev.std_return:.1f}")


def learn(
    robot: RobotOpt = None,
    run_dir: RunDirOpt = None,
    config: ConfigOpt = None,
    seed: SeedOpt = None,
    resume: ResumeOpt = False,
    learner: BaseOpt = "127.0.0.1",
    port: PortOpt = 5555,
    key: KeyOpt = None,
    allow_dir: AllowOpt = None,
) -> None:
    """Run the learner job: bind the episode, weights and pose links, train on what collectors send.

    Binding to anything but loopback requires --key and --allow-dir (CURVE). Stop with Ctrl-C; restart with
    --resume: no acknowledged episode is ever lost, collectors re-send what was not acknowledged."""
    from minitaur_hil.config import config_hash
    from minitaur_hil.system.keys import CurveKeyError, CurveKeys, load_keypair
    from minitaur_hil.system.learner_job import serve_learner
    from minitaur_hil.system.rundir import RunDir
    from minitaur_hil.system.trainer import TrainerError
    from minitaur_hil.system.zmq_link import LearnerEndpoints

    robot_cfg, train_cfg = _load(robot, config, seed=seed)
    keys = None
    try:
        if key is not None:
            public, secret = load_keypair(key)
            keys = CurveKeys(public=public, secret=secret, allow_dir=allow_dir or key.parent / "allowed")
        stop = _stop_on_signals()
        endpoints = LearnerEndpoints.on_host(learner, port)
        console.print(f"learner on {', '.join(endpoints.all())}; config hash {config_hash(robot_cfg)}")
        serve_learner(
            RunDir(_default_run_dir(run_dir)), robot_cfg, train_cfg, config_hash(robot_cfg), endpoints,
            keys=keys, resume=resume, stop=stop,
        )  # fmt: skip
    except (CurveKeyError, FileExistsError, FileNotFoundError, ValueError) as exc:
        fail(str(exc), ExitCode.USAGE)
    except TrainerError as exc:
        fail(str(exc), exc.exit_code)


def collect(
    robot: RobotOpt = None,
    run_dir: RunDirOpt = None,
    collector_id: Annotated[
        str | None,
        typer.Option("--id", help="This collector's id, unique per robot [default: this host's name]."),
    ] = None,
    episodes: Annotated[
        int | None, typer.Option("--episodes", help="Stop after N episodes [default: run on].")
    ] = None,
    seed: SeedOpt = None,
    learner: BaseOpt = "127.0.0.1",
    port: PortOpt = 5555,
    key: KeyOpt = None,
    server_key: ServerKeyOpt = None,
    auto_reset: AutoResetOpt = None,
    reset_cmd: ResetCommandOpt = None,
    reset_timeout: ResetTimeoutOpt = 120.0,
    foxglove: FoxgloveOpt = None,
) -> None:
    """Run the data-collection job on the robot's computer, for a learner on another host.

    Episodes run with the latest weights, are spooled to disk and sent to the learner; the robot never waits
    on the link. Without --robot: the built-in emulator."""
    from minitaur_hil.system.collector_job import default_collector_id, run_collector
    from minitaur_hil.system.keys import CurveKeyError, EndpointError
    from minitaur_hil.system.trainer import TrainerError
    from minitaur_hil.system.zmq_link import LearnerEndpoints, LinkRefusedError

    resets = reset_command(reset_cmd, reset_timeout, auto_reset)
    robot_cfg, _ = _load(robot, None)
    if collector_id is None:
        import socket

        collector_id = default_collector_id(socket.gethostname())
    try:
        keys = _client_keys(key, server_key)
        with live_view(foxglove) as live:
            run_collector(
                robot_cfg, _default_run_dir(run_dir), collector_id, LearnerEndpoints.on_host(learner, port),
                keys=keys, max_episodes=episodes, seed=seed or 0,
                auto_reset=_auto_reset(auto_reset, robot_cfg, resets is not None), stop=_stop_on_signals(),
                console=console, reset_command=resets, live=live,
            )  # fmt: skip
    except (LinkRefusedError, CurveKeyError, EndpointError) as exc:
        fail(str(exc), ExitCode.USAGE)
    except TrainerError as exc:
        fail(str(exc), exc.exit_code)


def mocap_stream(
    source: Annotated[
        str, typer.Option("--source", help="natnet://HOST, natnet+multicast://GROUP?... or vicon://.")
    ],
    body: Annotated[
        str, typer.Option("--body", help="Rigid body name or streaming id of the robot's base.")
    ] = "minitaur",
    learner: BaseOpt = "127.0.0.1",
    port: PortOpt = 5555,
    key: KeyOpt = None,
    server_key: ServerKeyOpt = None,
    count: Annotated[
        int | None, typer.Option("--count", help="Stop after N poses [default: run on].")
    ] = None,
) -> None:
    """Run the mocap job: stream the robot's pose from the mocap system to the learner.

    Every pose of BODY is put on the common clock and pushed to the learner (port + 2), which uses them for
    episodes recorded without mocap of their own."""
    from minitaur_hil.mocap.urls import SourceURLError
    from minitaur_hil.system.keys import CurveKeyError, EndpointError
    from minitaur_hil.system.mocap_job import stream_mocap
    from minitaur_hil.system.zmq_link import LearnerEndpoints

    try:
        endpoint = LearnerEndpoints.on_host(learner, port).poses
        sent = stream_mocap(source, body, endpoint, keys=_client_keys(key, server_key), stop=_stop_on_signals(),
                            max_poses=count)  # fmt: skip
    except (SourceURLError, CurveKeyError, EndpointError) as exc:
        fail(str(exc), ExitCode.USAGE)
    console.print(f"sent {sent} poses to {endpoint}")


def register(app: typer.Typer) -> None:
    from minitaur_hil.cli.mocap import mocap_app

    mocap_app.command("stream")(mocap_stream)
    app.command("train")(train)
    app.command("learn")(learn)
    app.command("collect")(collect)
