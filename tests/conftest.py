"""Shared test fixtures: those of several modules live here, area-specific ones in the module that uses them;
shared plain helpers are in tests/helpers.py."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import loopback_bench

REPO_ROOT = Path(__file__).resolve().parent.parent
#: Real captured data, kept in the repository with its licence (tests/fixtures/README.md).
FIXTURES = Path(__file__).resolve().parent / "fixtures"


def _open_buses() -> set[str]:
    from can.interfaces import virtual

    from minitaur_hil.can.inproc import open_channels

    with virtual.channels_lock:
        channels = {f"virtual:{name}" for name in virtual.channels}
    return channels | {f"inproc:{name}" for name in open_channels()}


@pytest.fixture(autouse=True)
def _no_leaked_buses() -> Iterator[None]:
    """Every virtual and inproc bus a test opens is shut down by its end (python-can's own suite checks the
    same). Buses already open when the test began belong to a wider-scoped fixture and are not counted."""
    before = _open_buses()
    yield
    leaked = _open_buses() - before
    assert not leaked, f"buses left open: {sorted(leaked)}"


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    """The real captured data in tests/fixtures."""
    return FIXTURES


@pytest.fixture(scope="session")
def policy_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An exported policy of an untrained 16x16 actor (seed 0): the right shapes, no particular skill."""
    pytest.importorskip("torch")
    from minitaur_hil.rl.config import SACConfig
    from minitaur_hil.rl.export import export_policy
    from minitaur_hil.rl.sac import SACAgent

    agent = SACAgent(112, 8, SACConfig(hidden_sizes=(16, 16)), seed=0)
    return export_policy(
        agent, tmp_path_factory.mktemp("policy") / "policy.npz", {"dim": 112}, {"dim": 8}, "test"
    )


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[Path]:
    """:func:`loopback_bench` as a fixture."""
    with loopback_bench(tmp_path) as robot:
        yield robot


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("MINITAUR_HW") == "1":
        return
    skip_hw = pytest.mark.skip(reason="needs the real robot; set MINITAUR_HW=1 on the bench")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip_hw)
