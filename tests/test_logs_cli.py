"""`minitaur-hil log info | recover | export` through the real app."""

import json
import os
import time
from pathlib import Path

import can
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.logs import channels
from minitaur_hil.logs.reader import read_episode
from minitaur_hil.logs.recorder import EpisodeRecorder
from tests.helpers import run_until_the_reader_leaves

runner = CliRunner()


def _run(tmp_path: Path, episodes: int = 2) -> Path:
    run = tmp_path / "run"
    with EpisodeRecorder(
        run / "episodes", {"config.toml": b"[run]\n"}, {"config_hash": "h"}, fsync=False
    ) as rec:
        for index in range(episodes):
            t0 = 1_700_000_000_000_000_000 + index * 10**9
            rec.start_episode(index, t_ns=t0)
            for k in range(10):
                t = t0 + (k + 1) * 20_000_000
                rec.log(channels.OBSERVATION, t, {"episode": index, "step": k, "obs": [0.0] * 12})
                rec.log_can(t, 0x008, bytes([k, 1, 2, 3, 4, 5, 6, 7]), is_rx=False)
            if index == 1:
                rec.log(
                    channels.SAFETY, t0 + 210_000_000, {"level": "trip", "reason": "roll_limit", "value": 0.7}
                )
            rec.end_episode(
                {"end_reason": "roll_limit" if index == 1 else "time_limit"}, t_ns=t0 + 220_000_000
            )
    return run


def test_info_on_a_run_lists_files_episodes_drops_and_trips(tmp_path: Path) -> None:
    run = _run(tmp_path)
    result = runner.invoke(app, ["log", "info", str(run), "--json"])
    assert result.exit_code == 0, result.output
    facts = json.loads(result.output)
    assert [f["file"] for f in facts] == ["000000.mcap", "000001.mcap"]
    assert [f["episodes"] for f in facts] == [[0], [1]]
    assert [f["trips"] for f in facts] == [[], ["roll_limit"]]
    assert [f["drops"] for f in facts] == [0, 0]
    assert facts[0]["messages"] == 10 + 10 + 2
    assert abs(facts[0]["duration_s"] - 0.22) < 1e-9


