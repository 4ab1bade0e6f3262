"""The gymnasium trainer: Pendulum-v1 is solved within 10k steps; runs resume exactly from their run dir."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch

from minitaur_hil.rl.config import SACConfig
from minitaur_hil.rl.gym_trainer import TrainResult, train_gymnasium


@pytest.mark.slow
def test_pendulum_reaches_minus_300_within_10k_steps() -> None:
    # Fixed seed, paper defaults (2x256, batch 256, 1000 warm-up steps). Evaluations every 500 steps stop the
    # run at the first mean return >= -300 over 5 deterministic episodes, which keeps CI time down.
    threads = torch.get_num_threads()
    try:
        result = train_gymnasium(
            "gymnasium:Pendulum-v1",
            10_000,
            seed=0,
            cfg=SACConfig(replay_capacity=10_000),
            eval_every=500,
            stop_at_return=-300.0,
            torch_threads=1,
        )
    finally:
        torch.set_num_threads(threads)
    final = result.final_eval
    assert final is not None and len(final.returns) == 5
    assert result.env_steps <= 10_000
    assert final.mean_return >= -300.0, [(e.env_steps, round(e.mean_return)) for e in result.evals]
    # The temperature was learnt: alpha fell from 1 towards the entropy target -|A| = -1.
    last = result.episode_metrics[-1]
    assert last["alpha"] < 0.8 and last["target_entropy"] == -1.0


def tiny_cfg() -> SACConfig:
    return SACConfig(hidden_sizes=(32, 32), batch_size=32, learning_starts=150, replay_capacity=2_000)


def test_resume_from_run_dir_matches_uninterrupted(tmp_path: Path) -> None:
    def params(res_agent: object) -> list[torch.Tensor]:
        sd = res_agent.state_dict()  # type: ignore[attr-defined]
        return [*sd["actor"].values(), *sd["critic"].values(), *sd["critic_target"].values(), sd["log_alpha"]]

    def run(steps: int, name: str) -> TrainResult:
        return train_gymnasium(
            "Pendulum-v1",
            steps,
            3,
            tiny_cfg(),
            schedule="episode",
            run_dir=tmp_path / name,
            checkpoint_every_episodes=1,
        )

    full = run(600, "a")
    run(400, "b")  # stops after two episodes with a checkpoint ...
    resumed = run(600, "b")  # ... and a new call continues from it
    # Episodic schedule: after each 200-step episode (past the 150 warm-up steps), 200 updates.
    assert full.updates == 600 == resumed.updates
    for a, b in zip(params(full.agent), params(resumed.agent), strict=True):
        assert torch.equal(a, b)
    rows = list(csv.DictReader((tmp_path / "b" / "metrics.csv").open()))
    assert [int(float(r["episode"])) for r in rows] == [0, 1, 2]
    assert all(np.isfinite(float(rows[-1][k])) for k in ("critic_loss", "alpha", "entropy", "q1"))


def test_step_schedule_utd_and_metrics() -> None:
    seen: list[str] = []
    cfg = SACConfig(hidden_sizes=(32, 32), batch_size=32, learning_starts=100, utd_ratio=2)
    res = train_gymnasium(
        "Pendulum-v1",
        250,
        0,
        cfg,
        eval_at=(200,),
        eval_episodes=1,
        keep_update_metrics_every=10,
        on_metrics=lambda kind, _: seen.append(kind),
    )
    assert res.updates == 2 * (250 - 100 + 1)
    assert [e.env_steps for e in res.evals] == [200, 250]
    assert seen.count("update") == res.updates and seen.count("episode") == 2 and seen.count("eval") == 2
    assert len(res.update_metrics) == res.updates // 10
    assert {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q1", "update_time_s"} <= set(
        res.update_metrics[0]
    )
