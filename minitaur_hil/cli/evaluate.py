"""CLI command ``evaluate``: run a trained policy deterministically and report what it does.

Exit codes: 0 ok, 1 failure (pre-flight failed, the robot would not open), 2 usage or config error (no policy,
a bad file), 3 stopped by the operator or a SafeStop that could not confirm every motor disabled.
"""

import contextlib
import json
import math
import sys
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich import box
from rich.console import Console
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
from minitaur_hil.cli.robot import _ask, _preflight_table
from minitaur_hil.rl.config import SEED_MAX

if TYPE_CHECKING:
    from minitaur_hil.config import RobotConfig
    from minitaur_hil.control.evaluation import EvaluationReport
    from minitaur_hil.control.robustness import PushTrial


#: Tables that fit an 80-column terminal: a rule under the header, one space between columns.
COMPACT: dict[str, Any] = {"box": box.SIMPLE_HEAD, "padding": (0, 0, 0, 1), "pad_edge": False}


def _fmt(value: float, spec: str) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


#: The default start-pose variation of an evaluation in the emulator, rad per motor (see --deterministic-start):
#: a tenth of the legs' sag under the paper's gains, enough that a gait's phase and the contacts differ.
START_JITTER_RAD = 0.05


def report_table(reports: "list[EvaluationReport]") -> Table:
    """One row per policy: the means over its episodes."""
    table = Table(
        title="evaluation: deterministic policy, means over episodes (± the 95 % interval)",
        title_justify="left",
        **COMPACT,
    )
    for column in ("policy", "steps", "speed m/s", "dist m", "falls", "trips", "ends", "return", "gait"):
        table.add_column(column, justify="left" if column in ("policy", "ends") else "right")
    for r in reports:
        speed, half = r.interval("upright_speed_m_s")
        table.add_row(
            Path(r.policy).stem,
            "-" if r.env_steps is None else f"{r.env_steps:,}",
            _fmt(speed, ".3f") + ("" if math.isnan(half) else f" ± {half:.3f}"),
            _fmt(r.mean("distance_m"), ".2f"),
            f"{sum(e.fell for e in r.episodes)}/{len(r.episodes)}",
            f"{sum(not e.fell and e.end_reason != 'time_limit' for e in r.episodes)}/{len(r.episodes)}",
            _ends(r),
            _fmt(r.mean("episode_return"), "+.1f"),
            _gait_name(r),
        )
    table.caption = "speed: forward, over the upright steps (|roll| and |pitch| < 0.3 rad)"
    return table


def terms_table(reports: "list[EvaluationReport]") -> Table:
    """The return's terms per policy (sums over an episode, means over episodes) and the posture."""
    table = Table(
        title="return = forward − accel − roll − front − joint (sums per episode); posture",
        title_justify="left",
        **COMPACT,
    )
    for column in (
        "policy", "return", "forward", "accel", "roll", "front", "joint", "upright", "|roll|", "|pitch|",
    ):  # fmt: skip
        table.add_column(column, justify="left" if column == "policy" else "right")
    for r in reports:
        terms = r.mean_terms()
        table.add_row(
            Path(r.policy).stem,
            _fmt(r.mean("episode_return"), "+.2f"),
            *(_fmt(terms.get(k, math.nan), ".2f") for k in ("forward", "accel", "roll", "front", "joint")),
            _fmt(100 * r.mean("upright_fraction"), ".0f") + "%",
            _fmt(r.mean("mean_abs_roll_rad"), ".3f"),
            _fmt(r.mean("mean_abs_pitch_rad"), ".3f"),
        )
    table.caption = "mean |roll| and |pitch| in rad; upright: share of steps with both < 0.3 rad"
    return table


def _gait_name(report: "EvaluationReport") -> str:
    names = Counter(e.gait for e in report.episodes)
    return names.most_common(1)[0][0] if names else "-"


