"""``logs.recover.plan_recovery``: which files ``log recover`` salvages, and which it leaves alone."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.logs.recover import LIVE_WINDOW_S, keep_damaged, plan_recovery


def _episodes(tmp_path: Path) -> Path:
    folder = tmp_path / "run" / "episodes"
    folder.mkdir(parents=True)
    return folder


def test_a_folder_plans_its_parts_and_leaves_live_ones(tmp_path: Path) -> None:
    folder = _episodes(tmp_path)
    old, live = folder / "000000.mcap.part", folder / "000001.mcap.part"
    for p in (old, live, folder / "000002.mcap"):
        p.write_bytes(b"x")
    now = time.time()
    os.utime(old, (now - 60, now - 60))
    plan = plan_recovery(tmp_path / "run", now=now)
    assert plan.sources == [old] and plan.live == [live] and not plan.finished
    assert plan_recovery(folder, include_live=True, now=now).sources == [old, live]


def test_one_file_is_planned_as_given(tmp_path: Path) -> None:
    part = tmp_path / "a.mcap.part"
    part.write_bytes(b"not mcap")
    assert plan_recovery(part).sources == [part]


def test_a_missing_path_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        plan_recovery(tmp_path / "missing")


def test_keep_damaged_never_replaces_a_kept_original(tmp_path: Path) -> None:
    folder = _episodes(tmp_path)
    first = folder / "000000.mcap.part"
    first.write_bytes(b"one")
    kept = keep_damaged(first)
    again = folder / "000000.mcap.part"
    again.write_bytes(b"two")
    kept_again = keep_damaged(again)
    assert kept != kept_again and kept.read_bytes() == b"one" and kept_again.read_bytes() == b"two"


def test_the_cli_help_states_the_live_window() -> None:
    help_text = CliRunner().invoke(app, ["log", "recover", "--help"], env={"COLUMNS": "200"}).output
    assert f"last {LIVE_WINDOW_S:.0f} s" in help_text
