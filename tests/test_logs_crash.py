"""A recorder killed with SIGKILL keeps all but at most the last second, and `log recover` restores it."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from mcap.reader import make_reader
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.logs import channels
from minitaur_hil.logs.reader import read_episode
from minitaur_hil.logs.recorder import EpisodeRecorder
from minitaur_hil.logs.recover import recover_file

# The child: a recorder at the control loop's rates (50 Hz steps, 16 CAN frames per step, like a 200 Hz bus
# cycle with 8 motors), logging with t_ns = now. It prints "ready" once the first flush is due, then runs
# until it is killed.
CHILD = r"""
import sys, time
from minitaur_hil.logs.recorder import EpisodeRecorder
rec = EpisodeRecorder(sys.argv[1], {"mit_motor.dbc": b"VERSION \"crash\"", "config.toml": b"rate_hz = 50\n"},
                      {"config_hash": "crash-test"})
rec.start_episode(7)
step = 0
announced = False
start = time.monotonic()
while True:
    t = time.time_ns()
    rec.log("/observation", t, {"episode": 7, "step": step, "obs": [step * 1e-3] * 12})
    rec.log("/action", t, {"episode": 7, "step": step, "action": [0.1] * 8})
    for motor in range(16):
        rec.log_can(t, 0x08 + (motor % 8), bytes([step & 0xFF, motor, 0, 0, 0, 0, 0, 0]), is_rx=motor >= 8)
    step += 1
    if not announced and time.monotonic() - start > 0.6:
        print("ready", flush=True)
        announced = True
    time.sleep(0.02)
"""


def _run_and_kill(tmp_path: Path, run_for_s: float) -> tuple[Path, int]:
    episodes = tmp_path / "episodes"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    child = subprocess.Popen(
        [sys.executable, str(script), str(episodes)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    try:
        assert child.stdout is not None
        line = child.stdout.readline()
        assert line.strip() == b"ready", child.stderr.read() if child.stderr else line
        time.sleep(run_for_s)
        killed_at = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
    assert child.returncode == -signal.SIGKILL
    return episodes, killed_at


def test_sigkill_loses_at_most_the_last_second_and_log_recover_restores_it(tmp_path: Path) -> None:
    episodes, killed_at = _run_and_kill(
        tmp_path, run_for_s=2.35
    )  # just before a flush is due: the worst case
    parts = sorted(episodes.glob("*.mcap.part"))
    assert [p.name for p in parts] == ["000007.mcap.part"]
    assert not list(episodes.glob("*.mcap"))  # never renamed: it was not finished

    # The damaged file as it is: the salvage scan sees every complete chunk.
    salvaged = read_episode(parts[0])
    assert not salvaged.complete
    steps = [m["step"] for m in salvaged.topic(channels.OBSERVATION)]
    assert steps == list(range(len(steps)))  # a prefix, no gaps
    last_ns = max(last for _, last in salvaged.time_range.values())
    print(f"kill -9: last {(killed_at - last_ns) / 1e9:.3f} s lost, {len(steps)} steps kept")
    assert killed_at - last_ns <= 1_000_000_000, f"lost {(killed_at - last_ns) / 1e9:.3f} s"
    assert salvaged.counts[channels.CAN] >= 16 * len(steps) - 16  # CAN frames of every step but the last

    # `log recover` on the run folder: a valid indexed file under the final name, the original kept.
    # --force: the .part was written to a moment ago (the kill), which normally means a live recorder.
    result = CliRunner().invoke(app, ["log", "recover", str(tmp_path), "--force"])
    assert result.exit_code == 0, result.output
    recovered = episodes / "000007.mcap"
    assert recovered.is_file()
    assert (episodes / "damaged" / "000007.mcap.part").is_file()
    with recovered.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.chunk_indexes, "the recovered file has chunk indexes"
    restored = read_episode(recovered)
    assert restored.complete and restored.finished
    assert restored.counts == salvaged.counts
    assert restored.topic(channels.OBSERVATION) == salvaged.topic(channels.OBSERVATION)
    assert restored.attachments == {"mit_motor.dbc": b'VERSION "crash"', "config.toml": b"rate_hz = 50\n"}
    assert restored.metadata["run"] == {"config_hash": "crash-test"}
    assert [span.index for span in restored.episodes] == [7]
    assert restored.episodes[0].end_ns is None  # the end marker never made it: the reader says so


def test_recovery_of_any_truncation_is_a_prefix_of_the_finished_file(tmp_path: Path) -> None:
    rec = EpisodeRecorder(tmp_path, {"a.toml": b"x = 1\n"}, chunk_size=4096, fsync=False)
    rec.start_episode(0, t_ns=1_000)
    for step in range(600):
        rec.log(channels.OBSERVATION, 2_000 + step, {"episode": 0, "step": step, "obs": [float(step)] * 12})
    rec.end_episode({"terminated": False, "truncated": True}, t_ns=10_000)
    rec.close()
    finished = tmp_path / "000000.mcap"
    full = read_episode(finished).topic(channels.OBSERVATION)
    data = finished.read_bytes()
    for i, cut in enumerate(range(40, len(data), max(1, len(data) // 37))):
        damaged = tmp_path / f"cut{i}.mcap.part"
        damaged.write_bytes(data[:cut])
        report = recover_file(damaged)
        if report.output is None:  # cut inside the header: nothing to salvage, nothing written
            assert cut < 64
            continue
        got = read_episode(report.output).topic(channels.OBSERVATION)
        assert got == full[: len(got)]
        assert read_episode(report.output).attachments == {"a.toml": b"x = 1\n"}


def test_recorder_salvages_leftover_part_files_when_it_starts(tmp_path: Path) -> None:
    rec = EpisodeRecorder(tmp_path, fsync=False)
    rec.start_episode(0, t_ns=1)
    rec.log(channels.SAFETY, 2, {"level": "trip", "reason": "roll_limit"})
    rec.end_episode({"terminated": True}, t_ns=3)
    rec.close()
    # A crash before the summary was written: the file loses its tail and keeps its .part name.
    finished = tmp_path / "000000.mcap"
    data = finished.read_bytes()
    finished.unlink()
    (tmp_path / "000000.mcap.part").write_bytes(data[: len(data) * 3 // 4])

    fresh = EpisodeRecorder(tmp_path, fsync=False)
    assert fresh.recovered == [finished]
    assert (tmp_path / "damaged" / "000000.mcap.part").is_file()  # the original is kept, out of the way
    assert read_episode(finished).topic(channels.SAFETY) == [
        {"timestamp": {"sec": 0, "nsec": 2}, "level": "trip", "reason": "roll_limit"}
    ]
    fresh.start_episode(0, t_ns=5)  # the same index again: a new name, the salvaged record is not touched
    fresh.end_episode({}, t_ns=6)
    fresh.close()
    assert (tmp_path / "000000-1.mcap").is_file()
    assert read_episode(finished).counts == {channels.EPISODE: 2, channels.SAFETY: 1}
