"""EpisodeRecorder: files, attachments, rotation, drops counted instead of blocking, per-episode arrays."""

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from minitaur_hil.logs import channels, recorder
from minitaur_hil.logs.episodes import episodes_in_file, iter_episode_arrays
from minitaur_hil.logs.queue_front import DROP_CLOSED
from minitaur_hil.logs.reader import read_episode
from minitaur_hil.logs.recorder import EpisodeRecorder

ATTACHMENTS = {
    "mit_motor.dbc": b'VERSION "t"\n',
    "calibration.toml": b"version = 1\n",
    "config.toml": b"[run]\n",
}


def _log_episode(rec: EpisodeRecorder, index: int, steps: int, t0: int, *, reward: bool = True) -> None:
    rec.start_episode(index, t_ns=t0)
    for k in range(steps + 1):
        t = t0 + 1 + k * 20_000_000
        rec.log(
            channels.OBSERVATION,
            t,
            {
                "episode": index,
                "step": k,
                "obs": np.full(12, index + k / 100, dtype=np.float32),
                "policy_input": np.full(112, k, dtype=np.float32),
            },
        )
        if k < steps:
            rec.log(channels.ACTION, t, {"episode": index, "step": k, "action": np.full(8, k / steps)})
            if reward:
                rec.log(channels.REWARD, t, {"episode": index, "step": k, "reward": float(k)})
        rec.log(channels.MOCAP, t, {"pos": [k * 0.01, 0.0, 0.2], "quat": [0, 0, 0, 1], "tracked": True})
    rec.end_episode(
        {"terminated": index % 2 == 0, "truncated": index % 2 == 1, "end_reason": "test"},
        t_ns=t0 + 1 + steps * 20_000_000 + 1,
    )


