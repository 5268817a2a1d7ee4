"""API keys: making them, storing them hashed, checking them in constant time, and scopes.

A key looks like ``vprloc_`` followed by 43 URL-safe base64 characters (32 random bytes from
:mod:`secrets`). Clients send it as ``authorization: Bearer vprloc_...`` over HTTP and gRPC.
The server keeps only

* the *prefix*: the first 8 characters of the random part (``vprloc_`` itself would tell keys
  apart by one character), shown in listings and used to find the key's row; and
* the *hash*: sha256 of the whole key, in hex.

Why a plain sha256 and not bcrypt/scrypt/argon2: slow, salted hashes protect *low-entropy secrets*
(passwords people choose) against offline guessing after a database leak. A key here has 256 bits
from a CSPRNG; guessing one is out of reach at any hash speed, and precomputed tables are useless
against inputs that were never guessable, so neither slowness nor a salt adds protection. A slow
hash would instead add tens of milliseconds to every request and stream a robot opens. This is
the same reasoning, and the same choice, as GitHub's and Stripe's API tokens.

Checking a key: find the row by prefix (the prefix is not secret), then compare the stored hash
with the hash of the presented key using :func:`hmac.compare_digest`, whose running time does not
depend on where the two differ, so response times leak nothing about the stored hash.

Scopes are ordered, each allowing what the ones below it allow: ``robot < operator < admin``
(see :class:`service.db.models.Scope` for what each may do).
"""
from __future__ import annotations

import builtins

import hashlib
import hmac
import logging
import re
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session

from service.db.models import ApiKey, Scope, utcnow

__all__ = [
    "AUTH_DISABLED",
    "KEY_PREFIX",
    "KeyInfo",
    "KeyStore",
    "KeyStoreUnavailable",
    "Principal",
    "Scope",
    "generate_key",
    "hash_key",
    "key_prefix",
    "parse_scope",
    "scope_allows",
]

#: Every key starts with this, so a leaked key is recognisable (e.g. by secret scanners).
KEY_PREFIX = "vprloc_"
#: Random bytes per key: 256 bits.
KEY_RANDOM_BYTES = 32
#: Length of the stored lookup prefix, taken from the start of the key's random part.
LOOKUP_PREFIX_LENGTH = 8

_RANDOM_PART_LENGTH = 43  # len(base64url(32 bytes)) without "=" padding
_KEY_PATTERN = re.compile(rf"{KEY_PREFIX}[A-Za-z0-9_-]{{{_RANDOM_PART_LENGTH}}}")
_LOOKUP_PREFIX_PATTERN = re.compile(rf"[A-Za-z0-9_-]{{{LOOKUP_PREFIX_LENGTH}}}")
_SCOPE_RANK: dict[Scope, int] = {Scope.METRICS: -1, Scope.ROBOT: 0, Scope.OPERATOR: 1, Scope.ADMIN: 2}
_MAX_NAME_LENGTH = 200  # ApiKey.name is VARCHAR(200)

log = logging.getLogger("vprloc.auth")


class KeyStoreUnavailable(Exception):
    """The key store (the database) did not answer a key check in time, or failed: the caller gets
    503 / UNAVAILABLE and tries again; nothing about the key is concluded."""


async def verify_off_loop(verify: Callable[[str], "Principal | None"], plaintext: str,
                          timeout_s: float = 3.0) -> "Principal | None":
    """``verify(plaintext)`` on a worker thread, waited for at most ``timeout_s``: the event loop never
    waits on the database. :class:`KeyStoreUnavailable` when the check fails (the database is down)
    or takes longer (it hangs); None at once for what is not shaped like a key."""
    import asyncio

    if not well_formed(plaintext):
        return None
    try:
        return await asyncio.wait_for(asyncio.to_thread(verify, plaintext), timeout_s)
    except TimeoutError:
        log.warning("an API key check took longer than %g s (the database hangs?): answering 503", timeout_s)
        raise KeyStoreUnavailable("the key check timed out") from None
    except SQLAlchemyError as exc:
        raise KeyStoreUnavailable(f"the key check failed: {type(exc).__name__}") from exc


