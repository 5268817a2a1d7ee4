"""The dashboard's page plumbing: templates and their filters, the signed-in viewer, and error pages.

A page handler reads what it shows through the HTTP API in-process (:class:`Viewer.api`), so the API's
scopes, validation and errors apply unchanged; :class:`DashboardRoute` turns every failure into a
readable page (a sign-in redirect, the API's message, or a plain 500 whose details go to the log).
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import httpx
from fastapi import Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.routing import APIRoute
from fastapi.templating import Jinja2Templates
from sqlalchemy.exc import SQLAlchemyError
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..auth import Principal
from ..db.models import Scope

log = logging.getLogger("vprloc.web")
HERE = Path(__file__).parent
API = "/api/v1"
RESULT_COLUMNS = (("recall_at_1", "R@1"), ("auc_vprbench", "AUC (VPR-Bench)"), ("auc", "AUC (standard)"),
                  ("ep", "EP"), ("ms_per_query", "ms / query"), ("technique_runs", "technique runs"))
ACTIVE = ("queued", "running")


class NeedSignIn(Exception):
    pass


class ApiError(Exception):
    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status = status
        self.detail = detail


def detail_text(body: Any) -> str:
    """The API's ``{"detail": ...}`` as one readable sentence (422 lists become 'field: message; ...')."""
    detail = body.get("detail") if isinstance(body, dict) else body
    if isinstance(detail, list):
        parts = []
        for item in detail:
            if isinstance(item, dict):
                where = ".".join(str(x) for x in item.get("loc", [])[1:]) or "request"
                parts.append(f"{where}: {item.get('msg', 'invalid')}")
            else:
                parts.append(str(item))
        return "; ".join(parts)
    return str(detail) if detail else "the request failed"


class Viewer:
    """The signed-in caller of a page: its principal and the key the page reads the API with."""

    def __init__(self, principal: Principal, key: str | None, client: httpx.AsyncClient):
        self.principal = principal
        self.key = key
        self.client = client

    @property
    def is_admin(self) -> bool:
        return self.principal.allows(Scope.ADMIN)

    async def api(self, path: str, **params) -> Any:
        headers = {"authorization": f"Bearer {self.key}"} if self.key else {}
        response = await self.client.get(API + path, params={k: v for k, v in params.items() if v is not None},
                                         headers=headers)
        if response.status_code == 401:
            raise NeedSignIn()
        if response.status_code >= 400:
            try:
                body = response.json()
            except ValueError:
                body = {"detail": response.text[:300]}
            raise ApiError(response.status_code, detail_text(body))
        return response.json()


class DashboardRoute(APIRoute):
    """Pages answer a readable page for every failure: sign-in redirect, API error, or a plain 500."""

    def get_route_handler(self) -> Callable:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            try:
                return await handler(request)
            except NeedSignIn:
                target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
                return RedirectResponse(f"/ui/signin?next={quote(target, safe='')}", status_code=303)
            except ApiError as err:
                return error_page(request, err.status, err.detail)
            except StarletteHTTPException as err:  # e.g. a body over the limit (413) while reading a form
                response = error_page(request, err.status_code, str(err.detail))
                if err.status_code == 413:
                    response.headers["connection"] = "close"  # the rest of the body is not read
                return response
            except SQLAlchemyError:  # the database is down or hangs: a 503 page, not a traceback per request
                log.warning("dashboard page %s: the database is unavailable", request.url.path)
                return error_page(request, 503, "The database is unavailable; try again in a moment.")
            except Exception:  # noqa: BLE001 - logged with its traceback; the browser gets a sentence
                log.exception("dashboard page %s failed", request.url.path)
                return error_page(request, 500, "Something went wrong on the server while building this page. "
                                                "The error is in the server log.")

        return route


templates = Jinja2Templates(directory=str(HERE / "templates"))


def fmt_num(value: Any, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        if not math.isfinite(value):
            return "–"
        return f"{value:.{digits}f}"
    return str(value)


def fmt_bytes(n: Any) -> str:
    if n is None:
        return "–"
    n = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GB"


def fmt_time(value: Any) -> str:
    if not value:
        return "–"
    text = str(value).replace("T", " ")
    return text[:19]


def fmt_seconds(value: Any) -> str:
    if value is None:
        return "–"
    s = float(value)
    if s < 60:
        return f"{s:.1f} s"
    m, s = divmod(int(s), 60)
    if m < 60:
        return f"{m} min {s:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"


templates.env.filters.update(num=fmt_num, bytes=fmt_bytes, time=fmt_time, seconds=fmt_seconds)
templates.env.globals.update(RESULT_COLUMNS=RESULT_COLUMNS, ACTIVE=ACTIVE)


#: Headers of every page: scripts and styles from this server only, no framing, no sniffing.
PAGE_HEADERS = {
    "cache-control": "no-store",
    "content-security-policy": "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
                               "img-src 'self' data:; object-src 'none'; base-uri 'none'; form-action 'self'; "
                               "frame-ancestors 'none'",
    "x-content-type-options": "nosniff",
    "referrer-policy": "same-origin",
}


def render(request: Request, name: str, status: int = 200, **context) -> HTMLResponse:
    viewer = getattr(request.state, "viewer", None)
    context.setdefault("viewer", viewer)
    context.setdefault("nav", name.split(".")[0].rstrip("s").replace("_", ""))
    response = templates.TemplateResponse(request, name, context, status_code=status)
    response.headers.update(PAGE_HEADERS)
    return response


def error_page(request: Request, status: int, message: str) -> HTMLResponse:
    titles = {400: "Bad request", 403: "Not allowed", 404: "Not found", 409: "Conflict", 413: "Too large",
              422: "Invalid request", 500: "Server error", 503: "Unavailable"}
    return render(request, "error.html", status=status, title=titles.get(status, "Error"), message=message, code=status)


def relative(url: str) -> str:
    """The path of an API URL (the in-process client's host means nothing to the browser)."""
    parts = urlsplit(url)
    return parts.path + (f"?{parts.query}" if parts.query else "")
