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

from .pages import mount_dashboard

__all__ = ["mount_dashboard"]