def well_formed(plaintext: str) -> bool:
    """Whether ``plaintext`` has the shape of a key (checked without the database)."""
    return isinstance(plaintext, str) and _KEY_PATTERN.fullmatch(plaintext) is not None


def generate_key() -> str:
    """A new random API key: ``vprloc_`` + 32 bytes from :mod:`secrets`, URL-safe base64."""
    return KEY_PREFIX + secrets.token_urlsafe(KEY_RANDOM_BYTES)


def _check_key_format(plaintext: str) -> None:
    """Raise ValueError, saying what is wrong, unless ``plaintext`` has the shape of a key."""
    if not isinstance(plaintext, str) or not plaintext:
        raise ValueError("API key is empty")
    if not plaintext.startswith(KEY_PREFIX):
        raise ValueError(f"API key must start with {KEY_PREFIX!r}")
    if _KEY_PATTERN.fullmatch(plaintext) is None:
        raise ValueError(
            f"API key must be {KEY_PREFIX!r} followed by {_RANDOM_PART_LENGTH} URL-safe base64 "
            f"characters (A-Z a-z 0-9 - _), got {len(plaintext) - len(KEY_PREFIX)} characters"
        )


def key_prefix(plaintext: str) -> str:
    """The stored lookup prefix of a key: the first 8 characters after ``vprloc_``.

    Raises ValueError if ``plaintext`` is not shaped like a key.
    """
    _check_key_format(plaintext)
    return plaintext[len(KEY_PREFIX) : len(KEY_PREFIX) + LOOKUP_PREFIX_LENGTH]


def hash_key(plaintext: str) -> str:
    """sha256 of the key's UTF-8 bytes, lowercase hex: what the database stores.

    Raises ValueError if ``plaintext`` is not shaped like a key.
    """
    _check_key_format(plaintext)
    return hashlib.sha256(plaintext.encode("utf-8")).hexdigest()


def parse_scope(scope: Scope | str) -> Scope:
    """``scope`` as a :class:`Scope`; raises ValueError for anything else."""
    try:
        return Scope(scope)
    except ValueError:
        expected = ", ".join(member.value for member in Scope)
        raise ValueError(f"unknown scope {scope!r}: expected one of {expected}") from None


def scope_allows(granted: Scope | str, required: Scope | str) -> bool:
    """Whether a key of scope ``granted`` may do what needs ``required`` (robot < operator < admin).

    >>> scope_allows("admin", "robot"), scope_allows("robot", "operator")
    (True, False)
    """
    return _SCOPE_RANK[parse_scope(granted)] >= _SCOPE_RANK[parse_scope(required)]


@dataclass(frozen=True)
class Principal:
    """Who a request comes from: the verified key, without its secret."""

    key_id: int
    prefix: str
    scope: Scope
    name: str

    def allows(self, required: Scope | str) -> bool:
        """Whether this principal's scope covers ``required``."""
        return scope_allows(self.scope, required)


@dataclass(frozen=True)
class KeyInfo:
    """What a listing shows of a key: never the key itself nor its hash."""

    prefix: str
    scope: Scope
    name: str
    created_at: datetime
    last_used_at: datetime | None
    revoked_at: datetime | None

    @classmethod
    def of(cls, row: ApiKey) -> KeyInfo:
        return cls(prefix=row.prefix, scope=Scope(row.scope), name=row.name, created_at=row.created_at,
                   last_used_at=row.last_used_at, revoked_at=row.revoked_at)

    @property
    def revoked(self) -> bool:
        return self.revoked_at is not None

    def to_dict(self) -> dict:
        """JSON-ready: times as ISO 8601 (UTC), absent ones as None."""
        def iso(t: datetime | None) -> str | None:
            return None if t is None else _as_utc(t).isoformat()

        return {"prefix": self.prefix, "scope": self.scope.value, "name": self.name,
                "created_at": iso(self.created_at), "last_used_at": iso(self.last_used_at),
                "revoked_at": iso(self.revoked_at), "revoked": self.revoked}


