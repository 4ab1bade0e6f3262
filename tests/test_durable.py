"""The one atomic-write helper, through both names it is imported by (minitaur_hil.durable and rl._durable)."""

from __future__ import annotations

import os
from pathlib import Path
from types import ModuleType

import pytest

from minitaur_hil import durable
from minitaur_hil.rl import _durable as rl_durable


@pytest.fixture(params=[durable, rl_durable], ids=["durable", "rl._durable"])
def module(request: pytest.FixtureRequest) -> ModuleType:
    return request.param  # type: ignore[no-any-return]


def test_the_new_contents_replace_the_file_and_nothing_is_left_over(
    tmp_path: Path, module: ModuleType
) -> None:
    target = tmp_path / "state.json"
    target.write_bytes(b"old")
    with module.atomic_open(target) as fh:
        fh.write(b"new")
        assert target.read_bytes() == b"old"  # not yet: only once the block ends
    assert target.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_a_failed_write_leaves_the_file_as_it_was(tmp_path: Path, module: ModuleType) -> None:
    target = tmp_path / "state.json"
    target.write_bytes(b"old")
    with pytest.raises(OSError, match="disk full"), module.atomic_open(target) as fh:
        fh.write(b"half")
        raise OSError("disk full")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_the_file_gets_ordinary_permissions(tmp_path: Path, module: ModuleType) -> None:
    umask = os.umask(0o022)
    try:
        with module.atomic_open(tmp_path / "a.npz") as fh:
            fh.write(b"x")
    finally:
        os.umask(umask)
    assert (tmp_path / "a.npz").stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600


def test_the_temporary_name_matches_the_stores_start_up_sweeps(tmp_path: Path, module: ModuleType) -> None:
    with module.atomic_open(tmp_path / "0000000009.msgpack"):
        (tmp,) = (p for p in tmp_path.iterdir() if p.name != "0000000009.msgpack")
        assert tmp in tmp_path.glob("*.tmp") and tmp in tmp_path.glob(".tmp-*")
        assert tmp not in tmp_path.glob("*.msgpack")


def test_write_and_copy_with_a_mode(tmp_path: Path) -> None:
    assert durable.write_atomic(tmp_path / "a.toml", "é = 1\n").read_text(encoding="utf-8") == "é = 1\n"
    copied = durable.copy_atomic(tmp_path / "a.toml", tmp_path / "b.key", mode=0o640)
    assert copied.read_bytes() == (tmp_path / "a.toml").read_bytes()
    assert copied.stat().st_mode & 0o777 == 0o640