def gait_table(reports: "list[EvaluationReport]") -> Table:
    """Stride, duty factors, phase offsets, swing amplitude and cost of transport (first episode of each)."""
    table = Table(
        title="gait of the first episode (legs FL BL FR BR; phase: lag after FL)",
        title_justify="left",
        **COMPACT,
    )
    for column in ("policy", "gait", "stride Hz", "duty factor", "phase °", "swing rad", "CoT"):
        table.add_column(
            column, justify="left" if column in ("policy", "gait", "duty factor", "phase °") else "right"
        )
    for r in reports:
        if not r.episodes:
            continue
        e = r.episodes[0]
        table.add_row(
            Path(r.policy).stem,
            e.gait,
            _fmt(e.gait_hz, ".2f"),
            " ".join(f"{d:.2f}" for d in e.duty_factor),
            " ".join(f"{math.degrees(p):.0f}" for p in e.phase_rad[1:]),
            _fmt(e.swing_amplitude_rad, ".2f"),
            _fmt(e.cost_of_transport, ".2f"),
        )
    table.caption = "CoT: mechanical work of the motors / (m g distance); stance estimated from leg motion"
    return table


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Send file descriptor 1 to stderr meanwhile: pybullet's C code prints its build time on stdout, and
    stdout must hold only the JSON. libc's buffer is flushed before fd 1 comes back."""
    import ctypes
    import os

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None).fflush(None)
        os.dup2(saved, 1)
        os.close(saved)


def _ends(report: "EvaluationReport") -> str:
    reasons = report.end_reasons
    if len(reasons) == 1:
        return next(iter(reasons))
    return " ".join(f"{k}×{v}" for k, v in sorted(reasons.items()))


