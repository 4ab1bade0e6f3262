"""Replay buffer: ring layout, flags, episode boundaries, durability on disk, crash leftovers, rebuild."""

from __future__ import annotations

import json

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


def test_contents_round_trip_restores_identical_layout() -> None:
    """The gymnasium trainer's checkpoint carries the replay: a restored buffer has the same slots, counters
    and, with the sampler state, samples the same transitions."""
    rng = np.random.default_rng(4)
    live = ReplayBuffer(30, OBS, ACT, seed=0)
    for t in (7, 9, 11, 5, 13, 3):  # 48 transitions, wraps
        add(live, episode(rng, t, terminated=bool(t % 2)))
    live.sample(8)
    again = ReplayBuffer(30, OBS, ACT, seed=99)
    again.restore(live.contents())
    again.load_state_dict(json.loads(json.dumps(live.state_dict())))  # survives a text round trip
    assert (again.transitions_added, again.episodes_added, len(again)) == (48, 6, 30)
    for name in ("obs", "next_obs", "actions", "rewards", "terminated", "truncated", "episode_id"):
        np.testing.assert_array_equal(getattr(again, name), getattr(live, name), err_msg=name)
    np.testing.assert_array_equal(again.sample(16).obs, live.sample(16).obs)
    partial = ReplayBuffer(100, OBS, ACT)
    add(partial, episode(rng, 5, terminated=False))
    assert len(partial.contents()["rewards"]) == 5  # only the filled slots travel
    with pytest.raises(ValueError, match="do not fit"):
        ReplayBuffer(4, OBS, ACT).restore(partial.contents())


def test_sampler_state_needs_the_contents_first() -> None:
    rng = np.random.default_rng(5)
    a = ReplayBuffer(100, OBS, ACT, seed=7)
    for _ in range(3):
        add(a, episode(rng, 10, terminated=False))
    with pytest.raises(ValueError, match="refill"):
        ReplayBuffer(100, OBS, ACT).load_state_dict(a.state_dict())
    a.add(np.zeros(OBS), np.zeros(ACT), 0.0, np.zeros(OBS), False, False)
    with pytest.raises(RuntimeError, match="in progress"):
        a.contents()


def test_memory_for_one_million_112d() -> None:
    expected = 1_000_000 * (4 * (2 * 112 + 8) + 12 + 8)
    assert ReplayBuffer.bytes_for(1_000_000, 112, 8) == expected
    assert ReplayBuffer(1000, 112, 8).nbytes == ReplayBuffer.bytes_for(1000, 112, 8)


def test_step_wise_add_matches_add_episode() -> None:
    rng = np.random.default_rng(8)
    e = episode(rng, 6, terminated=True)
    whole = ReplayBuffer(20, OBS, ACT)
    add(whole, e)
    steps = ReplayBuffer(20, OBS, ACT)
    for i in range(6):
        steps.add(e.obs[i], e.actions[i], float(e.rewards[i]), e.next_obs[i], e.terminated[i], e.truncated[i])
        assert len(steps) == i + 1  # sampleable at once
    assert steps.pending == 0 and steps.episodes_added == 1
    for name in ("obs", "next_obs", "actions", "rewards", "terminated", "truncated", "episode_id"):
        np.testing.assert_array_equal(getattr(steps, name), getattr(whole, name), err_msg=name)
    # An unfinished episode blocks a whole-episode add until it is closed.
    steps.add(e.obs[0], e.actions[0], 0.0, e.next_obs[0], False, False)
    assert steps.pending == 1
    with pytest.raises(RuntimeError):
        add(steps, e)
    assert steps.end_episode() == 1 and steps.end_episode() is None
    assert (steps.transitions_added, steps.episodes_added) == (7, 2)
