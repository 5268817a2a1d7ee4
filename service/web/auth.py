"""Dashboard sign-in: an API key exchanged for an opaque session cookie, and that cookie on the API.

Signing in checks the key (operator or admin scope) and hands the browser a random session token
in a ``Secure; HttpOnly; SameSite=Strict`` cookie. The key itself never goes back to the browser and
no script can read the cookie. The server keeps ``token -> key`` in memory (signed-in browsers sign
in again after a restart), and re-verifies the key on every request, so revoking the key signs the
dashboard out at once.

The pages' JavaScript calls the HTTP API (``/api/v1``) directly. The API only knows
``authorization: Bearer <key>``, so :class:`CookieBearer`, an ASGI middleware in front of it, turns
the dashboard cookie into that header for requests that carry no authorization of their own. The
API's code, its scopes and its errors stay exactly as they are for every other client. Requests
that change something (anything but GET/HEAD/OPTIONS) must also carry ``x-vprloc-dashboard: 1``: a
header a cross-site form cannot send, on top of SameSite=Strict, against request forgery.
"""
from __future__ import annotations

import secrets
import threading
import time
from dataclasses import dataclass

from starlette.types import ASGIApp, Receive, Scope, Send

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

    def __init__(self, app: ASGIApp, sessions: WebSessions, prefixes: tuple[str, ...] = ("/api/v1/", "/metrics")):
        self.app = app
        self.sessions = sessions
        self.prefixes = prefixes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["path"].startswith(self.prefixes):
            headers = scope.get("headers") or []
            names = {h for h, _ in headers}
            if b"authorization" not in names:
                key = self.sessions.key_of(cookie_of(scope))
                safe = scope.get("method", "GET") in SAFE_METHODS
                if key is not None and (safe or CSRF_HEADER.encode() in names):
                    scope = dict(scope)
                    scope["headers"] = [*headers, (b"authorization", f"Bearer {key}".encode())]
        await self.app(scope, receive, send)
