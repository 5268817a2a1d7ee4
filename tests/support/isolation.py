"""Where the tests put their state on the shared Redis and PostgreSQL, settable so that a suite never
touches a real deployment's data.

* ``VPRLOC_TEST_REDIS_URL``: the Redis database of the tests (default ``redis://127.0.0.1:6379/15``).
  Database 0, where a deployment keeps its sessions by default, is refused: set another one.
* ``VPRLOC_TEST_PREFIX``: the prefix of every PostgreSQL database and Redis key prefix a test makes
  (default ``vprloc_test``); each is that prefix plus a random suffix, dropped or deleted after the test.
"""
from __future__ import annotations

import os
import re
import secrets
from urllib.parse import urlsplit

REDIS_URL_ENV = "VPRLOC_TEST_REDIS_URL"
PREFIX_ENV = "VPRLOC_TEST_PREFIX"
DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/15"
DEFAULT_PREFIX = "vprloc_test"


def redis_db(url: str) -> int:
    """The database number of a ``redis://host:port/db`` URL (0 where it names none, as Redis does)."""
    path = urlsplit(url).path.strip("/")
    return int(path) if path else 0


def test_redis_url() -> str:
    """The Redis URL the tests use; never database 0 (a ValueError naming the setting)."""
    url = os.environ.get(REDIS_URL_ENV) or DEFAULT_REDIS_URL
    if redis_db(url) == 0:
        raise ValueError(f"{REDIS_URL_ENV}={url} is Redis database 0, where a deployment keeps its sessions: "
                         f"name another database, e.g. {DEFAULT_REDIS_URL}")
    return url


test_redis_url.__test__ = False  # type: ignore[attr-defined]  # not a test, whatever pytest's name rules say


def test_prefix() -> str:
    """The prefix of the tests' PostgreSQL database names (letters, digits and underscores only)."""
    prefix = os.environ.get(PREFIX_ENV) or DEFAULT_PREFIX
    if not re.fullmatch(r"[a-z_][a-z0-9_]{0,40}", prefix):
        raise ValueError(f"{PREFIX_ENV}={prefix!r}: use lower-case letters, digits and '_' (at most 41), "
                         f"e.g. {DEFAULT_PREFIX}")
    return prefix


test_prefix.__test__ = False  # type: ignore[attr-defined]


def database_name() -> str:
    """A fresh PostgreSQL database name under the tests' prefix."""
    return f"{test_prefix()}_{secrets.token_hex(6)}"


def redis_key_prefix() -> str:
    """A fresh Redis key prefix under the tests' prefix (``<prefix>:<random>:``)."""
    return f"{test_prefix()}:{secrets.token_hex(6)}:"
