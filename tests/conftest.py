"""Shared fixtures. Real benchmark data is read in place from ../shared/data (never copied)."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.support import shared_data

pytest_plugins = ["tests.support.db"]


@pytest.fixture
def corridor_dir() -> Path:
    return shared_data("corridor")


@pytest.fixture
def nordland_dir() -> Path:
    return shared_data("nordland")
