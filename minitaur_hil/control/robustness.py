"""The paper's robustness test in the emulator: lateral pushes of growing force for 0.5 s during steady walking,
until the policy falls (its SAC policy withstood 220 N, the best of 1000 PPO trials 130 N).

Each trial runs an emulator of its own seed (``emulator.seed + trial``: the terrain layout and, with
randomisation, the physics) and pushes at a slightly different moment of the stride (``at_s`` plus a third of a
typical 2.5 Hz stride per trial), because whether a push topples a trotting robot depends on which feet are
down. A trial raises the
force by ``step_n`` from ``start_n`` until an episode ends in a fall (or ``max_n``); it reports the largest force
withstood, the first force that toppled it, and the recovery time and lateral drift at the largest force
withstood. Episodes last until ``recover_s`` after the push ends.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from minitaur_hil.control.evaluation import PushSpec, run_policies

if TYPE_CHECKING:
    from minitaur_hil.config import RobotConfig
    from minitaur_hil.control.opened_robot import OpenedRobot

__all__ = ["PushTerms", "PushTrial", "push_sweep", "push_terms"]

TRIAL_OFFSET_S = 0.13  # about a third of a 2.5 Hz stride


@dataclass(frozen=True)
class PushTerms:
    """A push in the terms its number needs to be compared with another: the force, held ``duration_s``
    (applied at every physics step here), its impulse, and the paper-style equivalent.

    pybullet clears an external force after every ``stepSimulation``; a push randomiser that applies it once
    per control step (as pybullet's own Minitaur envs do) delivers on average ``F x sim_dt / control_dt``. The
    force such a push must name to deliver our continuous ``F`` is ``F x control_dt / sim_dt``: the
    ``paper_equivalent_n`` to set beside the paper's "220 N for 0.5 s" (which, as a continuous force, would be
    110 N s on a 6 kg robot: more than friction holds).
    """

    force_n: float
    duration_s: float
    sim_dt_s: float
    control_dt_s: float

    @property
    def impulse_n_s(self) -> float:
        return self.force_n * self.duration_s

    @property
    def paper_equivalent_n(self) -> float:
        return self.force_n * self.control_dt_s / self.sim_dt_s

    def to_dict(self) -> dict[str, float]:
        return {
            **asdict(self),
            "impulse_n_s": self.impulse_n_s,
            "paper_equivalent_n": self.paper_equivalent_n,
        }


def push_terms(robot: OpenedRobot, force_n: float, duration_s: float = 0.5) -> PushTerms:
    """:class:`PushTerms` of a push on an opened emulated robot (its physics step, its policy step)."""
    assert robot.emulator is not None
    return PushTerms(force_n, duration_s, robot.emulator.config.sim_dt_s, 1.0 / robot.config.rates.policy_hz)


@dataclass
class PushTrial:
    trial: int  # also the emulator seed's offset
    at_s: float
    withstood_n: float  # the largest force that did not topple the robot (0: the first one did)
    fell_at_n: float | None  # the first force that did (None: none up to the maximum)
    recovery_s: float  # at the largest force withstood
    lateral_drift_m: float
    fell_before_push: bool = False  # the policy fell on its own before the push came: no verdict
    interrupted: str | None = (
        None  # an episode ended neither by the time limit nor a fall: the reason, no verdict
    )
    forces: list[dict[str, float | bool | str]] = field(default_factory=list)
    #: The largest force withstood in the terms of :class:`PushTerms` (impulse, dt's, paper-style equivalent).
    withstood: PushTerms | None = None
    #: The emulator's physics step and the policy step of the trial, s (what a paper-style force depends on).
    sim_dt_s: float = math.nan
    control_dt_s: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        from minitaur_hil.logs.codec import finite_only

        doc = asdict(self)
        doc["withstood"] = None if self.withstood is None else self.withstood.to_dict()
        return dict(finite_only(doc))


def push_sweep(
    config: RobotConfig,
    policy: Callable[[np.ndarray], np.ndarray],
    *,
    start_n: float = 20.0,
    step_n: float = 20.0,
    max_n: float = 400.0,
    trials: int = 3,
    at_s: float = 2.0,
    duration_s: float = 0.5,
    recover_s: float = 3.0,
    emulator_options: dict[str, Any] | None = None,
    on_force: Callable[[int, float, bool], None] | None = None,
) -> list[PushTrial]:
    """Push the emulated robot running ``policy`` harder each episode until it falls; one result per trial.

    :raises ValueError: for a robot that is not emulated, or a sweep that makes no sense.
    """
    from minitaur_hil.control.opened_robot import open_robot

    if not config.is_emulated:
        raise ValueError("--push-sweep needs the emulator: nobody pushes a real robot by software")
    if not (0 < start_n <= max_n and step_n > 0 and trials >= 1 and at_s > 0 and duration_s > 0):
        raise ValueError(
            "push sweep: need 0 < start <= max, step > 0, trials >= 1, push time and duration > 0"
        )
    hz = config.rates.policy_hz
    steps = math.ceil((at_s + (trials - 1) * TRIAL_OFFSET_S + duration_s + recover_s) * hz)
    short = config.model_copy(update={"episode": config.episode.model_copy(update={"max_steps": steps})})
    results: list[PushTrial] = []
    for trial in range(trials):
        # Each trial is an emulator of its own seed (terrain layout, randomised physics) and push time.
        seeded = short.model_copy(
            update={"emulator": short.emulator.model_copy(update={"seed": short.emulator.seed + trial})}
        )
        with open_robot(seeded, emulator_options=emulator_options) as robot:
            when = at_s + trial * TRIAL_OFFSET_S
            terms = push_terms(robot, 0.0, duration_s)
            outcome = PushTrial(trial, when, 0.0, None, math.nan, math.nan, sim_dt_s=terms.sim_dt_s,
                                control_dt_s=terms.control_dt_s)  # fmt: skip
            force = start_n
            while force <= max_n + 1e-9:
                push = PushSpec(force, when, duration_s)
                (report,) = run_policies(
                    seeded, [(f"push {force:.0f} N", None, policy)], 1, auto_reset=True, say=lambda _: None,
                    session=robot, push=push,
                )  # fmt: skip
                if not report.episodes:
                    break  # the operator flow stopped (operator, pre-flight): no verdict
                episode = report.episodes[0]
                fell = episode.fell
                outcome.forces.append(
                    {"force_n": force, "fell": fell, "end_reason": episode.end_reason,
                     "recovery_s": episode.push_recovery_s, "lateral_drift_m": episode.push_lateral_drift_m}
                )  # fmt: skip
                if fell and episode.steps < round(when * hz):
                    outcome.fell_before_push = True
                    break
                if not fell and episode.end_reason != "time_limit":
                    # The operator, a watchdog or an error ended it: that says nothing about the push.
                    outcome.interrupted = episode.end_reason
                    break
                if on_force is not None:
                    on_force(trial, force, fell)
                if fell:
                    outcome.fell_at_n = force
                    break
                outcome.withstood_n = force
                outcome.withstood = push_terms(robot, force, duration_s)
                outcome.recovery_s = episode.push_recovery_s
                outcome.lateral_drift_m = episode.push_lateral_drift_m
                force += step_n
        results.append(outcome)
        if outcome.interrupted is not None:
            break  # the operator or a watchdog stopped it: no further trials
    return results
