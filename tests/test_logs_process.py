"""ProcessEpisodeRecorder: the same logs from a writer process; kill -9 of either side loses at most the tail."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from minitaur_hil.logs import channels
from minitaur_hil.logs.episodes import iter_episode_arrays
from minitaur_hil.logs.process_recorder import DROP_WRITER_GONE, ProcessEpisodeRecorder
from minitaur_hil.logs.reader import read_episode
from minitaur_hil.logs.recover import recover_file
from minitaur_hil.msgpack_arrays import ArrayCodecError, packb, unpacker
from tests.helpers import wait_until


def test_numpy_arrays_cross_the_pipe_as_raw_little_endian_bytes() -> None:
    values = {
        "f4": np.arange(12, dtype=np.float32),
        "f8_big_endian": np.arange(3, dtype=">f8"),
        "i8_2d": np.arange(6, dtype=np.int64).reshape(2, 3),
        "bool": np.array([True, False]),
        "nan": np.array([np.nan]),
        "scalar": np.float32(0.5),
    }
    stream = unpacker(max_buffer_bytes=1 << 20)
    stream.feed(packb(["m", "/x", 1, values]))
    (item,) = list(stream)
    got = item[3]
    for key in ("f4", "i8_2d", "bool"):
        np.testing.assert_array_equal(got[key], values[key])
        assert got[key].dtype == values[key].dtype
    np.testing.assert_array_equal(got["f8_big_endian"], [0.0, 1.0, 2.0])
    assert np.isnan(got["nan"][0]) and got["scalar"] == 0.5


def test_a_forged_array_header_is_refused() -> None:
    import msgpack

    stream = unpacker(max_buffer_bytes=1 << 20)
    # says 3 values, has 1
    stream.feed(msgpack.packb({"__nd__": True, "dtype": "<f8", "shape": [3], "data": bytes(8)}))
    with pytest.raises(ArrayCodecError, match="needs 24 bytes"):
        list(stream)
    stream = unpacker(max_buffer_bytes=1 << 20)
    # object arrays: never
    stream.feed(msgpack.packb({"__nd__": True, "dtype": "|O", "shape": [1], "data": bytes(8)}))
    with pytest.raises(ArrayCodecError, match="not allowed"):
        list(stream)


def test_an_array_of_a_dtype_outside_the_allow_list_is_a_clear_error() -> None:
    with pytest.raises(ArrayCodecError, match="'<U1' is not allowed"):
        packb(["m", "/x", 1, {"names": np.array(["a", "b"])}])


def test_the_process_recorder_writes_the_same_episode_files(tmp_path: Path) -> None:
    completed: list[Path] = []
    with ProcessEpisodeRecorder(
        tmp_path,
        {"mit_motor.dbc": b"VERSION"},
        {"config_hash": "p"},
        fsync=False,
        on_file_complete=completed.append,
    ) as rec:
        for index in range(2):
            t0 = 10**18 + index * 10**9
            rec.start_episode(index, t_ns=t0)
            for k in range(5):
                rec.log(
                    channels.OBSERVATION,
                    t0 + k + 1,
                    {"episode": index, "step": k, "obs": np.full(12, k, np.float32)},
                )
                if k < 4:
                    rec.log(
                        channels.ACTION, t0 + k + 1, {"episode": index, "step": k, "action": np.full(8, 0.25)}
                    )
                    rec.log(channels.REWARD, t0 + k + 1, {"episode": index, "step": k, "reward": float(k)})
                rec.log_can(t0 + k + 1, 0x08, bytes([k] * 8), is_rx=False)
            rec.end_episode({"terminated": True}, t_ns=t0 + 100)
        assert rec.flush()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000000.mcap", "000001.mcap"]
    assert completed == [tmp_path / "000000.mcap", tmp_path / "000001.mcap"]
    assert rec.stats.written == 2 * (5 + 4 + 4 + 5)
    log = read_episode(tmp_path / "000001.mcap")
    assert log.finished and log.attachments == {"mit_motor.dbc": b"VERSION"}
    assert log.metadata["run"] == {"config_hash": "p"}
    assert [f["hex"] for f in log.topic(channels.CAN)] == [bytes([k] * 8).hex() for k in range(5)]
    episodes = list(iter_episode_arrays(tmp_path))
    assert [e.complete for e in episodes] == [True, True]
    np.testing.assert_array_equal(episodes[0].observation[:, 0], np.arange(5, dtype=np.float32))


CALLER = r"""
import sys, time
from minitaur_hil.logs.process_recorder import ProcessEpisodeRecorder
rec = ProcessEpisodeRecorder(sys.argv[1], {"config.toml": b"x = 1\n"})
print("writer", rec.writer_pid, flush=True)
rec.start_episode(3)
step = 0
while True:
    t = time.time_ns()
    rec.log("/observation", t, {"episode": 3, "step": step, "obs": [0.0] * 12})
    for i in range(16):
        rec.log_can(t, 8 + i % 8, bytes(8))
    if step == 25:
        print("ready", flush=True)
    step += 1
    time.sleep(0.02)
