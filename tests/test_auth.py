"""API keys: format, hashing, scopes, and the key store's create / verify / revoke / list."""
from __future__ import annotations

import hashlib
import hmac
from collections.abc import Iterator
from datetime import datetime, timedelta, timezone

import pytest
from sqlalchemy.orm import Session, sessionmaker

from service import auth
from service.auth import (
    KEY_PREFIX,
    KeyStore,
    Principal,
    Scope,
    generate_key,
    hash_key,
    key_prefix,
    parse_scope,
    scope_allows,
)
from service.db import ApiKey, make_engine, migrate, session_factory

# The database fixtures (sqlite_url, postgres_url, database_url, ...); harmless if conftest loads them too.
pytest_plugins = ["tests.support.db"]


class FakeClock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = datetime(2025, 6, 1, 12, 0, tzinfo=timezone.utc)

    def __call__(self) -> datetime:
        return self.now

    def advance(self, **delta: float) -> None:
        self.now += timedelta(**delta)


@pytest.fixture
def sessions(sqlite_url: str) -> Iterator[sessionmaker[Session]]:
    migrate(sqlite_url)
    engine = make_engine(sqlite_url)
    yield session_factory(engine)
    engine.dispose()


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def store(sessions: sessionmaker[Session], clock: FakeClock) -> KeyStore:
    return KeyStore(sessions, clock=clock)


def _stored(sessions: sessionmaker[Session], prefix: str) -> ApiKey:
    with sessions() as session:
        return session.query(ApiKey).filter_by(prefix=prefix).one()


def _tamper(key: str, index: int) -> str:
    """``key`` with one character changed, still well-formed."""
    index %= len(key)
    replacement = "A" if key[index] != "A" else "B"
    return key[:index] + replacement + key[index + 1 :]


# --- keys and hashes -----------------------------------------------------------------------------


def test_generated_keys_are_well_formed_and_distinct() -> None:
    keys = {generate_key() for _ in range(200)}
    assert len(keys) == 200
    for key in keys:
        assert key.startswith(KEY_PREFIX) and len(key) == len(KEY_PREFIX) + 43
        assert key_prefix(key) == key[len(KEY_PREFIX) : len(KEY_PREFIX) + 8]
    assert len({key_prefix(key) for key in keys}) == 200  # the prefix is taken from the random part


def test_hash_is_sha256_hex_of_the_whole_key() -> None:
    key = generate_key()
    assert hash_key(key) == hashlib.sha256(key.encode()).hexdigest()
    assert hash_key(_tamper(key, -1)) != hash_key(key)


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ("", "empty"),
        ("Bearer vprloc_" + "a" * 43, "must start with 'vprloc_'"),
        ("vprloc_short", "followed by 43"),
        ("vprloc_" + "a" * 44, "followed by 43"),
        ("vprloc_" + "a" * 42 + "!", "URL-safe base64"),
    ],
)
def test_malformed_keys_raise_value_error_saying_why(bad: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        key_prefix(bad)
    with pytest.raises(ValueError, match=message):
        hash_key(bad)


# --- scopes --------------------------------------------------------------------------------------


def test_scopes_are_ordered_robot_operator_admin() -> None:
    order = [Scope.ROBOT, Scope.OPERATOR, Scope.ADMIN]
    for i, granted in enumerate(order):
        for j, required in enumerate(order):
            assert scope_allows(granted, required) is (i >= j), (granted, required)
    assert scope_allows("operator", "robot") and not scope_allows("operator", "admin")  # strings too


def test_unknown_scope_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="unknown scope 'root': expected one of metrics, robot, operator, admin"):
        parse_scope("root")
    with pytest.raises(ValueError, match="unknown scope"):
        scope_allows("admin", "superuser")
    with pytest.raises(ValueError, match="unknown scope"):
        scope_allows("Admin", "robot")  # exact values only


# --- the key store -------------------------------------------------------------------------------


def test_create_stores_only_prefix_and_hash(
    store: KeyStore, sessions: sessionmaker[Session], clock: FakeClock
) -> None:
    plaintext, row = store.create("operator", "  alice  ")
    assert (row.scope, row.name, row.created_at) == (Scope.OPERATOR, "alice", clock.now)
    assert row.id is not None and row.revoked_at is None and row.last_used_at is None
    stored = _stored(sessions, key_prefix(plaintext))
    assert stored.hash == hash_key(plaintext)
    assert plaintext not in {stored.prefix, stored.hash, stored.name}


