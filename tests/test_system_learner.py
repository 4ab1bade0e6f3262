"""The learner: rewards from joined mocap poses, stale steps flagged, durable replay, exact resume."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from minitaur_hil.config import load_robot_config
from minitaur_hil.robot.mdp import JointBand, episode_rewards, joint_limit_penalty
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.learner import Learner, episode_to_transitions
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.spool import Inbox
from minitaur_hil.system.wire import WireError
from tests.helpers import make_learner, synthetic_episode


def test_rewards_use_interpolated_progress() -> None:
    robot = load_robot_config(None)
    train = TrainConfig(reward_scale=10.0)
    ep = synthetic_episode(0)
    tr = episode_to_transitions(ep, robot, train)
    assert tr.stale_steps == 0 and len(tr.rewards) == ep.steps
    x = 0.3 * (ep.t - ep.t[0])
    obs = ep.observation[1:].astype(np.float64)
    expected = episode_rewards(
        robot.reward, x, ep.action.astype(np.float64), obs[:, 0], obs[:, 4:12], policy_dt_s=0.02,
        joint_band=JointBand.for_robot(robot),
    )  # fmt: skip
    np.testing.assert_allclose(tr.rewards, 10.0 * expected, rtol=1e-5, atol=1e-6)
    # these synthetic motor angles (about 0 rad) lie below the joint limits: the learner charges the cost
    assert np.all(joint_limit_penalty(obs[:, 4:12], JointBand.for_robot(robot)) > 0)
    assert tr.forward_m == pytest.approx(0.3 * ep.steps * 0.02, rel=1e-6)
    assert tr.truncated[-1] and not tr.terminated.any()


def test_steps_without_fresh_pose_get_no_reward() -> None:
    robot = load_robot_config(None)
    ep = synthetic_episode(2, gap=(0.1, 0.25))  # 150 ms occlusion
    tr = episode_to_transitions(ep, robot, TrainConfig())
    assert 0 < tr.stale_steps < ep.steps
    assert len(tr.rewards) == ep.steps - tr.stale_steps
    assert np.all(np.isfinite(tr.rewards))


def drive(learner: Learner, seqs: range) -> None:
    for seq in seqs:
        learner.accept("emu", seq, synthetic_episode(seq).to_envelope("h"))
        learner.update()
        learner.finish_episode_rows()


def test_duplicates_ignored_and_metrics_written(tmp_path: Path) -> None:
    learner = make_learner(tmp_path / "run")
    drive(learner, range(3))
    learner.accept("emu", 1, synthetic_episode(1).to_envelope("h"))
    assert learner.counters["episodes"] == 3 and learner.counters["env_steps"] == 90
    assert learner.counters["updates"] == 90 - 20
    rows = read_csv(tmp_path / "run" / "metrics.csv")
    assert [r["episode"] for r in rows] == ["0", "1", "2"]
    assert len(read_csv(tmp_path / "run" / "updates.csv")) == 70
    with pytest.raises(FileExistsError, match="--resume"):
        make_learner(tmp_path / "run")


def test_resume_is_exact(tmp_path: Path) -> None:
    straight = make_learner(tmp_path / "a")
    drive(straight, range(6))

    first = make_learner(tmp_path / "b")
    drive(first, range(3))
    first.checkpoint({"collector_episode": 3})
    first.close()
    resumed = make_learner(tmp_path / "b", resume=True)
    assert resumed.resume_extra == {"collector_episode": 3}
    assert resumed.counters == first.counters
    drive(resumed, range(3, 6))

    for key, value in straight.agent.state_dict()["actor"].items():
        assert np.array_equal(value.numpy(), resumed.agent.state_dict()["actor"][key].numpy()), key
    assert straight.agent.alpha == resumed.agent.alpha
    assert straight.counters == resumed.counters


def test_an_accepted_episode_is_written_once_and_never_read_back(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    learner = make_learner(tmp_path / "run")
    reads: list[int] = []
    monkeypatch.setattr(learner.inbox, "read", lambda position: reads.append(position))
    drive(learner, range(3))
    assert reads == [] and learner.counters["episodes"] == 3 and len(learner.replay) == 90
    assert len(Inbox(tmp_path / "run" / "replay")) == 3  # each one stored durably
    # The replay built from the stored copies (a resume) equals the one built from the episodes as received.
    learner.close()
    fresh = make_learner(tmp_path / "run", resume=True)  # no checkpoint yet: rebuilt from the stored copies
    for name in ("obs", "actions", "rewards", "next_obs"):
        assert np.array_equal(getattr(fresh.replay, name)[:90], getattr(learner.replay, name)[:90]), name
    fresh.close()


def test_crash_after_receive_loses_nothing(tmp_path: Path) -> None:
    learner = make_learner(tmp_path / "run")
    drive(learner, range(2))
    learner.checkpoint({})
    learner.accept("emu", 2, synthetic_episode(2).to_envelope("h"))  # stored, then the process "dies"
    del learner
    back = make_learner(tmp_path / "run", resume=True)
    assert back.counters["episodes"] == 3 and back.counters["env_steps"] == 90
    assert len(back.replay) == 90


def test_policy_version_moves_only_with_new_weights(tmp_path: Path) -> None:
    learner = make_learner(tmp_path / "run")
    drive(learner, range(2))
    v1, arrays1 = learner.export_weights("h")
    v1_again, _ = learner.export_weights("h")
    assert v1 == v1_again == 1
    drive(learner, range(2, 3))
    v2, arrays2 = learner.export_weights("h")
    assert v2 == 2
    assert not np.array_equal(arrays1["mean.weight"], arrays2["mean.weight"])
    assert (tmp_path / "run" / "policy" / "latest.npz").is_file()


def test_corrupt_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    learner = make_learner(tmp_path / "run")
    drive(learner, range(2))
    learner.checkpoint({})
    path = tmp_path / "run" / "checkpoints" / "latest.pt"
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])  # cut short, as by a full disk
    with pytest.raises(ValueError, match="not a loadable run checkpoint"):
        make_learner(tmp_path / "run", resume=True)


def test_a_fall_without_a_last_pose_is_counted(tmp_path: Path) -> None:
    robot = load_robot_config(None)
    ep = synthetic_episode(1, gap=(0.55, 1.0))  # terminated (seq 1); the markers vanish for the last steps
    tr = episode_to_transitions(ep, robot, TrainConfig())
    assert ep.terminated and not tr.terminated.any()
    learner = make_learner(tmp_path / "run")
    learner.accept("emu", 1, ep.to_envelope("h"))
    learner.finish_episode_rows()
    assert read_csv(tmp_path / "run" / "metrics.csv")[0]["terminal_dropped"] == "1"


# -- issue 14: a poisoned episode must not stall training ----------------------------------------------------


def poisoned(seq: int) -> dict[str, Any]:
    env = synthetic_episode(seq).to_envelope("h")
    env["policy_input"] = env["policy_input"].copy()
    env["policy_input"][3, 7] = np.nan
    return env


def test_poisoned_episode_is_refused_before_it_is_stored(tmp_path: Path) -> None:
    learner = make_learner(tmp_path / "run")
    with pytest.raises(WireError, match="non-finite"):
        learner.accept("emu", 0, poisoned(0))
    assert len(learner.inbox) == 0  # never stored, so never acknowledged: nothing to stall on
    drive(learner, range(1, 3))
    assert learner.counters["episodes"] == 2 and learner.counters["inbox_applied"] == 2
    assert len(learner.replay) == 60


def test_a_bad_stored_episode_is_skipped_on_resume(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """Stored by an older version (or damaged on disk): the resume warns and goes on without it."""
    learner = make_learner(tmp_path / "run")
    drive(learner, range(2))
    learner.checkpoint({})
    learner.close()
    inbox = Inbox(tmp_path / "run" / "replay")
    inbox.accept("emu", 2, poisoned(2))  # behind the learner's back
    inbox.accept("emu", 3, synthetic_episode(3).to_envelope("h"))
    with caplog.at_level(logging.WARNING, logger="minitaur_hil.system.learner"):
        back = make_learner(tmp_path / "run", resume=True)
    assert back.unusable_episodes == 1
    assert any(
        "stored episode 2" in r.getMessage() and "non-finite" in r.getMessage() for r in caplog.records
    )
    assert back.counters["episodes"] == 3 and back.counters["inbox_applied"] == 4
    drive(back, range(4, 5))  # and training goes on
    assert back.counters["episodes"] == 4 and back.counters["updates"] == 120 - 20


def test_episodes_beyond_the_robots_bounds_are_refused(tmp_path: Path) -> None:
    learner = make_learner(tmp_path / "run")
    max_steps = learner.robot.episode.max_steps
    with pytest.raises(WireError, match=f"at most {max_steps}"):
        learner.accept("emu", 0, synthetic_episode(0, steps=max_steps + 1).to_envelope("h"))
    wild = synthetic_episode(1)
    wild.action[:] = 1e30
    with pytest.raises(WireError, match=r"beyond \[-1, 1\]"):
        learner.accept("emu", 1, wild.to_envelope("h"))
    with pytest.raises(WireError, match="offered as"):
        learner.accept("robot-9", 2, synthetic_episode(2).to_envelope("h"))  # another collector's episode
    assert len(learner.inbox) == 0
    learner.accept("emu", 3, synthetic_episode(3, steps=max_steps).to_envelope("h"))
    assert learner.counters["env_steps"] == max_steps
