"""API keys: list, create, revoke (the routes that call these are admin-only).

A listing shows each key's prefix, scope, name and times, never the key or its hash; a new key's
plaintext exists only in what :func:`create` returns.
"""
from __future__ import annotations

from ..auth import KeyInfo, KeyStore
from .context import OpsContext
from .errors import Invalid, NotFound


def list_keys(ops: OpsContext) -> list[KeyInfo]:
    """Every key, oldest first."""
    return KeyStore(ops.db).describe()


def create(ops: OpsContext, scope: str, name: str) -> tuple[str, KeyInfo]:
    """A new key of ``scope`` held by ``name``: ``(plaintext, its listing)``; :class:`Invalid` for a bad
    scope or name."""
    try:
        plaintext, row = KeyStore(ops.db).create(scope, name)
    except ValueError as exc:
        raise Invalid(str(exc)) from None
    return plaintext, KeyInfo.of(row)


def revoke(ops: OpsContext, prefix: str) -> tuple[bool, KeyInfo]:
    """Revoke the key with this prefix (or the whole key): ``(revoked now, its listing)``; False when it
    already was. :class:`Invalid` for something that is not a prefix, :class:`NotFound` for no such key."""
    keys = KeyStore(ops.db)
    try:
        now = keys.revoke(prefix)
        info = keys.info(prefix)
    except ValueError as exc:
        raise Invalid(str(exc)) from None
    except LookupError as exc:
        raise NotFound(str(exc)) from None
    return now, info