@pytest.mark.parametrize(
    ("scope", "name", "message"),
    [
        ("root", "n", "unknown scope"),
        ("robot", "", "name is empty"),
        ("robot", "   ", "name is empty"),
        ("robot", "x" * 201, "at most 200"),
    ],
)
def test_create_rejects_bad_input(store: KeyStore, scope: str, name: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        store.create(scope, name)
    assert store.list() == []


def test_verify_returns_the_principal(store: KeyStore) -> None:
    plaintext, row = store.create(Scope.ROBOT, "robot-17")
    principal = store.verify(plaintext)
    assert principal == Principal(key_id=row.id, prefix=row.prefix, scope=Scope.ROBOT, name="robot-17")
    assert principal.allows("robot") and not principal.allows("operator")


def test_wrong_unknown_and_malformed_keys_do_not_verify(store: KeyStore) -> None:
    store.create("admin", "root-ish")
    assert store.verify(generate_key()) is None  # well-formed, unknown prefix
    for malformed in ["", "vprloc_", "not a key", "vprloc_" + "a" * 42 + "!"]:
        assert store.verify(malformed) is None


def test_tampered_keys_do_not_verify(store: KeyStore) -> None:
    plaintext, _ = store.create("admin", "ops")
    assert store.verify(_tamper(plaintext, -1)) is None  # same prefix, wrong secret
    assert store.verify(_tamper(plaintext, len(KEY_PREFIX))) is None  # prefix changed
    assert store.verify(plaintext.upper()) is None
    assert store.verify(plaintext) is not None


def test_hashes_are_compared_in_constant_time(store: KeyStore, monkeypatch: pytest.MonkeyPatch) -> None:
    plaintext, _ = store.create("robot", "r")
    calls: list[tuple[str, str]] = []
    real = hmac.compare_digest

    def spy(a: str, b: str) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(auth.hmac, "compare_digest", spy)
    assert store.verify(plaintext) is not None
    assert store.verify(_tamper(plaintext, -1)) is None
    stored = hash_key(plaintext)
    assert calls == [(stored, stored), (stored, hash_key(_tamper(plaintext, -1)))]


def test_revoked_keys_do_not_verify(
    store: KeyStore, sessions: sessionmaker[Session], clock: FakeClock
) -> None:
    plaintext, row = store.create("operator", "bob")
    other, _ = store.create("operator", "carol")
    assert store.revoke(row.prefix) is True
    assert store.verify(plaintext) is None
    assert store.verify(other) is not None  # only that key
    assert _stored(sessions, row.prefix).revoked_at == clock.now
    assert store.revoke(row.prefix) is False  # already revoked: no change
    assert store.revoke(other) is True  # the whole key works too


def test_revoke_rejects_bad_and_unknown_prefixes(store: KeyStore) -> None:
    with pytest.raises(ValueError, match="prefix is empty"):
        store.revoke("")
    with pytest.raises(ValueError, match="8 URL-safe base64 characters"):
        store.revoke("abc")
    with pytest.raises(LookupError, match="no API key with prefix 'abcdefgh'"):
        store.revoke("abcdefgh")


def test_last_used_is_written_at_most_once_a_minute(
    store: KeyStore, sessions: sessionmaker[Session], clock: FakeClock
) -> None:
    plaintext, row = store.create("robot", "r")
    first_use = clock.now
    store.verify(plaintext)
    assert _stored(sessions, row.prefix).last_used_at == first_use
    clock.advance(seconds=59)
    store.verify(plaintext)
    assert _stored(sessions, row.prefix).last_used_at == first_use
    clock.advance(seconds=1)
    store.verify(plaintext)
    assert _stored(sessions, row.prefix).last_used_at == first_use + timedelta(seconds=60)


def test_list_returns_every_key_oldest_first(store: KeyStore, clock: FakeClock) -> None:
    _, first = store.create("robot", "a")
    clock.advance(seconds=1)
    _, second = store.create("admin", "b")
    store.revoke(first.prefix)
    keys = store.list()
    assert [(key.prefix, key.name) for key in keys] == [(first.prefix, "a"), (second.prefix, "b")]
    assert keys[0].revoked_at is not None and keys[1].revoked_at is None


def test_describe_shows_listing_fields_never_the_key_or_hash(store: KeyStore, clock: FakeClock) -> None:
    robot, _ = store.create("robot", "robot-17")
    clock.advance(minutes=1)
    admin, _ = store.create("admin", "alice")
    store.verify(robot)
    clock.advance(minutes=1)
    store.revoke(admin)
    infos = store.describe()
    assert [(i.prefix, i.scope, i.name) for i in infos] == [
        (key_prefix(robot), Scope.ROBOT, "robot-17"), (key_prefix(admin), Scope.ADMIN, "alice")]
    doc = [i.to_dict() for i in infos]
    assert set(doc[0]) == {"prefix", "scope", "name", "created_at", "last_used_at", "revoked_at", "revoked"}
    assert doc[0]["last_used_at"] == "2025-06-01T12:01:00+00:00" and doc[0]["revoked_at"] is None
    assert doc[1]["revoked"] and doc[1]["revoked_at"] == "2025-06-01T12:02:00+00:00"
    assert doc[1]["created_at"] == "2025-06-01T12:01:00+00:00" and doc[1]["last_used_at"] is None
    text = repr(infos) + repr(doc)
    for key in (robot, admin):
        assert key not in text and hash_key(key) not in text
    assert store.info(key_prefix(robot)) == infos[0] and store.info(admin) == infos[1]
    with pytest.raises(LookupError):
        store.info("zzzzzzzz")
    with pytest.raises(ValueError):
        store.info("bad")


def test_a_taken_prefix_draws_a_new_key(store: KeyStore, monkeypatch: pytest.MonkeyPatch) -> None:
    existing, _ = store.create("robot", "a")
    fresh = generate_key()
    colliding = existing[: len(KEY_PREFIX) + 8] + fresh[len(KEY_PREFIX) + 8 :]  # same prefix, new secret
    draws = iter([colliding, fresh])
    monkeypatch.setattr(auth, "generate_key", lambda: next(draws))
    plaintext, _ = store.create("robot", "b")
    assert plaintext == fresh
    first, second = store.verify(existing), store.verify(fresh)
    assert first is not None and first.name == "a"
    assert second is not None and second.name == "b"


def test_key_store_on_both_backends(migrated_database_url: str) -> None:
    engine = make_engine(migrated_database_url)
    try:
        store = KeyStore(session_factory(engine))
        plaintext, row = store.create("admin", "ops")
        principal = store.verify(plaintext)
        assert principal is not None and principal.scope is Scope.ADMIN
        assert store.list()[0].last_used_at is not None
        assert store.revoke(row.prefix) and store.verify(plaintext) is None
    finally:
        engine.dispose()