def test_one_file_per_episode_with_attachments_metadata_and_final_names(tmp_path: Path) -> None:
    completed: list[Path] = []
    with EpisodeRecorder(
        tmp_path, ATTACHMENTS, {"config_hash": "abc123"}, fsync=False, on_file_complete=completed.append
    ) as rec:
        for index in range(3):
            _log_episode(rec, index, steps=5, t0=10**18 + index * 10**9)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["000000.mcap", "000001.mcap", "000002.mcap"]  # no .part left
    assert completed == [tmp_path / n for n in names]
    for index, name in enumerate(names):
        with (tmp_path / name).open("rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            assert summary is not None and summary.chunk_indexes
            assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
            assert {a.name: a.data for a in reader.iter_attachments()} == ATTACHMENTS
            metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metadata["run"] == {"config_hash": "abc123"}
        assert metadata[f"episode/{index:06d}"]["end_reason"] == "test"
        assert metadata["recorder"]["drops"] == "0"
        log = read_episode(tmp_path / name)
        assert [s.index for s in log.episodes] == [index]
        assert log.counts[channels.OBSERVATION] == 6 and log.counts[channels.ACTION] == 5


def test_n_episodes_per_file_and_messages_between_episodes_are_kept(tmp_path: Path) -> None:
    with EpisodeRecorder(tmp_path, episodes_per_file=2, fsync=False) as rec:
        _log_episode(rec, 0, steps=3, t0=1_000_000_000)
        rec.log(channels.SAFETY, 1_500_000_000, {"level": "info", "reason": "operator_reset"})
        _log_episode(rec, 1, steps=3, t0=2_000_000_000)
        _log_episode(rec, 2, steps=3, t0=3_000_000_000)
        rec.log(channels.SAFETY, 4_000_000_000, {"level": "info", "reason": "after_last"})
    # Episode 2's file was not full: it stayed open and took the later message; close() finished it.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000000.mcap", "000002.mcap"]
    first = read_episode(tmp_path / "000000.mcap")
    assert [s.index for s in first.episodes] == [0, 1]
    assert [m["reason"] for m in first.topic(channels.SAFETY)] == ["operator_reset"]
    last = read_episode(tmp_path / "000002.mcap")
    assert [s.index for s in last.episodes] == [2]
    assert [m["reason"] for m in last.topic(channels.SAFETY)] == ["after_last"]
    # Per-episode arrays from a two-episode file come apart by episode.
    arrays = episodes_in_file(tmp_path / "000000.mcap")
    assert [a.index for a in arrays] == [0, 1]
    assert all(a.observation.shape == (4, 12) and a.action.shape == (3, 8) for a in arrays)


def test_steps_handed_over_after_end_episode_still_land_in_their_episode(tmp_path: Path) -> None:
    # The loop's sink thread may deliver the last step after the collector called end_episode.
    with EpisodeRecorder(tmp_path, fsync=False) as rec:
        rec.start_episode(0, t_ns=1)
        for k in range(3):
            rec.log(channels.OBSERVATION, 10 + k, {"episode": 0, "step": k, "obs": [float(k)] * 12})
            rec.log(channels.ACTION, 10 + k, {"episode": 0, "step": k, "action": [0.5] * 8})
            rec.log(channels.REWARD, 10 + k, {"episode": 0, "step": k, "reward": 1.0})
        rec.end_episode({"terminated": True, "reason": "fall"}, t_ns=20)
        rec.log(channels.OBSERVATION, 13, {"episode": 0, "step": 3, "obs": [3.0] * 12})  # s_T, late
        rec.log(channels.SAFETY, 21, {"episode": 0, "level": "info", "reason": "safe_stop_confirmed"})
        assert rec.flush()
        assert (tmp_path / "000000.mcap.part").is_file()  # still open, lingering for late messages
        rec.start_episode(1, t_ns=30)  # the next episode finishes it
        assert rec.flush()
        assert (tmp_path / "000000.mcap").is_file()
        rec.end_episode({}, t_ns=40)
    (episode,) = episodes_in_file(tmp_path / "000000.mcap")
    assert episode.complete and episode.steps == 3 and episode.observation.shape == (4, 12)
    assert episode.terminated and not episode.truncated
    assert [e["reason"] for e in episode.safety_events] == ["safe_stop_confirmed"]


def test_messages_after_the_last_one_episode_file_go_to_a_post_file(tmp_path: Path) -> None:
    with EpisodeRecorder(tmp_path, fsync=False, finish_linger_s=0) as rec:
        _log_episode(rec, 4, steps=2, t0=1_000)
        rec.log(channels.SAFETY, 10**9, {"level": "trip", "reason": "safe_stop_confirmed"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000004-post.mcap", "000004.mcap"]
    post = read_episode(tmp_path / "000004-post.mcap")
    assert [m["reason"] for m in post.topic(channels.SAFETY)] == ["safe_stop_confirmed"]
    assert post.episodes == []


def test_a_stalled_writer_never_blocks_the_caller_and_drops_are_counted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    entered, release = threading.Event(), threading.Event()
    real_encode = recorder.encode_message

    def stalled_encode(message: dict[str, Any], t_ns: int) -> bytes:
        if message.get("stall"):
            entered.set()
            release.wait(30)  # the disk is stuck: the writer thread sits here
        return real_encode(message, t_ns)

    monkeypatch.setattr(recorder, "encode_message", stalled_encode)
    rec = EpisodeRecorder(tmp_path, max_queue=50, fsync=False)
    rec.start_episode(0, t_ns=1)
    rec.log(channels.TIMING, 2, {"stall": 1})
    assert entered.wait(30)
    accepted = [rec.log(channels.TIMING, 3 + i, {"step": i}) for i in range(50)]
    refused = [rec.log(channels.TIMING, 100 + i, {"step": 50 + i}) for i in range(30)]
    refused += [rec.log_can(200 + i, 0x10, b"\x00") for i in range(7)]
    assert all(accepted) and not any(refused)  # every call returned while the writer was stuck
    assert rec.drops == 37
    assert rec.drops_by_channel == {channels.TIMING: 30, channels.CAN: 7}
    release.set()
    rec.end_episode({"end_reason": "done"}, t_ns=10**9)
    rec.close()
    assert not rec.log(channels.TIMING, 5, {})  # after close: refused and counted, never raised
    assert rec.drops_by_channel[DROP_CLOSED] == 1
    log = read_episode(tmp_path / "000000.mcap")
    assert log.counts[channels.TIMING] == 51
    assert log.recorder_drops == 37
    assert log.episodes[0].summary["recorder_drops"] == 37


def test_an_existing_log_is_never_overwritten(tmp_path: Path) -> None:
    for _ in range(2):
        with EpisodeRecorder(tmp_path, fsync=False) as rec:
            _log_episode(rec, 0, steps=2, t0=5)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000000-1.mcap", "000000.mcap"]


def test_per_episode_arrays_hold_what_learning_needs(tmp_path: Path) -> None:
    from minitaur_hil.rl.replay import ReplayBuffer

    episodes_dir = tmp_path / "run" / "episodes"
    with EpisodeRecorder(episodes_dir, fsync=False) as rec:
        for index in range(4):
            _log_episode(rec, index, steps=6, t0=10**18 + index * 10**9)
    arrays = list(iter_episode_arrays(tmp_path / "run"))
    assert [a.index for a in arrays] == [0, 1, 2, 3]
    first = arrays[1]
    assert first.complete and first.steps == 6
    np.testing.assert_array_equal(
        first.observation[:, 0], np.float32(1) + np.arange(7, dtype=np.float32) / 100
    )
    np.testing.assert_array_equal(first.action[:, 0], (np.arange(6) / 6).astype(np.float32))
    np.testing.assert_array_equal(first.reward, np.arange(6, dtype=np.float32))
    assert first.policy_input is not None and first.policy_input.shape == (7, 112)
    assert (first.terminated, first.truncated) == (False, True)
    assert (arrays[0].terminated, arrays[0].truncated) == (True, False)
    assert first.t_ns[1] - first.t_ns[0] == 20_000_000
    assert first.mocap_pos.shape == (7, 3) and first.mocap_tracked.all()

    replay = ReplayBuffer(1000, obs_dim=112, act_dim=8)  # what the log holds is enough to learn from
    for a in arrays:
        if a.reward is not None and a.steps:
            replay.add_episode(**a.transitions())
    assert len(replay) == 24


def test_a_gap_from_a_dropped_message_keeps_only_the_complete_prefix(tmp_path: Path) -> None:
    with EpisodeRecorder(tmp_path, fsync=False) as rec:
        rec.start_episode(0, t_ns=1)
        for k in range(6):
            rec.log(channels.OBSERVATION, 10 + k, {"episode": 0, "step": k, "obs": [float(k)] * 12})
            if k < 5 and k != 3:  # the action of step 3 was dropped
                rec.log(channels.ACTION, 10 + k, {"episode": 0, "step": k, "action": [0.0] * 8})
                rec.log(channels.REWARD, 10 + k, {"episode": 0, "step": k, "reward": 1.0})
        rec.end_episode({"terminated": True}, t_ns=100)
    (episode,) = episodes_in_file(tmp_path / "000000.mcap")
    assert episode.steps == 3 and episode.observation.shape == (4, 12)
    assert not episode.complete
    assert (episode.terminated, episode.truncated) == (False, True)  # cut: bootstrap, never a terminal


def test_a_write_error_is_counted_and_the_next_episode_is_still_recorded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from minitaur_hil.logs import mcap_file

    real_add = mcap_file.LogFileWriter.add
    failures = {"left": 1}

    def failing_add(self: mcap_file.LogFileWriter, topic: str, t_ns: int, data: bytes) -> None:
        if topic == channels.TIMING and failures["left"]:
            failures["left"] -= 1
            raise OSError(28, "No space left on device")
        real_add(self, topic, t_ns, data)

    monkeypatch.setattr(mcap_file.LogFileWriter, "add", failing_add)
    with EpisodeRecorder(tmp_path, fsync=False) as rec:
        _log_episode(rec, 0, steps=2, t0=10)
        rec.start_episode(1, t_ns=10**9)
        rec.log(channels.TIMING, 10**9 + 1, {"step": 0})  # this write fails
        rec.log(channels.TIMING, 10**9 + 2, {"step": 1})
        rec.end_episode({}, t_ns=10**9 + 3)
        _log_episode(rec, 2, steps=2, t0=2 * 10**9)
    assert rec.stats.error is not None and "No space left" in rec.stats.error
    assert rec.drops_by_channel == {recorder.DROP_WRITER_ERROR: 1}
    assert read_episode(tmp_path / "000001.mcap").counts[channels.TIMING] == 1
    assert [a.index for a in iter_episode_arrays(tmp_path)] == [0, 1, 2]


@pytest.mark.parametrize("bad", [{"episodes_per_file": 0}, {"max_queue": 0}, {"flush_interval_s": 2.0}])
def test_settings_out_of_range_are_refused(tmp_path: Path, bad: dict[str, Any]) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        EpisodeRecorder(tmp_path, **bad)
