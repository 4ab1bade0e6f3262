"""`minitaur-hil evaluate`: run a policy deterministically for N episodes and measure what it does.

Per episode (from the control loop's :class:`~minitaur_hil.control.records.EpisodeResult`, so the numbers come
from the same mocap poses and IMU readings the learner sees):

* **upright forward speed**: mocap progress along x over the steps whose start and end state are upright
  (|roll| and |pitch| below :data:`UPRIGHT_RAD`, tighter than the fall limits), divided by their time. This is
  the headline number: a policy that dives forward and lies there earns nothing here.
* distance (first to last tracked pose), the end reason and whether it was a fall (terminal);
* the return and its terms (forward, action acceleration, roll, folded front legs), recomputed from the poses
  with the run's reward config (``robot.mdp``), and mean |roll| and |pitch|;
* the gait (robot.gait_analysis): stride frequency (the peak of the measured leg swing's spectrum, 0.5–10 Hz),
  duty factor per leg, phase offsets between the legs and the gait they make (trot, pace, bound, pronk, walk),
  swing amplitude; and the cost of transport E / (m g d), E the mechanical work Σ|τ·q̇|·Δt of the eight
  motors from their 50 Hz readings, m the robot's mass, d the distance.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from minitaur_hil.robot.gait_analysis import analyse_gait, cost_of_transport, leg_poses
from minitaur_hil.robot.mdp import JointBand, episode_reward_terms

if TYPE_CHECKING:
    from minitaur_hil.config import RobotConfig
    from minitaur_hil.control.opened_robot import OpenedRobot
    from minitaur_hil.control.preflight import PreflightReport
    from minitaur_hil.control.records import EpisodeResult, StepRecord
    from minitaur_hil.control.reset_command import ResetCommand
    from minitaur_hil.safety.operator import OperatorStop

__all__ = [
    "UPRIGHT_RAD",
    "EpisodeMetrics",
    "EvaluationReport",
    "PushSpec",
    "StepMeter",
    "episode_metrics",
    "evaluate_policies",
]

#: The end reasons of a robot that tipped over (fall_rate); every other watchdog end is a trip (trip_rate).
TIP_OVERS = frozenset({"fall_tilt", "fall_height", "roll_limit"})
#: A state is upright while |roll| and |pitch| stay below this (rad); the fall limits default to 0.5.
UPRIGHT_RAD = 0.3

FloatArray = NDArray[np.float64]
ROLL, PITCH, MOTORS = 0, 1, slice(4, 12)  # robot.observation.OBS_NAMES


@dataclass(frozen=True)
class EpisodeMetrics:
    """What one evaluation episode did. Speeds m/s, distances m, angles rad, frequencies Hz, energy J."""

    index: int
    steps: int
    end_reason: str
    fell: bool
    upright_speed_m_s: float
    upright_fraction: float
    distance_m: float
    episode_return: float
    reward_terms: dict[str, float]
    mean_abs_roll_rad: float
    mean_abs_pitch_rad: float
    gait_hz: float  # stride frequency
    gait: str = "stand"
    duty_factor: tuple[float, ...] = (0.0,) * 4  # FL, BL, FR, BR
    phase_rad: tuple[float, ...] = (0.0,) * 4  # relative to FL
    swing_amplitude_rad: float = 0.0
    mechanical_energy_j: float = math.nan
    cost_of_transport: float = math.nan
    push_force_n: float = 0.0
    push_recovery_s: float = math.nan
    push_lateral_drift_m: float = math.nan


@dataclass(frozen=True)
class PushSpec:
    """A lateral push of ``force_n`` newtons for ``duration_s`` (sim) seconds, ``at_s`` seconds into each
    episode (the paper's robustness test: 0.5 s pushes of growing force). Emulator only."""

    force_n: float
    at_s: float = 2.0
    duration_s: float = 0.5
    direction: str = "left"


class StepMeter:
    """A control-loop sink that adds up, per episode, the motors' mechanical work Σ_i |τ_i · q̇_i| · Δt from the
    readings of each policy step (Δt = the policy period), keeps the mocap y, and applies a push when its step
    comes (in lockstep the sink runs between steps, so the push lands at exactly that step)."""

    def __init__(self, policy_dt_s: float, push: PushSpec | None = None, emulator: Any | None = None) -> None:
        self.dt = policy_dt_s
        self.push = push
        self.emulator = emulator
        self.push_step = round(push.at_s / policy_dt_s) if push is not None else -1
        self.joules: dict[int, float] = {}
        self.mass_kg: dict[int, float] = {}
        self.y: dict[int, list[float]] = {}

    def __call__(self, record: StepRecord) -> None:
        if record.step == 0 and self.emulator is not None:
            # Read after the reset: with randomised physics every episode has masses of its own.
            self.mass_kg[record.episode] = float(self.emulator.world.total_mass_kg())
        if record.action is not None:  # the final state starts no step: its reading is not work done
            power = np.abs(np.asarray(record.motors.tau) * np.asarray(record.motors.qd))
            work = float(np.nansum(power)) * self.dt
            self.joules[record.episode] = self.joules.get(record.episode, 0.0) + work
        y = float(record.pose.pos[1]) if record.pose is not None and record.pose.tracked else math.nan
        self.y.setdefault(record.episode, []).append(y)
        if self.push is not None and self.emulator is not None and record.step == self.push_step:
            self.emulator.push(self.push.force_n, self.push.duration_s, self.push.direction)  # type: ignore[arg-type]

    def clear(self) -> None:
        self.joules.clear()
        self.mass_kg.clear()
        self.y.clear()


#: After a push, the robot has recovered once |roll| and |pitch| stay below its own tilt before the push
#: (the 95th percentile over the second before it, a gait rocks the body) plus this margin, rad.
RECOVERED_MARGIN_RAD = 0.05


def push_response(
    roll: FloatArray, pitch: FloatArray, y: FloatArray, push_step: int, dt: float
) -> tuple[float, float]:
    """(recovery time s, lateral drift m) after a push at ``push_step``: the time from the push until |roll| and
    |pitch| stay below the pre-push tilt + :data:`RECOVERED_MARGIN_RAD` to the end (NaN if never), and y at the
    end minus y at the push."""
    tilt_all = np.maximum(np.abs(roll), np.abs(pitch))
    before = tilt_all[max(0, push_step - round(1.0 / dt)) : push_step]
    threshold = (float(np.percentile(before, 95)) if len(before) else 0.0) + RECOVERED_MARGIN_RAD
    tilt = tilt_all[push_step:]
    if not len(tilt):
        return math.nan, math.nan
    over = np.flatnonzero(tilt >= threshold)
    recovery = 0.0 if not len(over) else (math.nan if over[-1] == len(tilt) - 1 else (over[-1] + 1) * dt)
    ys = np.asarray(y, dtype=np.float64)
    finite = (
        np.flatnonzero(np.isfinite(ys[push_step:])) + push_step if len(ys) > push_step else np.array([], int)
    )
    drift = float(ys[finite[-1]] - ys[finite[0]]) if len(finite) >= 2 else math.nan
    return float(recovery), drift


def episode_metrics(
    result: EpisodeResult,
    config: RobotConfig,
    energy_j: float = math.nan,
    mass_kg: float = math.nan,
    push: PushSpec | None = None,
    y: Sequence[float] = (),
) -> EpisodeMetrics:
    """Measure one episode of the control loop (see the module docstring for each number); with ``push``, also
    the recovery time and lateral drift after it (``y``: the mocap y of each step)."""
    dt = 1.0 / config.rates.policy_hz
    obs = np.asarray(result.observations, dtype=np.float64)
    x = np.asarray(result.x, dtype=np.float64)
    steps = result.steps
    upright = (np.abs(obs[:, ROLL]) < UPRIGHT_RAD) & (np.abs(obs[:, PITCH]) < UPRIGHT_RAD)
    dx = np.diff(x)
    both_upright = upright[:-1] & upright[1:]
    counted = both_upright & np.isfinite(dx)  # a step without a pose on both sides has no speed to count
    speed = float(dx[counted].sum() / (counted.sum() * dt)) if counted.any() else 0.0
    terms: dict[str, float] = dict.fromkeys(("forward", "accel", "roll", "front", "joint"), 0.0)
    total = 0.0
    if steps:
        arrays = episode_reward_terms(
            config.reward,
            np.where(np.isfinite(x), x, 0.0),
            result.actions,
            obs[1:, ROLL],
            obs[1:, MOTORS],
            policy_dt_s=dt,
            joint_band=JointBand.for_robot(config),
        )
        known = np.isfinite(dx)  # no pose on either side: the forward term is unknown, not zero
        arrays["forward"] = np.where(known, arrays["forward"], 0.0)
        terms = {name: float(values.sum()) for name, values in arrays.items()}
        total = terms["forward"] - terms["accel"] - terms["roll"] - terms["front"] - terms["joint"]
    swing, extension = leg_poses(obs[:, MOTORS])
    gait = analyse_gait(swing, extension, dt)
    recovery, drift = math.nan, math.nan
    if push is not None:
        recovery, drift = push_response(obs[:, ROLL], obs[:, PITCH], np.asarray(y), round(push.at_s / dt), dt)
        if result.terminated:
            recovery = math.nan
    return EpisodeMetrics(
        index=result.index,
        steps=steps,
        end_reason=result.reason.value,
        fell=bool(result.terminated),
        upright_speed_m_s=speed,
        upright_fraction=float(both_upright.mean()) if steps else 0.0,
        distance_m=result.distance_m,
        episode_return=total,
        reward_terms=terms,
        mean_abs_roll_rad=float(np.mean(np.abs(obs[:, ROLL]))),
        mean_abs_pitch_rad=float(np.mean(np.abs(obs[:, PITCH]))),
        gait_hz=gait.stride_hz,
        gait=gait.gait,
        duty_factor=gait.duty_factor,
        phase_rad=gait.phase_rad,
        swing_amplitude_rad=gait.swing_amplitude_rad,
        mechanical_energy_j=energy_j,
        cost_of_transport=cost_of_transport(energy_j, mass_kg, result.distance_m),
        push_force_n=push.force_n if push is not None else 0.0,
        push_recovery_s=recovery,
        push_lateral_drift_m=drift,
    )


#: Two-sided 95 % quantiles of Student's t for 1..30 degrees of freedom (beyond: the normal's 1.96 is within 4 %).
_T95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
        2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
        2.045, 2.042)  # fmt: skip


