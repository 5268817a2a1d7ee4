"""Shared fixtures. Real benchmark data is read in place from ../shared/data (never copied)."""
from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["tests.db_fixtures"]

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(__import__("os").environ.get("VPRLOC_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared_data(*parts: str) -> Path:
    """Path under ../shared/data, or skip the test with a clear reason when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not available: {path} is missing (tests read ../shared/data in place)")
    return path


@pytest.fixture
def corridor_dir() -> Path:
    return shared_data("corridor")


@pytest.fixture
def nordland_dir() -> Path:
    return shared_data("nordland")
