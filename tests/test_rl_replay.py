"""Replay buffer: ring layout, flags, episode boundaries, durability on disk, crash leftovers, rebuild."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from minitaur_hil.rl.replay import Episode, ReplayBuffer

OBS, ACT = 5, 2


def episode(rng: np.random.Generator, t: int, *, terminated: bool) -> Episode:
    term = np.zeros(t, dtype=bool)
    trunc = np.zeros(t, dtype=bool)
    (term if terminated else trunc)[-1] = True
    return Episode(
        rng.normal(size=(t, OBS)).astype(np.float32),
        rng.uniform(-1, 1, size=(t, ACT)).astype(np.float32),
        rng.normal(size=t).astype(np.float32),
        rng.normal(size=(t, OBS)).astype(np.float32),
        term,
        trunc,
    )


def add(buf: ReplayBuffer, ep: Episode) -> int:
    return buf.add_episode(ep.obs, ep.actions, ep.rewards, ep.next_obs, ep.terminated, ep.truncated)


def test_flags_kept_apart_and_boundaries() -> None:
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(100, OBS, ACT)
    e0, e1 = episode(rng, 7, terminated=True), episode(rng, 4, terminated=False)
    assert add(buf, e0) == 0 and add(buf, e1) == 1
    assert len(buf) == 11
    np.testing.assert_array_equal(buf.terminated[:11], np.r_[np.zeros(6), 1, np.zeros(4)])
    np.testing.assert_array_equal(buf.truncated[:11], np.r_[np.zeros(10), 1])
    assert buf.episode_slices() == [(0, 0, 7), (1, 7, 4)]
    np.testing.assert_array_equal(buf.next_obs[7:11], e1.next_obs)


def test_scalar_flags_mark_last_step() -> None:
    buf = ReplayBuffer(10, OBS, ACT)
    buf.add_episode(np.zeros((3, OBS)), np.zeros((3, ACT)), np.zeros(3), np.ones((3, OBS)), True, False)
    np.testing.assert_array_equal(buf.terminated[:3], [0, 0, 1])
    np.testing.assert_array_equal(buf.truncated[:3], [0, 0, 0])


def test_rejects_bad_shapes_and_non_finite() -> None:
    buf = ReplayBuffer(10, OBS, ACT)
    with pytest.raises(ValueError, match="shape"):
        buf.add_episode(np.zeros((3, OBS)), np.zeros((2, ACT)), np.zeros(3), np.zeros((3, OBS)), False, True)
    with pytest.raises(ValueError, match="non-finite"):
        buf.add_episode(np.zeros((1, OBS)), np.zeros((1, ACT)), [np.nan], np.zeros((1, OBS)), False, True)
    with pytest.raises(ValueError, match="dim"):
        buf.add_episode(np.zeros((1, 4)), np.zeros((1, ACT)), [0.0], np.zeros((1, 4)), False, True)
    assert len(buf) == 0


def test_ring_wraps_and_evicts_oldest() -> None:
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(10, OBS, ACT)
    eps = [episode(rng, 4, terminated=False) for _ in range(4)]  # 16 transitions into 10 slots
    for e in eps:
        add(buf, e)
    assert len(buf) == 10 and buf.position == 6
    # Transitions 6..15 remain; transition g lives in slot g % 10.
    np.testing.assert_array_equal(buf.obs[0:4], np.concatenate([eps[2].obs[2:], eps[3].obs[:2]]))
    assert [s[0] for s in buf.episode_slices()] == [1, 2, 3]
    assert buf.episode_slices()[0] == (1, 6, 2)
    assert buf.episode_slices()[2] == (3, 2, 4)
    # An episode longer than the ring keeps its tail.
    big = episode(rng, 25, terminated=True)
    add(buf, big)
    assert len(buf) == 10
    slots = (np.arange(16 + 15, 16 + 25)) % 10
    np.testing.assert_array_equal(buf.obs[slots], big.obs[15:])


def test_sample_shapes_and_coverage() -> None:
    rng = np.random.default_rng(2)
    buf = ReplayBuffer(50, OBS, ACT, seed=3)
    e = episode(rng, 20, terminated=True)
    add(buf, e)
    batch = buf.sample(4000)
    assert batch.obs.shape == (4000, OBS) and batch.actions.shape == (4000, ACT)
    assert batch.rewards.shape == (4000,) and batch.obs.dtype == np.float32
    assert set(np.unique(batch.rewards)) == set(e.rewards)  # only stored transitions, all of them
    assert batch.terminated.sum() > 0
    with pytest.raises(ValueError):
        ReplayBuffer(5, OBS, ACT).sample(1)


def test_reopen_restores_identical_layout(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    live = ReplayBuffer(30, OBS, ACT, path=tmp_path / "replay", seed=0)
    for t in (7, 9, 11, 5, 13, 3):  # 48 transitions, wraps
        add(live, episode(rng, t, terminated=bool(t % 2)))
    again = ReplayBuffer(30, OBS, ACT, path=tmp_path / "replay", seed=0)
    assert again.damaged == []
    assert (again.transitions_added, again.episodes_added, len(again)) == (48, 6, 30)
    for name in ("obs", "next_obs", "actions", "rewards", "terminated", "truncated", "episode_id"):
        np.testing.assert_array_equal(getattr(again, name), getattr(live, name), err_msg=name)
    # A smaller reopened buffer keeps only the newest transitions, in their own slots.
    small = ReplayBuffer(10, OBS, ACT, path=tmp_path / "replay")
    np.testing.assert_array_equal(
        small.rewards[(np.arange(38, 48)) % 10], live.rewards[np.arange(38, 48) % 30]
    )


def test_sampler_state_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    a = ReplayBuffer(100, OBS, ACT, path=tmp_path, seed=7)
    for _ in range(3):
        add(a, episode(rng, 10, terminated=False))
    a.sample(8)
    state = json.loads(json.dumps(a.state_dict()))  # survives a text round trip
    b = ReplayBuffer(100, OBS, ACT, path=tmp_path, seed=99)
    b.load_state_dict(state)
    np.testing.assert_array_equal(a.sample(16).obs, b.sample(16).obs)
    empty = ReplayBuffer(100, OBS, ACT)
    with pytest.raises(ValueError, match="reopen"):
        empty.load_state_dict(state)


def test_kill_9_keeps_completed_episodes(tmp_path: Path) -> None:
    root = tmp_path / "replay"
    script = textwrap.dedent(
        f"""
        import os, signal
        import numpy as np
        from minitaur_hil.rl.replay import ReplayBuffer
        buf = ReplayBuffer(1000, {OBS}, {ACT}, path={str(root)!r})
        for i in range(3):
            t = 10 + i
            buf.add_episode(np.full((t, {OBS}), i), np.zeros((t, {ACT})), np.full(t, float(i)),
                            np.zeros((t, {OBS})), False, True)
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], check=False)
    assert proc.returncode == -9
    buf = ReplayBuffer(1000, OBS, ACT, path=root)
    assert buf.episodes_added == 3 and len(buf) == 33
    np.testing.assert_array_equal(buf.rewards[:33], np.repeat([0.0, 1.0, 2.0], [10, 11, 12]))


