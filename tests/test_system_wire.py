"""The wire format, the mocap join, and the durable spool/inbox."""

from __future__ import annotations

from pathlib import Path

import msgpack
import numpy as np
import pytest

from minitaur_hil.system.episode import Episode, EpisodeLimits, MocapTrack
from minitaur_hil.system.join import interpolate_poses
from minitaur_hil.system.spool import CollectorIdError, Inbox, Spool, check_collector_id
from minitaur_hil.system.wire import WireError, pack, unpack
from tests.helpers import make_episode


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


# -- issue 14: hostile and broken input ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad", ["", ".", "..", ".hidden", "-x", "_x", "a__b", "robot_", "a/b", "x" * 65, "é"]
)
def test_collector_ids_that_would_misname_files_are_refused(bad: str) -> None:
    """'..' put the spool in the run root (and deleted its *.tmp); '__' and a trailing '_' broke the inbox."""
    with pytest.raises(CollectorIdError, match="collector id"):
        check_collector_id(bad)


def test_inbox_reloads_every_id_the_check_accepts(tmp_path: Path) -> None:
    ids = ["robot-1", "r", "a_b", "a.b", "9", "A-_.z", "x" * 64]
    inbox = Inbox(tmp_path / "inbox")
    for seq, cid in enumerate(ids):
        assert check_collector_id(cid) == cid
        assert inbox.accept(cid, seq, make_episode(seq=seq).to_envelope("h"))
    # one stored by an older version, whose check let a trailing '_' through: it must reload too
    (tmp_path / "inbox" / f"{len(ids):08d}__old_-__0000000007.msgpack").write_bytes(
        pack(make_episode(seq=7).to_envelope("h"))
    )
    again = Inbox(tmp_path / "inbox")
    assert len(again) == len(ids) + 1
    assert all((cid, seq) in again for seq, cid in enumerate(ids)) and ("old_-", 7) in again


def _mutated(**fields: object) -> dict[str, object]:
    env = make_episode().to_envelope("h")
    env.update(fields)
    return env


@pytest.mark.parametrize(
    "env",
    [
        _mutated(stats={"x": None}),
        _mutated(stats={"x": "1"}),
        _mutated(stats={str(i): 0.0 for i in range(1000)}),
        _mutated(mocap_t=5),
        _mutated(t={"a": 1}),
        _mutated(seq=-1),
        _mutated(seq=True),
        _mutated(index=-5),
        _mutated(policy_age_s="old"),
        _mutated(policy_age_s=float("nan")),
        _mutated(end_reason=12),
        _mutated(end_reason="x" * 10_000),
        _mutated(mocap_body=["a"]),
        _mutated(safety_events=[1]),
        _mutated(safety_events=[{"reason": {"nested": 1}}]),
        _mutated(collector_id=".."),
        _mutated(collector_id=None),
        _mutated(t=np.zeros(())),
        _mutated(action=np.zeros((5,), np.float32)),
    ],
)
def test_malformed_episode_fields_are_wire_errors(env: dict[str, object]) -> None:
    """Never a TypeError or AttributeError: the learner counts a WireError and drops the message."""
    with pytest.raises(WireError):
        Episode.from_envelope(unpack(pack(env)))


def test_episode_values_and_lengths_are_bounded() -> None:
    limits = EpisodeLimits(max_steps=5, max_mocap_samples=30)
    ok = make_episode(steps=5)
    Episode.from_envelope(unpack(pack(ok.to_envelope("h"))), limits)
    nearly_one = ok.to_envelope("h")
    nearly_one["action"] = np.full((5, 8), 1.0 + 1e-4, np.float32)  # float32 rounding of a clipped action
    Episode.from_envelope(nearly_one, limits)
    for field, value, match in [
        ("action", np.full((5, 8), 1e30, np.float32), "beyond"),
        ("action", np.full((5, 8), -1.01, np.float32), "beyond"),
        ("policy_input", np.full((6, 112), np.nan, np.float32), "non-finite"),
        ("observation", np.full((6, 12), np.inf, np.float32), "non-finite"),
        ("t", np.array([0.0, 1, 2, 3, np.inf, 5]), "finite"),
    ]:
        env = ok.to_envelope("h")
        env[field] = value
        with pytest.raises(WireError, match=match):
            Episode.from_envelope(env, limits)
    with pytest.raises(WireError, match="at most 5"):
        Episode.from_envelope(make_episode(steps=6).to_envelope("h"), limits)
    long_mocap = ok.to_envelope("h")
    long_mocap.update(mocap_t=np.zeros(31), mocap_pos=np.zeros((31, 3)), mocap_tracked=np.ones(31, bool))
    with pytest.raises(WireError, match="mocap samples"):
        Episode.from_envelope(long_mocap, limits)
    assert limits.max_message_bytes >= len(pack(ok.to_envelope("h")))
