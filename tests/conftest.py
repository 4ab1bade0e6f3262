"""Shared test fixtures. Area-specific fixtures live in the test modules that use them."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
#: Real captured data, kept in the repository with its licence (tests/fixtures/README.md).
FIXTURES = Path(__file__).resolve().parent / "fixtures"


@pytest.fixture(scope="session")
def fixtures_dir() -> Path:
    """The real captured data in tests/fixtures."""
    return FIXTURES


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("MINITAUR_HW") == "1":
        return
    skip_hw = pytest.mark.skip(reason="needs the real robot; set MINITAUR_HW=1 on the bench")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip_hw)