def evaluate(
    policy: Annotated[
        Path | None,
        typer.Option(
            "--policy", help="Exported policy file (minitaur-hil-policy .npz, e.g. policy/latest.npz)."
        ),
    ] = None,
    run_dir: Annotated[
        Path | None,
        typer.Option("--run-dir", help="A training run: evaluate its latest policy (policy/latest.npz)."),
    ] = None,
    checkpoints: Annotated[
        bool,
        typer.Option(
            "--checkpoints",
            help="With --run-dir: every kept policy snapshot (policy/steps_*.npz, one per 10k steps by "
            "default) and the latest, in step order: the learning curve.",
        ),
    ] = False,
    robot: RobotOpt = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes per policy.")] = 5,
    max_steps: Annotated[
        int | None,
        typer.Option(
            "--max-steps", min=1, help="Policy steps per episode. Default: episode.max_steps (500)."
        ),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the reports as JSON on stdout (the table goes to stderr).")
    ] = False,
    push: Annotated[
        float | None,
        typer.Option(
            "--push",
            min=0.0,
            max=5000.0,
            help="Emulator: push the robot sideways with this force, N, for 0.5 s.",
        ),
    ] = None,
    push_at: Annotated[
        float, typer.Option("--push-at", min=0.1, help="When the push starts, s after the episode start.")
    ] = 2.0,
    push_sweep: Annotated[
        bool,
        typer.Option(
            "--push-sweep",
            help="Emulator: push harder each episode (from --push-step, by --push-step, up to --push-max) until "
            "the policy falls, over --push-trials push times; reports the largest force withstood, the "
            "recovery time and the lateral drift.",
        ),
    ] = False,
    push_step: Annotated[float, typer.Option("--push-step", min=1.0, help="Sweep force step, N.")] = 20.0,
    push_max: Annotated[
        float, typer.Option("--push-max", min=1.0, max=5000.0, help="Sweep's largest force, N.")
    ] = 400.0,
    push_trials: Annotated[int, typer.Option("--push-trials", min=1, help="Sweep trials (push times).")] = 3,
    terrain: Annotated[
        str | None,
        typer.Option(
            "--terrain", help="Emulator terrain: flat, slope:DEG, blocks:N, steps:H (m). Default: flat."
        ),
    ] = None,
    randomize: Annotated[
        bool,
        typer.Option(
            "--randomize",
            help="Emulator: draw masses (±20 %), foot friction (0.8–1.5), battery voltage, damping and motor "
            "strength (±10 %) anew at every episode.",
        ),
    ] = False,
    seed: Annotated[
        int,
        typer.Option("--seed", min=0, max=SEED_MAX, help="Emulator seed (terrain layout, randomisation)."),
    ] = 0,
    auto_reset: Annotated[
        bool | None,
        typer.Option(
            "--auto-reset/--prompt-reset",
            help="Reset without asking (emulator only; refused on hardware). "
            "[default: auto in the emulator, prompt on the robot]",
            show_default=False,
        ),
    ] = None,
    deterministic_start: Annotated[
        bool,
        typer.Option(
            "--deterministic-start",
            help="Emulator: start every episode from the same settled pose, so the lockstep emulator repeats one "
            f"episode exactly. Default: each reset settles at the start pose ± {START_JITTER_RAD} rad per motor, "
            "drawn from the emulator seed, so the episodes are samples (and the interval means something).",
        ),
    ] = False,
    reset_cmd: ResetCommandOpt = None,
    reset_timeout: ResetTimeoutOpt = 120.0,
    foxglove: FoxgloveOpt = None,
    video: VideoOpt = None,
) -> None:
    """Evaluate policies: run each deterministically for N episodes and report its speed, falls, return and gait.

    The policy runs as a numpy forward pass, past the action-smoothing schedule. Per policy: forward speed over
    the upright steps (|roll|, |pitch| < 0.3 rad) in m/s, distance in m, falls and end reasons, the return and
    its terms, mean |roll| and |pitch| in rad, and the gait: stride frequency in Hz, duty factor per leg, phase
    offsets, its name (trot, pace, bound, pronk, walk), swing amplitude in rad and the cost of transport.
    Means come with their 95 % interval (Student's t over the episodes), and the end reasons with their rates.
    Without --robot it runs the built-in emulator (lockstep); its episodes start from slightly different poses
    (reproducibly, from --seed) unless --deterministic-start."""
    from minitaur_hil.control.evaluation import PushSpec, evaluate_policies
    from minitaur_hil.control.records import fan_out
    from minitaur_hil.logs.codec import finite_only
    from minitaur_hil.system.rundir import run_policy_files

    console = Console(highlight=False, stderr=as_json)
    if (policy is None) == (run_dir is None):
        fail("give exactly one of --policy FILE or --run-dir RUN", ExitCode.USAGE)
    if checkpoints and run_dir is None:
        fail("--checkpoints goes with --run-dir", ExitCode.USAGE)
    gym_env = _gym_env_of(run_dir) if run_dir is not None else None
    if gym_env is not None and run_dir is not None and MINITAUR_ENV not in gym_env:
        _evaluate_gym_run(gym_env, run_dir, checkpoints, episodes, seed, as_json, console)
        return
    resets = reset_command(reset_cmd, reset_timeout, auto_reset)
    config = load_robot(robot) if robot is not None or run_dir is None else _run_robot(run_dir)
    if auto_reset is None:
        auto_reset = config.is_emulated and resets is None
    require_auto_reset_allowed(auto_reset, config.is_emulated)
    if max_steps is not None:
        config = config.model_copy(
            update={"episode": config.episode.model_copy(update={"max_steps": max_steps})}
        )
    if push is not None and not push_sweep:
        length_s = config.episode.max_steps / config.rates.policy_hz
        if push_at + 0.5 >= length_s:
            fail(
                f"--push-at {push_at} s: the push must end inside the episode ({length_s:.1f} s; "
                "--max-steps makes it longer)",
                ExitCode.USAGE,
            )
    emulated_only = [name for name, on in (("--push", push is not None), ("--push-sweep", push_sweep),
                     ("--terrain", terrain is not None), ("--randomize", randomize)) if on]  # fmt: skip
    if emulated_only and not config.is_emulated:
        fail(
            f"{', '.join(emulated_only)}: emulator only (without --robot, or mode = 'emulator')",
            ExitCode.USAGE,
        )
    options = None
    if config.is_emulated:
        options = _emulator_options(terrain, randomize)
        options["start_jitter_rad"] = 0.0 if deterministic_start else START_JITTER_RAD
        if seed is not None:
            config = config.model_copy(update={"emulator": config.emulator.model_copy(update={"seed": seed})})
    try:
        files: list[tuple[str, int | None, Path]] = []
        if run_dir is not None:
            files = run_policy_files(run_dir, checkpoints)
        elif policy is not None:
            files = [(str(policy), None, policy)]
        for _, _, path in files:
            if not path.is_file():
                raise ValueError(f"no policy file at {path}")
        if push_sweep:
            with _stdout_to_stderr() if as_json else contextlib.nullcontext():
                sweeps = _sweep(config, files, console, push_step, push_max, push_trials, push_at, options)
            console.print(sweep_table(sweeps))
            if as_json:
                doc = [{"policy": name, "trials": [t.to_dict() for t in trials]} for name, trials in sweeps]
                sys.stdout.write(json.dumps(doc, indent=2, allow_nan=False) + "\n")
            if any(t.interrupted for _, trials in sweeps for t in trials):
                raise typer.Exit(ExitCode.STOPPED)
            return
        with (
            _stdout_to_stderr() if as_json else contextlib.nullcontext(),
            video_tape(video) as tape,
            live_view(foxglove) as live,
        ):
            reports = evaluate_policies(
                config,
                files,
                episodes,
                auto_reset=auto_reset,
                make_ask=lambda operator: _ask(console, operator),
                push=None if push is None else PushSpec(push, push_at),
                emulator_options=options,
                reset_command=resets,
                live=fan_out(live, tape),
                say=lambda text: None if auto_reset else console.print(text, markup=False),
                show_preflight=None
                if auto_reset
                else (lambda report: console.print(_preflight_table(report))),
                on_report=lambda r: console.print(
                    f"{Path(r.policy).name}: {r.mean('upright_speed_m_s'):.3f} m/s upright over "
                    f"{len(r.episodes)} episode(s)"
                ),
            )
    except ValueError as exc:
        fail(str(exc), ExitCode.USAGE)
    except (OSError, RuntimeError) as exc:
        fail(f"cannot open the robot: {exc}", ExitCode.FAILURE)
    console.print(report_table(reports))
    console.print(terms_table(reports))
    console.print(gait_table(reports))
    terms = None
    if push is not None:
        from minitaur_hil.control.robustness import PushTerms
        from minitaur_hil.emulator.config import EmulatorConfig

        terms = PushTerms(push, 0.5, EmulatorConfig().sim_dt_s, 1.0 / config.rates.policy_hz)
        console.print(
            f"push: {push:g} N for 0.5 s at every {terms.sim_dt_s * 1e3:g} ms physics step = "
            f"{terms.impulse_n_s:g} N·s; paper-style {terms.paper_equivalent_n:.0f} N (the force a push applied "
            f"once per {terms.control_dt_s * 1e3:g} ms control step must name to deliver as much)"
        )
    if as_json:
        doc = finite_only([{**r.to_dict(), **({"push": terms.to_dict()} if terms else {})} for r in reports])
        sys.stdout.write(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    if any(r.preflight_failed for r in reports):
        raise typer.Exit(ExitCode.FAILURE)
    if any(r.unsafe_stop or r.stopped_by_operator for r in reports):
        raise typer.Exit(ExitCode.STOPPED)


#: The Gymnasium id of the emulated robot: a run of `train --env` on it evaluates as a robot run does.
MINITAUR_ENV = "minitaur_hil/Minitaur-v0"


def _gym_env_of(run_dir: Path) -> str | None:
    """The ``--env`` of a `train --env gymnasium:ID` run (its config.toml's ``env``), None for a robot run."""
    import tomllib

    path = run_dir / "config.toml"
    try:
        env = tomllib.loads(path.read_text(encoding="utf-8")).get("env")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None  # _run_robot says what is wrong with it
    return str(env) if env is not None else None


def _evaluate_gym_run(
    env: str, run_dir: Path, checkpoints: bool, episodes: int, seed: int, as_json: bool, console: Console
) -> None:
    """A gymnasium run's policies on their own task: the deterministic return, mean and 95 % interval."""
    from rich.table import Table

    from minitaur_hil.control.evaluation import interval95
    from minitaur_hil.logs.codec import finite_only
    from minitaur_hil.rl.gym_trainer import evaluate_policy_file
    from minitaur_hil.system.rundir import run_policy_files

    try:
        files = run_policy_files(run_dir, checkpoints)
        rows: list[dict[str, Any]] = []
        for name, steps, path in files:
            returns = evaluate_policy_file(env, path, episodes, seed)
            mean, half = interval95(returns)
            rows.append({"policy": name, "env": env, "env_steps": steps, "episodes": episodes,
                         "mean_return": mean, "interval95": half, "returns": returns})  # fmt: skip
    except ValueError as exc:
        fail(str(exc), ExitCode.USAGE)
    table = Table(title=f"{env}: deterministic return over {episodes} episode(s), seeds {seed}…")
    for column in ("policy", "steps", "mean return", "95 % interval"):
        table.add_column(column, justify="left" if column == "policy" else "right")
    for row in rows:
        table.add_row(Path(row["policy"]).name, "-" if row["env_steps"] is None else str(row["env_steps"]),
                      f"{row['mean_return']:.1f}", f"± {row['interval95']:.1f}")  # fmt: skip
    console.print(table)
    if as_json:
        sys.stdout.write(json.dumps(finite_only(rows), indent=2, allow_nan=False) + "\n")


def _run_robot(run_dir: Path) -> "RobotConfig":
    """The robot config a run was trained with (RUN/config.toml), so its policies run with their own leg
    mapping, rates and reward; the built-in emulator for a folder without one."""
    import tomllib

    from minitaur_hil.config import RobotConfigError, load_robot_config, parse_robot_config

    path = run_dir / "config.toml"
    if not path.is_file():
        return load_robot_config(None)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
        if "env" in doc and "robot" not in doc:  # `train --env` on the emulated robot's Gymnasium env
            return load_robot_config(None)
        return parse_robot_config(doc["robot"])
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, KeyError, TypeError) as exc:
        fail(f"{path}: not a run's config.toml ({exc}); give --robot", ExitCode.USAGE)
    except RobotConfigError as exc:
        fail(f"{path}: {exc}", ExitCode.USAGE)


