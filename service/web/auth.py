"""Dashboard sign-in: an API key exchanged for an opaque session cookie, and that cookie on the API.

Signing in checks the key (operator or admin scope) and hands the browser a random session token
in a ``Secure; HttpOnly; SameSite=Strict`` cookie. The key itself never goes back to the browser and
no script can read the cookie. The server keeps ``token -> key`` in the database
(:class:`DbWebSessions`, table ``web_signins``), so every replica behind a load balancer serves
every signed-in operator and a restart signs no one out; the database holds only ``sha256(token)``
and the key sealed with the token (:func:`seal`), so reading it yields neither a cookie nor a key.
The key is re-verified on every request, so revoking it signs the dashboard out at once.
:class:`WebSessions` is the same interface in memory (one process, nothing kept).

The pages' JavaScript calls the HTTP API (``/api/v1``) directly. The API only knows
``authorization: Bearer <key>``, so :class:`CookieBearer`, an ASGI middleware in front of it, turns
the dashboard cookie into that header for requests that carry no authorization of their own. The
API's code, its scopes and its errors stay exactly as they are for every other client. Requests
that change something (anything but GET/HEAD/OPTIONS) must also carry ``x-vprloc-dashboard: 1``: a
header a cross-site form cannot send, on top of SameSite=Strict, against request forgery.
"""
from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

from sqlalchemy import delete, func, select
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Receive, Scope, Send

from ..db.models import WebSignIn

COOKIE = "vprloc_dashboard"
CSRF_HEADER = "x-vprloc-dashboard"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


@dataclass
class WebSession:
    key: str
    expires: float


class WebSessions:
    """In-memory ``token -> API key`` with a lifetime and a cap (oldest dropped first)."""

    def __init__(self, ttl_s: float = 8 * 3600, cap: int = 1000):
        self.ttl_s = ttl_s
        self.cap = cap
        self._lock = threading.Lock()
        self._items: dict[str, WebSession] = {}

    def create(self, key: str) -> str:
        token = secrets.token_urlsafe(32)
        now = time.time()
        with self._lock:
            for t in [t for t, s in self._items.items() if s.expires < now]:
                del self._items[t]
            while len(self._items) >= self.cap:
                del self._items[next(iter(self._items))]
            self._items[token] = WebSession(key, now + self.ttl_s)
        return token

    def key_of(self, token: str | None) -> str | None:
        if not token:
            return None
        with self._lock:
            session = self._items.get(token)
            if session is None:
                return None
            if session.expires < time.time():
                del self._items[token]
                return None
            return session.key

    def drop(self, token: str | None) -> None:
        with self._lock:
            self._items.pop(token or "", None)


def _pad(token: str, n: int) -> bytes:
    out = b""
    counter = 0
    while len(out) < n:
        out += hmac.new(token.encode(), b"vprloc-signin-pad:%d" % counter, hashlib.sha256).digest()
        counter += 1
    return out[:n]


def seal(key: str, token: str) -> str:
    """``key`` XOR a pad drawn from HMAC-SHA256 keyed by ``token`` (256 random bits, used for this one
    key only), hex: only the holder of the cookie can unseal it."""
    data = key.encode()
    return bytes(a ^ b for a, b in zip(data, _pad(token, len(data)))).hex()


def unseal(sealed: str, token: str) -> str | None:
    try:
        data = bytes.fromhex(sealed)
        return bytes(a ^ b for a, b in zip(data, _pad(token, len(data)))).decode()
    except (ValueError, UnicodeDecodeError):
        return None


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


class DbWebSessions:
    """``token -> API key`` in the ``web_signins`` table, with a lifetime and a cap (oldest dropped
    first): shared by every replica on the database and kept across restarts.

    ``key_id_of(key)``: the id of a valid key (the sign-in verified it), or None.
    """

    MAX_KEY = 120  # characters of a key that can be sealed (the column holds 256 hex digits)

    def __init__(self, db, key_id_of: Callable[[str], int | None], ttl_s: float = 8 * 3600, cap: int = 1000):
        self.db = db
        self.key_id_of = key_id_of
        self.ttl_s = ttl_s
        self.cap = cap

    def create(self, key: str) -> str:
        key_id = self.key_id_of(key)
        if key_id is None or len(key) > self.MAX_KEY:
            raise ValueError("only a valid API key signs in")
        token = secrets.token_urlsafe(32)
        now = datetime.now(timezone.utc)
        with self.db.begin() as session:
            session.execute(delete(WebSignIn).where(WebSignIn.expires_at < now))
            count = session.scalar(select(func.count()).select_from(WebSignIn)) or 0
            if count >= self.cap:
                oldest = select(WebSignIn.id).order_by(WebSignIn.created_at, WebSignIn.id).limit(count - self.cap + 1)
                session.execute(delete(WebSignIn).where(WebSignIn.id.in_(oldest.scalar_subquery())))
            session.add(WebSignIn(token_hash=token_hash(token), api_key_id=key_id, sealed_key=seal(key, token),
                                  created_at=now, expires_at=now + timedelta(seconds=self.ttl_s)))
        return token

    def key_of(self, token: str | None) -> str | None:
        if not token or len(token) > 128:
            return None
        with self.db() as session:
            row = session.scalars(select(WebSignIn).where(WebSignIn.token_hash == token_hash(token))).one_or_none()
            if row is None or row.expires_at < datetime.now(timezone.utc):
                return None
            return unseal(row.sealed_key, token)

    def drop(self, token: str | None) -> None:
        if not token:
            return
        with self.db.begin() as session:
            session.execute(delete(WebSignIn).where(WebSignIn.token_hash == token_hash(token)))


def cookie_of(scope: Scope, name: str = COOKIE) -> str | None:
    for header, value in scope.get("headers") or []:
        if header == b"cookie":
            for part in value.decode("latin-1").split(";"):
                k, _, v = part.strip().partition("=")
                if k == name:
                    return v
    return None


class CookieBearer:
    """ASGI middleware: the dashboard's session cookie becomes ``authorization: Bearer <key>`` on the API."""

    def __init__(self, app: ASGIApp, sessions: WebSessions | DbWebSessions,
                 prefixes: tuple[str, ...] = ("/api/v1/", "/metrics", "/openapi.json", "/docs", "/redoc")):
        self.app = app
        self.sessions = sessions
        self.prefixes = prefixes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["path"].startswith(self.prefixes):
            headers = scope.get("headers") or []
            names = {h for h, _ in headers}
            if b"authorization" not in names:
                token = cookie_of(scope)
                key = await run_in_threadpool(self.sessions.key_of, token) if token else None
                safe = scope.get("method", "GET") in SAFE_METHODS
                if key is not None and (safe or CSRF_HEADER.encode() in names):
                    scope = dict(scope)
                    scope["headers"] = [*headers, (b"authorization", f"Bearer {key}".encode())]
        await self.app(scope, receive, send)
