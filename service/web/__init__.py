"""The web dashboard: server-rendered pages (Jinja2) over the HTTP API, with a little vanilla JS.

:func:`mount_dashboard` adds the pages under ``/ui`` (``/`` redirects there), the static files under
``/ui/static`` and the cookie-to-bearer middleware (:mod:`service.web.auth`) to the API's app.

The dashboard is a client of ``/api/v1``: a page handler reads what it shows through the API
in-process (an ``httpx`` ASGI transport, with the signed-in key as the bearer token), so the API's
scopes, validation and error messages apply to the dashboard unchanged; the live parts (progress
bars, session tables) and every form call ``/api/v1`` from the browser with ``fetch``. Only what
the API does not offer lives here: reference thumbnails, the training-loss plot, CSV export.
"""
from __future__ import annotations

import httpx
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from .auth import CookieBearer, DbWebSessions
from .pages import router
from .render import HERE


def mount_dashboard(app: FastAPI, ctx) -> None:
    """Add the dashboard to the API's app (``ctx`` is the running ServiceContext, on ``app.state``)."""
    app.state.ctx = ctx
    app.state.ops = ctx.ops  # what the pages' use cases work on (service.ops)

    def key_id_of(key: str) -> int | None:
        principal = ctx.keys.verify(key)
        return None if principal is None else principal.key_id

    app.state.web_sessions = DbWebSessions(ctx.ops.db, key_id_of)  # every replica, across restarts
    app.add_middleware(CookieBearer, sessions=app.state.web_sessions)
    app.state.web_client = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://vprloc.internal",
                                             timeout=60)
    app.include_router(router)
    app.mount("/ui/static", StaticFiles(directory=str(HERE / "static")), name="dashboard-static")


__all__ = ["mount_dashboard"]
