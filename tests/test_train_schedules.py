"""`train`'s two schedules: collection and learning overlapped (the learner in its own process) and the paper's
strictly alternating ``sync``. Same UTD accounting; overlapped episodes run the weights one training behind;
an overlapped run stopped and resumed equals an uninterrupted one bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from minitaur_hil.config import parse_robot_config
from minitaur_hil.rl.numpy_policy import NumpyPolicy
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.trainer import train_in_process

pytest.importorskip("torch")
pytest.importorskip("pybullet")

ROBOT = parse_robot_config(
    {"episode": {"max_steps": 30}, "gains": {"stand_ramp_s": 0.1}, "safestop": {"damping_s": 0.02}}
)
LEARNING_STARTS = 45  # inside the second episode: the first trained weights come mid-run


def train_config(total_steps: int) -> TrainConfig:
    sac = {
        "hidden_sizes": [16, 16],
        "batch_size": 8,
        "learning_starts": LEARNING_STARTS,
        "replay_capacity": 2000,
    }
    return TrainConfig(seed=3, total_steps=total_steps, torch_threads=1, policy_snapshot_steps=0, sac=sac)


def run(root: Path, schedule: str, total_steps: int, **kwargs: object):  # type: ignore[no-untyped-def]
    return train_in_process(ROBOT, train_config(total_steps), root, schedule=schedule, **kwargs)  # type: ignore[arg-type]


def rows(root: Path) -> list[dict[str, str]]:
    return read_csv(root / "metrics.csv")


@pytest.fixture(scope="module")
def both(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    roots = {s: tmp_path_factory.mktemp(s) / "run" for s in ("sync", "overlap")}
    for schedule, root in roots.items():
        summary = run(root, schedule, total_steps=150)
        assert not summary.stopped_by_operator
    return roots


def test_both_schedules_keep_the_utd_accounting(both: dict[str, Path]) -> None:
    for root in both.values():
        table = rows(root)
        assert [int(r["episode"]) for r in table] == list(range(5))
        last = table[-1]
        # Every update owed for the data and none ahead of it: UTD 1 × the steps past learning_starts.
        assert int(last["updates"]) == int(last["total_steps"]) - LEARNING_STARTS
        assert len(read_csv(root / "updates.csv")) == int(last["updates"])
        for r in table:  # after each episode's training, never more updates than its data allows
            assert int(r["updates"]) <= max(0, int(r["total_steps"]) - LEARNING_STARTS)


def test_overlapped_episodes_run_the_weights_one_training_behind(both: dict[str, Path]) -> None:
    sync = [int(r["policy_version"]) for r in rows(both["sync"])]
    overlap = [int(r["policy_version"]) for r in rows(both["overlap"])]
    # Episodes 1-2 act uniformly (version 0) in both; then sync runs the freshest weights, overlap the ones
    # of the training that ended before the episode started.
    assert sync[:2] == overlap[:2] == [0, 0]
    assert sync[2:] == [1, 2, 3]
    assert overlap[2:] == [1, 1, 2]
    for root in both.values():
        assert NumpyPolicy.load(root / "policy" / "latest.npz").obs_dim == 112


def test_an_overlapped_run_resumed_equals_an_uninterrupted_one(tmp_path: Path, both: dict[str, Path]) -> None:
    root = tmp_path / "resumed"
    first = run(root, "overlap", total_steps=10_000, max_episodes=3)
    assert first.episodes == 3
    run(root, "overlap", total_steps=150, resume=True)
    straight, resumed = rows(both["overlap"]), rows(root)
    assert [r["episode"] for r in resumed] == [r["episode"] for r in straight]
    for column in ("return", "total_steps", "updates", "policy_version", "alpha", "critic_loss"):
        assert [r[column] for r in resumed] == [r[column] for r in straight], column
    a = np.load(both["overlap"] / "policy" / "latest.npz")
    b = np.load(root / "policy" / "latest.npz")
    assert all(np.array_equal(a[k], b[k]) for k in a.files if k != "meta")


def test_a_refused_resume_is_a_clear_error_from_the_learner_process(tmp_path: Path) -> None:
    from minitaur_hil.system.trainer import TrainerError

    root = tmp_path / "run"
    run(root, "overlap", total_steps=30)
    (root / "checkpoints" / "latest.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TrainerError) as refused:
        run(root, "overlap", total_steps=60, resume=True)
    assert refused.value.exit_code == 2 and "latest.pt" in str(refused.value)


@pytest.mark.parametrize("schedule", ["sync", "overlap"])
def test_a_damaged_stored_episode_does_not_cost_the_episodes_after_it(tmp_path: Path, schedule: str) -> None:
    """The next episode's seq follows every stored episode, the damaged one too: counting only the usable
    ones handed out a stored seq again, and each new episode was then taken for a duplicate."""
    root = tmp_path / "run"
    run(root, schedule, total_steps=10_000, max_episodes=2)
    (damaged,) = (root / "replay").glob("00000001__*.msgpack")
    damaged.write_bytes(b"\x93 not msgpack of an episode")
    for checkpoint in (root / "checkpoints").glob("*.pt"):  # killed before a checkpoint saw episode 1
        checkpoint.unlink()
    resumed = run(root, schedule, total_steps=10_000, max_episodes=2, resume=True)
    stored = sorted(p.name.split("__")[2] for p in (root / "replay").glob("*.msgpack"))
    assert stored == [f"{seq:010d}.msgpack" for seq in range(4)]
    assert resumed.episodes == 3  # the usable stored one and the two new ones, the damaged one left out
    assert [int(r["seq"]) for r in rows(root)] == [0, 1, 2, 3]