def test_info_on_a_file_shows_channels_counts_and_safety_events(tmp_path: Path) -> None:
    run = _run(tmp_path)
    result = runner.invoke(
        app, ["log", "info", str(run / "episodes" / "000001.mcap")], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 0, result.output
    for text in ("/observation", "minitaur_hil.Observation", "/can", "roll_limit", "config.toml", "50.0"):
        assert text in result.output


def test_info_exits_1_on_a_cut_short_log_and_recover_fixes_it(tmp_path: Path) -> None:
    run = _run(tmp_path, episodes=1)
    finished = run / "episodes" / "000000.mcap"
    data = finished.read_bytes()
    finished.unlink()
    part = run / "episodes" / "000000.mcap.part"
    part.write_bytes(data[: len(data) - 200])  # the summary section is gone
    result = runner.invoke(app, ["log", "info", str(run), "--json"])
    assert result.exit_code == 1
    assert json.loads(result.output)[0]["status"].startswith("cut short")

    result = runner.invoke(app, ["log", "recover", str(run)])  # just written: it may be live, so skipped
    assert result.exit_code == 0, result.output
    assert part.exists() and not finished.exists()
    old = time.time() - 60
    os.utime(part, (old, old))
    result = runner.invoke(app, ["log", "recover", str(run)])
    assert result.exit_code == 0, result.output
    assert finished.is_file() and not part.exists()
    assert (run / "episodes" / "damaged" / "000000.mcap.part").is_file()
    assert read_episode(finished).counts[channels.OBSERVATION] == 10
    assert runner.invoke(app, ["log", "info", str(run)]).exit_code == 0


def test_recover_of_a_file_that_is_not_mcap_exits_1(tmp_path: Path) -> None:
    bogus = tmp_path / "x.mcap.part"
    bogus.write_bytes(b"not an mcap file at all")
    result = runner.invoke(app, ["log", "recover", str(bogus)])
    assert result.exit_code == 1
    assert not (tmp_path / "x.mcap").exists()


def test_export_writes_csv_and_a_candump_log_per_file(tmp_path: Path) -> None:
    run = _run(tmp_path)
    out = tmp_path / "out"
    result = runner.invoke(app, ["log", "export", str(run), "--out", str(out), "--interface", "vcan0"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (out / "000001").iterdir()) == [
        "can.csv",
        "can.log",
        "episode.csv",
        "observation.csv",
        "safety.csv",
    ]
    frames = list(can.LogReader(out / "000000" / "can.log"))
    assert [bytes(f.data)[0] for f in frames] == list(range(10))
    assert all(f.channel == "vcan0" and not f.is_rx for f in frames)


def test_bad_paths_exit_2_and_help_states_units(tmp_path: Path) -> None:
    assert runner.invoke(app, ["log", "info", str(tmp_path / "missing")]).exit_code == 2
    assert runner.invoke(app, ["log", "recover", str(tmp_path / "missing")]).exit_code == 2
    help_text = runner.invoke(app, ["log", "recover", "--help"], env={"COLUMNS": "200"}).output
    assert "second" in help_text and ".mcap.part" in help_text


def test_export_of_a_corrupt_file_fails_naming_it_and_exports_the_others(tmp_path: Path) -> None:
    """Issue 14.13: a corrupt MCAP used to export as "0 csv files" with exit 0."""
    run = _run(tmp_path)
    bogus = run / "episodes" / "000001.mcap"
    bogus.write_bytes(os.urandom(3000))
    out = tmp_path / "out"
    result = runner.invoke(app, ["log", "export", str(run), "--out", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 2, result.output
    assert "000001.mcap: no message in it could be read" in result.output and "unreadable" in result.output
    assert (out / "000000" / "observation.csv").is_file()  # the good file is still exported
    assert not (out / "000001").exists()  # nothing written for the corrupt one
    assert runner.invoke(app, ["log", "export", str(bogus), "--out", str(out)]).exit_code == 2


def test_export_of_a_damaged_file_salvages_what_it_can_and_says_so(tmp_path: Path) -> None:
    path = tmp_path / "episodes"
    with EpisodeRecorder(path, {}, {}, fsync=False, chunk_size=256) as rec:  # many small chunks
        rec.start_episode(0, t_ns=1_000)
        for k in range(40):
            rec.log(channels.OBSERVATION, 1_000 + k, {"episode": 0, "step": k, "obs": [float(k)] * 12})
        rec.end_episode({"end_reason": "time_limit"}, t_ns=2_000)
    log_file = path / "000000.mcap"
    data = log_file.read_bytes()
    # Cut in the middle of the messages: half way to the summary section, which the footer locates (the
    # summary repeats every channel's schema, so a fraction of the whole file may fall past the messages).
    footer = data[-8 - 29 : -8]  # opcode, length, summary_start, summary_offset_start, crc; then the magic
    assert footer[0] == 0x02
    summary_start = int.from_bytes(footer[9:17], "little")
    log_file.write_bytes(data[: summary_start // 2])
    out = tmp_path / "out"
    result = runner.invoke(app, ["log", "export", str(log_file), "--out", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 1, result.output
    assert "000000.mcap is damaged" in result.output and "partly exported" in result.output
    rows = (out / "000000" / "observation.csv").read_text().splitlines()
    assert 1 < len(rows) < 41  # a header and some, not all, of the 40 observations


def test_info_into_a_pipe_closed_early_exits_0_quietly(tmp_path: Path) -> None:
    """Issue 25.11b: `log info RUN | head -1` exited 1: a reader that has seen enough is not an error."""
    run = _run(tmp_path, episodes=100)  # more than 8 KiB of output in either form
    for args in (["log", "info", str(run)], ["log", "info", str(run), "--json"]):
        code, line, stderr = run_until_the_reader_leaves(args)
        assert line.strip(), args
        assert (code, stderr) == (0, ""), args