def test_crash_leftovers_are_recovered(tmp_path: Path) -> None:
    rng = np.random.default_rng(6)
    root = tmp_path / "replay"
    buf = ReplayBuffer(1000, OBS, ACT, path=root)
    eps = [episode(rng, 6, terminated=False) for _ in range(3)]
    for e in eps:
        add(buf, e)
    index = root / "index.jsonl"
    lines = index.read_text().splitlines()
    # Killed mid-write of a 4th episode (a temp file), and after episode 2's rename but during its index line.
    (root / "episodes" / ".tmp-abc.npz").write_bytes(b"PK\x03\x04partial")
    index.write_text("\n".join(lines[:2]) + "\n" + lines[2][:15])
    again = ReplayBuffer(1000, OBS, ACT, path=root)
    assert again.episodes_added == 3 and len(again) == 18 and again.damaged == []
    np.testing.assert_array_equal(again.obs[12:18], eps[2].obs)
    # The index was repaired: appending works and a third open sees four episodes.
    add(again, eps[0])
    assert ReplayBuffer(1000, OBS, ACT, path=root).episodes_added == 4


def test_damaged_file_reported_then_rebuilt(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    root = tmp_path / "replay"
    buf = ReplayBuffer(1000, OBS, ACT, path=root)
    eps = [episode(rng, 5, terminated=True) for _ in range(3)]
    for e in eps:
        add(buf, e)
    victim = root / "episodes" / "00000001.npz"
    data = bytearray(victim.read_bytes())
    data[-40] ^= 0xFF
    victim.write_bytes(bytes(data))
    damaged = ReplayBuffer(1000, OBS, ACT, path=root)
    assert damaged.damaged == ["00000001.npz"]
    # The learner re-derives the episodes from its logs and rebuilds (here: from the originals, as tuples
    # and mappings too).
    items: list[Episode | dict[str, np.ndarray] | tuple[np.ndarray, ...]] = [
        eps[0],
        {f: getattr(eps[1], f) for f in eps[1].__dataclass_fields__},
        tuple(vars(eps[2]).values()),
    ]
    assert damaged.rebuild(items) == 15
    fresh = ReplayBuffer(1000, OBS, ACT, path=root)
    assert fresh.damaged == [] and fresh.episodes_added == 3
    np.testing.assert_array_equal(fresh.obs[5:10], eps[1].obs)
    assert not any(p.name.startswith(".tmp") for p in (root / "episodes").iterdir())


def test_memory_for_one_million_112d() -> None:
    expected = 1_000_000 * (4 * (2 * 112 + 8) + 12 + 8)
    assert ReplayBuffer.bytes_for(1_000_000, 112, 8) == expected
    assert ReplayBuffer(1000, 112, 8).nbytes == ReplayBuffer.bytes_for(1000, 112, 8)


def test_step_wise_add_matches_add_episode(tmp_path: Path) -> None:
    rng = np.random.default_rng(8)
    e = episode(rng, 6, terminated=True)
    whole = ReplayBuffer(20, OBS, ACT)
    add(whole, e)
    steps = ReplayBuffer(20, OBS, ACT, path=tmp_path)
    for i in range(6):
        steps.add(e.obs[i], e.actions[i], float(e.rewards[i]), e.next_obs[i], e.terminated[i], e.truncated[i])
        assert len(steps) == i + 1  # sampleable at once
    assert steps.pending == 0 and steps.episodes_added == 1
    for name in ("obs", "next_obs", "actions", "rewards", "terminated", "truncated", "episode_id"):
        np.testing.assert_array_equal(getattr(steps, name), getattr(whole, name), err_msg=name)
    # An unfinished episode is in memory only; a reopen sees the finished ones.
    steps.add(e.obs[0], e.actions[0], 0.0, e.next_obs[0], False, False)
    assert steps.pending == 1
    with pytest.raises(RuntimeError):
        add(steps, e)
    assert ReplayBuffer(20, OBS, ACT, path=tmp_path).transitions_added == 6
    assert steps.end_episode() == 1 and steps.end_episode() is None
    assert ReplayBuffer(20, OBS, ACT, path=tmp_path).transitions_added == 7