"""


def test_kill_9_of_the_caller_leaves_a_finished_file_with_all_but_the_last_moment(tmp_path: Path) -> None:
    script = tmp_path / "caller.py"
    script.write_text(CALLER)
    episodes = tmp_path / "episodes"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    caller = subprocess.Popen([sys.executable, str(script), str(episodes)], stdout=subprocess.PIPE, env=env)
    assert caller.stdout is not None
    writer_pid = int(caller.stdout.readline().split()[1])
    assert caller.stdout.readline().strip() == b"ready"
    time.sleep(1.0)
    killed_at = time.time_ns()
    caller.send_signal(signal.SIGKILL)
    caller.wait(10)

    def writer_gone() -> bool:
        try:
            os.kill(writer_pid, 0)
        except ProcessLookupError:
            return True
        return False

    try:  # the writer process sees the pipe close, finishes the file and exits
        wait_until(writer_gone, 10, what="the writer process to exit after its caller died", interval_s=0.05)
    except AssertionError:
        os.kill(writer_pid, signal.SIGKILL)
        raise
    assert sorted(p.name for p in episodes.iterdir()) == ["000003.mcap"]  # finished, not .part
    log = read_episode(episodes / "000003.mcap")
    assert log.finished
    steps = [m["step"] for m in log.topic(channels.OBSERVATION)]
    assert steps == list(range(len(steps)))
    assert killed_at - log.time_range[channels.OBSERVATION][1] <= 100_000_000  # ~the last few ms only
    assert log.counts[channels.CAN] == 16 * len(steps)
    assert log.episodes[0].summary["end_reason"] == "recorder closed"  # ended by the writer, not the loop
    assert log.attachments == {"config.toml": b"x = 1\n"}


def test_kill_9_of_the_writer_process_is_reported_and_never_blocks_the_caller(tmp_path: Path) -> None:
    rec = ProcessEpisodeRecorder(tmp_path, fsync=True)
    rec.start_episode(0, t_ns=1)
    for k in range(50):
        rec.log(channels.TIMING, 10 + k, {"step": k})
    assert rec.flush()
    os.kill(rec.writer_pid, signal.SIGKILL)
    rec._proc.wait(10)
    accepted = [rec.log(channels.TIMING, 100 + k, {"step": 50 + k}) for k in range(200)]
    assert all(accepted)  # queued without waiting; the feeder finds the pipe broken
    assert not rec.flush(10)
    rec.end_episode({}, t_ns=10**9)
    rec.close()
    assert rec.stats.error is not None and "gone" in rec.stats.error
    assert rec.drops_by_channel.get(DROP_WRITER_GONE, 0) >= 199
    (part,) = tmp_path.glob("*.mcap.part")
    report = recover_file(part)
    assert report.output is not None
    assert read_episode(report.output).counts[channels.TIMING] == 50  # everything flushed before the kill


def test_open_recorder_picks_the_writer_and_a_bad_setting_fails_at_start(tmp_path: Path) -> None:
    from minitaur_hil.logs.recorder import EpisodeRecorder, open_recorder

    thread = open_recorder(tmp_path / "a", writer="thread", fsync=False)
    assert isinstance(thread, EpisodeRecorder)
    thread.close()
    process = open_recorder(tmp_path / "b", writer="process", fsync=False)
    assert isinstance(process, ProcessEpisodeRecorder)
    process.close()
    with pytest.raises(RuntimeError, match="did not start"):
        ProcessEpisodeRecorder(tmp_path / "c", flush_interval_s=5.0)  # refused by the writer process
    with pytest.raises(ValueError, match="writer"):
        open_recorder(tmp_path / "d", writer="fork")  # type: ignore[arg-type]