def _emulator_options(terrain: str | None, randomize: bool) -> dict[str, Any]:
    """The emulator's settings for --terrain and --randomize (a bad terrain spec exits 2)."""
    options: dict[str, Any] = {}
    if terrain is not None:
        from minitaur_hil.emulator.terrain import TerrainSpec

        try:
            TerrainSpec.parse(terrain)
        except ValueError as exc:
            fail(f"--terrain: {exc}", ExitCode.USAGE)
        options["terrain"] = terrain
    if randomize:
        from minitaur_hil.emulator.randomization import RandomizationRanges

        options["randomization"] = RandomizationRanges.minitaur_v0()
    return options


def _sweep(
    config: "RobotConfig",
    files: list[tuple[str, int | None, Path]],
    console: Console,
    step: float,
    high: float,
    trials: int,
    at_s: float,
    options: dict[str, Any] | None,
) -> "list[tuple[str, list[PushTrial]]]":
    from minitaur_hil.control.evaluation import load_policy
    from minitaur_hil.control.robustness import push_sweep

    found = []
    for name, _, path in files:
        label = Path(name).stem

        def said(trial: int, force: float, fell: bool, label: str = label) -> None:
            console.print(f"{label} trial {trial}: {force:.0f} N {'fell' if fell else 'withstood'}")

        trials_done = push_sweep(
            config, load_policy(path, config), start_n=step, step_n=step, max_n=high, trials=trials, at_s=at_s,
            emulator_options=options, on_force=said,
        )  # fmt: skip
        found.append((name, trials_done))
    return found


