"""The wire format, the mocap join, and the durable spool/inbox."""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest

from minitaur_hil.system.episode import Episode, MocapTrack
from minitaur_hil.system.join import interpolate_poses
from minitaur_hil.system.spool import Inbox, Spool
from minitaur_hil.system.wire import WireError, pack, unpack


def make_episode(steps: int = 5, seq: int = 0) -> Episode:
    rng = np.random.default_rng(seq)
    t = 0.02 * np.arange(steps + 1)
    return Episode(
        collector_id="robot-1",
        seq=seq,
        index=seq,
        policy_version=3,
        policy_age_s=1.5,
        t=t,
        policy_input=rng.standard_normal((steps + 1, 112)).astype(np.float32),
        observation=rng.standard_normal((steps + 1, 12)).astype(np.float32),
        action=rng.uniform(-1, 1, (steps, 8)).astype(np.float32),
        terminated=False,
        truncated=True,
        end_reason="time_limit",
        mocap=MocapTrack(t=np.arange(0, 0.2, 1 / 120), pos=np.zeros((24, 3)), tracked=np.ones(24, bool)),
        safety_events=[{"reason": "none"}],
        stats={"overruns": 0.0},
    )


def test_arrays_round_trip_bit_exact() -> None:
    arrays = {
        "f32": np.arange(12, dtype=np.float32).reshape(3, 4),
        "f64": np.array([np.pi, -0.0, np.inf]),
        "bool": np.array([True, False]),
        "big_endian": np.arange(3, dtype=">f4"),
    }
    out = unpack(pack(arrays))
    for key, value in arrays.items():
        assert out[key].dtype.byteorder in ("<", "=", "|")
        np.testing.assert_array_equal(out[key], value)
    assert out["f32"].flags.writeable


def test_episode_envelope_round_trip() -> None:
    ep = make_episode()
    back = Episode.from_envelope(unpack(pack(ep.to_envelope("abc"))))
    np.testing.assert_array_equal(back.policy_input, ep.policy_input)
    np.testing.assert_array_equal(back.action, ep.action)
    assert back.truncated and not back.terminated
    assert back.collector_id == "robot-1" and back.policy_version == 3


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"a": {"__nd__": True, "dtype": "|O", "shape": [1], "data": b"x" * 8}}),
        msgpack.packb({"a": {"__nd__": True, "dtype": "<f4", "shape": [4], "data": b"x" * 15}}),
        msgpack.packb({"a": {"__nd__": True, "dtype": "<f4", "shape": [-1], "data": b""}}),
        msgpack.packb({"a": {"__nd__": True, "dtype": "<f4", "shape": "4", "data": b"x" * 16}}),
    ],
)
def test_malformed_payloads_raise_wire_error(payload: bytes) -> None:
    with pytest.raises(WireError):
        unpack(payload)


def test_object_arrays_cannot_be_sent() -> None:
    with pytest.raises(WireError):
        pack({"x": np.array([object()], dtype=object)})


def test_inconsistent_episode_rejected() -> None:
    env = make_episode().to_envelope("abc")
    env["action"] = np.zeros((9, 8), np.float32)
    env["t"] = np.zeros(3)
    with pytest.raises(WireError, match="shape"):
        Episode.from_envelope(unpack(pack(env)))


def test_join_interpolates_and_flags_gaps() -> None:
    track = MocapTrack(
        t=np.array([0.0, 0.01, 0.02, 0.10, 0.11]),
        pos=np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0], [11, 0, 0]], dtype=float),
        tracked=np.array([True, True, True, True, False]),
    )
    joined = interpolate_poses(np.array([0.005, 0.02, 0.05, 0.105, -0.01]), track, max_gap_s=0.03)
    assert joined.fresh.tolist() == [True, True, False, False, False]
    assert joined.pos[0, 0] == pytest.approx(0.5)
    assert joined.pos[1, 0] == pytest.approx(2.0)
    assert np.isnan(joined.pos[2]).all()  # the 80 ms gap is not bridged
    assert joined.n_stale == 3


def test_join_ignores_nan_samples() -> None:
    track = MocapTrack(
        t=np.array([0.0, 0.01, 0.02]),
        pos=np.array([[0, 0, 0], [np.nan, 0, 0], [2, 0, 0]], dtype=float),
        tracked=np.ones(3, bool),
    )
    joined = interpolate_poses(np.array([0.01]), track, max_gap_s=0.025)
    assert joined.fresh[0] and joined.pos[0, 0] == pytest.approx(1.0)


def test_spool_survives_reopen_and_acks(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool")
    for seq in range(3):
        spool.put(seq, make_episode(seq=seq).to_envelope("h"))
    (tmp_path / "spool" / "0000000009.msgpack.tmp").write_bytes(b"half-written")
    spool.ack(1)
    reopened = Spool(tmp_path / "spool")
    assert reopened.pending() == [0, 2]
    assert reopened.next_seq() == 3
    assert not list((tmp_path / "spool").glob("*.tmp"))
    assert Episode.from_envelope(unpack(reopened.load(2))).seq == 2


def test_inbox_dedups_across_restarts(tmp_path: Path) -> None:
    inbox = Inbox(tmp_path / "inbox")
    env = make_episode(seq=7).to_envelope("h")
    assert inbox.accept("robot-1", 7, env)
    assert not inbox.accept("robot-1", 7, env)
    assert inbox.accept("robot-2", 7, env)
    again = Inbox(tmp_path / "inbox")
    assert len(again) == 2 and ("robot-1", 7) in again
    assert not again.accept("robot-1", 7, env)
    assert Episode.from_envelope(again.read(1)).seq == 7
    with pytest.raises(ValueError, match="collector id"):
        again.accept("../etc", 1, env)
