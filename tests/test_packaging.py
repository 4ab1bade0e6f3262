"""The wheel carries the data folders; the resolver finds them installed and in a checkout."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from minitaur_hil import __version__
from minitaur_hil.cli.main import app
from minitaur_hil.resources import data_dir, read_data_text

REPO = Path(__file__).resolve().parent.parent


def test_resolver_finds_source_tree_folders() -> None:
    drivers = data_dir("drivers")
    assert drivers.is_dir()
    assert any(entry.name.endswith(".dbc") for entry in drivers.iterdir())
    assert data_dir("calibration").is_dir()


def test_resolver_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="unknown data folder"):
        data_dir("secrets")
    with pytest.raises(FileNotFoundError, match="not in the shipped"):
        read_data_text("drivers", "no_such_file.dbc")


def test_version_flag() -> None:
    result = CliRunner().invoke(app, ["--version"])
    assert result.exit_code == 0
    assert __version__ in result.output


def test_wheel_contents(tmp_path: Path) -> None:
    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--outdir", str(tmp_path), str(REPO)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("minitaur_hil-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "minitaur_hil/cli/main.py" in names
    assert "minitaur_hil/py.typed" in names
    assert any(n.startswith("minitaur_hil/_data/drivers/") and n.endswith(".dbc") for n in names)
    assert any(n.startswith("minitaur_hil/_data/calibration/") for n in names)
    junk = [n for n in names if n.endswith((".pyc", ".env", ".log", ".mcap")) or "__pycache__" in n]
    assert junk == []
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "minitaur-hil = minitaur_hil.cli.main:main" in zipfile.ZipFile(wheel).read(entry_points).decode()