def sweep_table(sweeps: "list[tuple[str, list[PushTrial]]]") -> Table:
    table = Table(title="push sweep: lateral pushes of 0.5 s, growing force", title_justify="left", **COMPACT)
    columns = ("policy", "trial", "at s", "held N", "N·s", "paper N", "fell N", "recover s", "drift m")
    for column in columns:  # the figures keep their headers on one line; the policy name folds
        table.add_column(
            column, justify="left" if column == "policy" else "right", no_wrap=column != "policy"
        )
    dts: set[tuple[float, float]] = set()
    for name, trials in sweeps:
        for t in trials:
            w = t.withstood
            if math.isfinite(t.sim_dt_s) and math.isfinite(t.control_dt_s):
                dts.add((t.sim_dt_s, t.control_dt_s))
            table.add_row(
                Path(name).stem, str(t.trial), f"{t.at_s:.2f}",
                "fell first" if t.fell_before_push else f"{t.withstood_n:.0f}",
                "-" if w is None else f"{w.impulse_n_s:.1f}", "-" if w is None else f"{w.paper_equivalent_n:.0f}",
                "-" if t.fell_at_n is None else f"{t.fell_at_n:.0f}",
                _fmt(t.recovery_s, ".2f"), _fmt(t.lateral_drift_m, "+.2f"),
            )  # fmt: skip
    steps = "; ".join(f"sim dt {s * 1e3:g} ms, control dt {c * 1e3:g} ms" for s, c in sorted(dts))
    table.caption = (
        "at: push time; held: the largest force withstood, applied at every physics step for 0.5 s; N·s: its "
        "impulse; paper N = F × control dt / sim dt, "
        "the force a push applied once per control step (pybullet clears it after each step) must name to "
        f"deliver the same{f' ({steps})' if steps else ''}. Recovery: until |roll| and |pitch| are back within "
        "the pre-push tilt + 0.05 rad; drift: y change"
    )
    return table


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate)