def _as_utc(t: datetime) -> datetime:
    """SQLite hands datetimes back naive; they were written in UTC."""
    return t.replace(tzinfo=timezone.utc) if t.tzinfo is None else t.astimezone(timezone.utc)


#: The principal of every request when auth is off (``--no-auth``, local experiments only).
AUTH_DISABLED = Principal(key_id=0, prefix="", scope=Scope.ADMIN, name="auth disabled")


class KeyStore:
    """API keys in the database: create, verify, revoke, list.

    Thread-safe (it holds the session factory and, under a lock, when it last tried to record each
    key's use); every call runs in a session of its own. Rows returned are detached copies, safe to
    read after the call.

    Args:
        session_factory: makes sessions, e.g. :func:`service.db.session_factory`.
        clock: the current time as an aware datetime (tests pass a fake one).
    """

    #: ``last_used_at`` is written at most this often per key, so that checking a key on every
    #: request does not also mean a write on every request.
    LAST_USED_RESOLUTION = timedelta(minutes=1)
    #: A new key whose prefix is taken (odds about n / 2**48 for n keys) is drawn again, this often.
    CREATE_ATTEMPTS = 5

    def __init__(
        self, session_factory: Callable[[], Session], *, clock: Callable[[], datetime] = utcnow
    ) -> None:
        self._sessions = session_factory
        self._clock = clock
        self._attempts_lock = threading.Lock()
        self._use_attempts: dict[int, datetime] = {}  # key id -> last attempt to write last_used_at

    def create(self, scope: Scope | str, name: str) -> tuple[str, ApiKey]:
        """Make and store a key; returns ``(plaintext, row)``.

        The plaintext exists only in the return value: show it to the user once, it cannot be
        recovered later. Raises ValueError for an unknown scope or an empty or over-long name.
        """
        granted = parse_scope(scope)
        if not isinstance(name, str) or not name.strip():
            raise ValueError("API key name is empty: say who or what holds the key, e.g. 'robot-17'")
        name = name.strip()
        if len(name) > _MAX_NAME_LENGTH:
            raise ValueError(f"API key name is {len(name)} characters long; at most {_MAX_NAME_LENGTH}")
        for attempt in range(1, self.CREATE_ATTEMPTS + 1):
            plaintext = generate_key()
            row = ApiKey(
                prefix=key_prefix(plaintext),
                hash=hash_key(plaintext),
                scope=granted,
                name=name,
                created_at=self._clock(),
            )
            try:
                with self._sessions() as session, session.begin():
                    session.add(row)
                    session.flush()  # assigns row.id
                    session.expunge(row)  # keep its values whatever the factory's expire_on_commit
            except IntegrityError:
                # The only unique column is the prefix, so it is taken: draw another key.
                if attempt == self.CREATE_ATTEMPTS:
                    raise
                continue
            return plaintext, row
        raise AssertionError("unreachable")  # the loop returns or raises

    def verify(self, plaintext: str) -> Principal | None:
        """The principal of a valid, unrevoked key, else None.

        None for anything that is not such a key: malformed (see :func:`key_prefix` for the
        reason, e.g. to tell a client), unknown, wrong secret or revoked. A request handler can
        then treat every failure alike (401 / UNAUTHENTICATED) and cannot be made to crash by
        what a client sends.

        The check only reads (no write transaction), so it answers on a database that is full or
        read-only. Recording ``last_used_at`` is bookkeeping and best-effort: it is written at most
        once per :attr:`LAST_USED_RESOLUTION` per key, in a transaction of its own after the check,
        and a write that fails is logged and does not fail the check (:meth:`_record_use`).
        """
        try:
            prefix = key_prefix(plaintext)
        except ValueError:
            return None
        presented_hash = hash_key(plaintext)
        with self._sessions() as session:
            row = session.scalars(select(ApiKey).where(ApiKey.prefix == prefix)).one_or_none()
            if row is None:
                return None
            if not hmac.compare_digest(row.hash, presented_hash):
                return None
            if row.revoked_at is not None:
                return None
            principal = Principal(key_id=row.id, prefix=row.prefix, scope=row.scope, name=row.name)
            last_used = row.last_used_at
        self._record_use(principal, last_used)
        return principal

    def _record_use(self, principal: Principal, last_used: datetime | None) -> None:
        """Write ``last_used_at = now`` unless it (or an attempt at it) is younger than the resolution.

        Attempts are remembered in memory, so a database that refuses writes costs one failed
        write per key per resolution, not one per request."""
        now = self._clock()
        with self._attempts_lock:
            attempted = self._use_attempts.get(principal.key_id)
            recent = [t for t in (last_used, attempted) if t is not None and now - t < self.LAST_USED_RESOLUTION]
            if recent:
                return
            self._use_attempts[principal.key_id] = now
        try:
            with self._sessions() as session, session.begin():
                session.execute(update(ApiKey).where(ApiKey.id == principal.key_id).values(last_used_at=now))
        except SQLAlchemyError as err:
            reason = str(getattr(err, "orig", None) or err).strip().splitlines()[0]
            log.warning("could not record the use of API key %s (the request goes on): %s", principal.prefix, reason)

    def revoke(self, prefix: str) -> bool:
        """Revoke the key with this prefix (or pass the whole key); it fails verification from now on.

        Returns True if the key was revoked now, False if it already was. Raises ValueError for
        something that is neither a prefix nor a key, LookupError if no key has this prefix.
        """
        lookup = self._lookup_prefix(prefix)
        with self._sessions() as session, session.begin():
            row = session.scalars(select(ApiKey).where(ApiKey.prefix == lookup)).one_or_none()
            if row is None:
                raise LookupError(f"no API key with prefix {lookup!r}")
            if row.revoked_at is not None:
                return False
            row.revoked_at = self._clock()
            return True

    @staticmethod
    def _lookup_prefix(prefix_or_key: str) -> str:
        """The 8-character prefix from a prefix or a whole key; ValueError for anything else."""
        if not isinstance(prefix_or_key, str) or not prefix_or_key:
            raise ValueError("API key prefix is empty")
        if prefix_or_key.startswith(KEY_PREFIX):
            return key_prefix(prefix_or_key)
        if _LOOKUP_PREFIX_PATTERN.fullmatch(prefix_or_key) is None:
            raise ValueError(
                f"API key prefix must be {LOOKUP_PREFIX_LENGTH} URL-safe base64 characters "
                f"(as `vprloc keys list` shows them), got {prefix_or_key!r}"
            )
        return prefix_or_key

    def list(self) -> list[ApiKey]:
        """Every key, revoked ones included, oldest first. Rows hold the hash, never the key."""
        with self._sessions() as session:
            return list(session.scalars(select(ApiKey).order_by(ApiKey.created_at, ApiKey.id)))

    def describe(self) -> "builtins.list[KeyInfo]":
        """Every key as a listing shows it (:class:`KeyInfo`: no secret, no hash), oldest first."""
        return [KeyInfo.of(row) for row in self.list()]

    def info(self, prefix: str) -> KeyInfo:
        """The listing of one key by prefix (or whole key); ValueError / LookupError as :meth:`revoke`."""
        lookup = self._lookup_prefix(prefix)
        with self._sessions() as session:
            row = session.scalars(select(ApiKey).where(ApiKey.prefix == lookup)).one_or_none()
            if row is None:
                raise LookupError(f"no API key with prefix {lookup!r}")
            return KeyInfo.of(row)