def interval95(values: Sequence[float]) -> tuple[float, float]:
    """The mean and the half-width of its 95 % confidence interval (Student's t, n - 1 degrees of freedom);
    NaN half-width for fewer than two values, 0 for values that are all equal."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    mean = float(x.mean())
    if x.size < 2:
        return mean, math.nan
    t = _T95[x.size - 2] if x.size - 1 <= len(_T95) else 1.96
    return mean, float(t * x.std(ddof=1) / math.sqrt(x.size))


@dataclass
class EvaluationReport:
    """The evaluation of one policy: its episodes and their means."""

    policy: str
    env_steps: int | None = None  # the training steps behind a run's policy snapshot, when known
    episodes: list[EpisodeMetrics] = field(default_factory=list)
    stopped_by_operator: bool = False
    unsafe_stop: bool = False
    preflight_failed: bool = False
    #: The control loop's episodes themselves (not serialised), e.g. to score them under another reward.
    results: list[EpisodeResult] = field(default_factory=list, repr=False)

    def mean(self, name: str) -> float:
        values = [float(getattr(e, name)) for e in self.episodes]
        return float(np.mean(values)) if values else math.nan

    def interval(self, name: str) -> tuple[float, float]:
        """The mean of ``name`` over the episodes and the half-width of its 95 % interval (:func:`interval95`)."""
        return interval95([float(getattr(e, name)) for e in self.episodes])

    @property
    def end_reason_rates(self) -> dict[str, float]:
        """The fraction of episodes that ended for each reason (falls, trips and the time limit apart)."""
        n = len(self.episodes)
        return {reason: count / n for reason, count in sorted(self.end_reasons.items())} if n else {}

    @property
    def trip_rate(self) -> float:
        """The fraction of episodes a watchdog ended that was not a tip-over (a joint limit, a lost pose, ...)."""
        if not self.episodes:
            return math.nan
        return float(
            np.mean([e.end_reason not in TIP_OVERS and e.end_reason != "time_limit" for e in self.episodes])
        )

    @property
    def fall_rate(self) -> float:
        """The fraction of episodes that ended with the robot tipped over (fall_tilt, fall_height, roll_limit).

        ``joint_limit`` is terminal too (``fell`` holds for it: no bootstrap past it), but it is a watchdog's trip
        of a robot still on its feet, counted in :attr:`trip_rate`."""
        if not self.episodes:
            return math.nan
        return float(np.mean([e.end_reason in TIP_OVERS for e in self.episodes]))

    @property
    def end_reasons(self) -> dict[str, int]:
        return dict(Counter(e.end_reason for e in self.episodes))

    def mean_terms(self) -> dict[str, float]:
        if not self.episodes:
            return {}
        return {
            k: float(np.mean([e.reward_terms[k] for e in self.episodes]))
            for k in self.episodes[0].reward_terms
        }

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the means, the end reasons, and every episode."""
        names = (
            "upright_speed_m_s", "upright_fraction", "distance_m", "episode_return", "mean_abs_roll_rad",
            "mean_abs_pitch_rad", "gait_hz", "swing_amplitude_rad", "cost_of_transport", "steps",
        )  # fmt: skip
        return {
            "policy": self.policy,
            "env_steps": self.env_steps,
            "episodes": len(self.episodes),
            "mean": {name: self.mean(name) for name in names} | {"reward_terms": self.mean_terms()},
            "ci95": {
                name: self.interval(name) for name in ("upright_speed_m_s", "distance_m", "episode_return")
            },
            "fall_rate": self.fall_rate,
            "trip_rate": self.trip_rate,
            "end_reasons": self.end_reasons,
            "end_reason_rates": self.end_reason_rates,
            "gaits": dict(Counter(e.gait for e in self.episodes)),
            "per_episode": [asdict(e) for e in self.episodes],
            "stopped_by_operator": self.stopped_by_operator,
            "unsafe_stop": self.unsafe_stop,
            "preflight_failed": self.preflight_failed,
        }


