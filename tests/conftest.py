"""Shared fixtures. Real benchmark data is read in place from ../shared/data (never copied)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.support import shared_data

pytest_plugins = ["tests.support.db"]

# A key check waits 3 s for the database in production (Settings.key_check_timeout_s), then answers
# UNAVAILABLE. On a loaded 2-core CI machine an ordinary check can take longer than that, so the servers the
# tests start (in process and `vprloc serve` subprocesses, which inherit this) wait longer; the tests of the
# timeout itself (tests/security/test_hostile_db.py) set their own short one.
os.environ.setdefault("VPRLOC_KEY_CHECK_TIMEOUT_S", "60")


@pytest.fixture
def corridor_dir() -> Path:
    return shared_data("corridor")


@pytest.fixture
def nordland_dir() -> Path:
    return shared_data("nordland")