def run_policies(
    config: RobotConfig,
    policies: Sequence[tuple[str, int | None, Callable[[FloatArray], FloatArray]]],
    episodes: int,
    *,
    auto_reset: bool,
    make_ask: Callable[[OperatorStop], Callable[[str], str]] | None = None,
    say: Callable[[str], None] = print,
    show_preflight: Callable[[PreflightReport], None] | None = None,
    on_report: Callable[[EvaluationReport], None] | None = None,
    session: OpenedRobot | None = None,
    mass_kg: float | None = None,
    push: PushSpec | None = None,
    emulator_options: dict[str, Any] | None = None,
    reset_command: ResetCommand | None = None,
    live: Callable[[StepRecord], None] | None = None,
) -> list[EvaluationReport]:
    """Evaluate each ``(name, env_steps, policy)`` for ``episodes`` episodes on one opened robot (the operator
    workflow: pre-flight, the reset prompt unless ``auto_reset``), past the action-smoothing schedule.
    ``make_ask`` builds the prompt reader from the loop's operator stop (default: ``input``). ``mass_kg`` (for
    the cost of transport) defaults to the emulated robot's own mass; on hardware it is unknown unless given.
    ``push`` pushes the emulated robot in every episode; ``emulator_options`` (``terrain``, ``randomization``,
    ``seed``) go to the emulator when this opens it. ``live`` (the live view) sees every step too.

    :raises ValueError: for a push on a robot that is not emulated.

    Stops early when the operator stops, a pre-flight fails or a SafeStop is not confirmed.
    """
    from contextlib import nullcontext

    from minitaur_hil.control.loop import ControlLoop
    from minitaur_hil.control.opened_robot import open_robot
    from minitaur_hil.control.operator_flow import run_episodes
    from minitaur_hil.control.records import fan_out

    reports: list[EvaluationReport] = []
    opened = (
        open_robot(config, emulator_options=emulator_options) if session is None else nullcontext(session)
    )
    with opened as robot:
        if push is not None and robot.emulator is None:
            raise ValueError(
                "--push and --push-sweep need the emulator: nobody pushes a real robot by software"
            )
        meter = StepMeter(1.0 / config.rates.policy_hz, push, robot.emulator)
        loop = ControlLoop(config, robot.io, robot.clock, sink=fan_out(meter, live))
        ask = make_ask(loop.operator) if make_ask is not None else input
        with loop.operator.signals():
            for name, env_steps, policy in policies:
                meter.clear()
                run = run_episodes(
                    robot, loop, policy, episodes, auto_reset=auto_reset,
                    first_index=config.legs.smoothing_episodes, ask=ask, say=say, show_preflight=show_preflight,
                    reset_command=reset_command,
                )  # fmt: skip
                report = EvaluationReport(
                    policy=name,
                    env_steps=env_steps,
                    episodes=[
                        episode_metrics(
                            r,
                            config,
                            meter.joules.get(r.index, math.nan),
                            mass_kg if mass_kg is not None else meter.mass_kg.get(r.index, math.nan),
                            push,
                            meter.y.get(r.index, ()),
                        )
                        for r in run.results
                    ],
                    stopped_by_operator=run.stopped_by_operator,
                    unsafe_stop=run.unsafe_stop,
                    preflight_failed=run.preflight_failed,
                    results=run.results,
                )
                reports.append(report)
                if on_report is not None:
                    on_report(report)
                if run.stopped_by_operator or run.unsafe_stop or run.preflight_failed:
                    break
    return reports


def load_policy(path: Path, config: RobotConfig) -> Callable[[FloatArray], FloatArray]:
    """A deterministic numpy policy for this robot's observation and action.

    :raises ValueError: for a file that is not a policy of the right shape (the message names the file).
    """
    from minitaur_hil.rl.numpy_policy import NumpyPolicy
    from minitaur_hil.robot.observation import ACT_DIM, INPUT_DIM

    try:
        net = NumpyPolicy.load(path)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"cannot load policy {path}: {err}") from None
    if net.obs_dim != INPUT_DIM or int(net.action_spec["dim"]) != ACT_DIM:
        raise ValueError(
            f"policy {path} maps {net.obs_dim} → {net.action_spec['dim']}, need {INPUT_DIM} → {ACT_DIM}"
        )
    return lambda x: np.asarray(net(x), dtype=np.float64)


def evaluate_policies(
    config: RobotConfig,
    files: Sequence[tuple[str, int | None, Path]],
    episodes: int,
    **kwargs: Any,
) -> list[EvaluationReport]:
    """Load each policy file and evaluate it (see :func:`run_policies` for the keyword arguments)."""
    policies = [(name, steps, load_policy(path, config)) for name, steps, path in files]
    return run_policies(config, policies, episodes, **kwargs)
