"""Dashboard routes: sign-in/out, maps, jobs, evaluations, live sessions (see :mod:`service.web`)."""
from __future__ import annotations

import csv
import io
import json
import logging
import math
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

import httpx
from fastapi import APIRouter, FastAPI, Form, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates

from ..auth import AUTH_DISABLED, Principal
from ..db.models import Scope
from ..vpr.techniques import trainable_names
from .auth import COOKIE, CookieBearer, WebSessions

log = logging.getLogger("vprloc.web")
HERE = Path(__file__).parent
API = "/api/v1"
#: Methods offered by the evaluation form (more can be typed in).
METHOD_CHOICES = ("region_drosonet", "hog", "sad", "cohog", "sic(hog)", "seqslam(hog)",
                  "music(region_drosonet,hog,sad)", "a_music(region_drosonet,hog,sad)", "mpf(region_drosonet,hog,sad)")
RESULT_COLUMNS = (("recall_at_1", "R@1"), ("auc_vprbench", "AUC (VPR-Bench)"), ("auc", "AUC (standard)"),
                  ("ep", "EP"), ("ms_per_query", "ms / query"), ("technique_runs", "technique runs"))
ACTIVE = ("queued", "running")
LOSS_LINE = re.compile(r"\]\s*(\S+?): .*?epoch (\d+)/(\d+) loss ([-+0-9.eE]+|nan|inf)")


# ------------------------------------------------------------------------------------ plumbing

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
              422: "Invalid request", 500: "Server error"}
    return render(request, "error.html", status=status, title=titles.get(status, "Error"), message=message, code=status)


def relative(url: str) -> str:
    """The path of an API URL (the in-process client's host means nothing to the browser)."""
    parts = urlsplit(url)
    return parts.path + (f"?{parts.query}" if parts.query else "")


# ------------------------------------------------------------------------------------ the routes

def mount_dashboard(app: FastAPI, ctx) -> None:
    """Add the dashboard (pages under ``/ui``, ``/`` redirecting there) to the API's app."""
    sessions = WebSessions()
    app.state.web_sessions = sessions
    app.add_middleware(CookieBearer, sessions=sessions)
    client = httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://vprloc.internal", timeout=60)
    router = APIRouter(route_class=DashboardRoute, include_in_schema=False)
    auth_on = bool(ctx.settings.auth)

    def viewer_of(request: Request) -> Viewer:
        if not auth_on:
            viewer = Viewer(AUTH_DISABLED, None, client)
        else:
            key = sessions.key_of(request.cookies.get(COOKIE))
            principal = ctx.keys.verify(key) if key else None
            if principal is None or not principal.allows(Scope.OPERATOR):
                raise NeedSignIn()
            viewer = Viewer(principal, key, client)
        request.state.viewer = viewer
        return viewer

    # ---- sign-in

    @router.get("/")
    async def root() -> Response:
        return RedirectResponse("/ui/maps", status_code=303)

    @router.get("/ui")
    async def ui_root() -> Response:
        return RedirectResponse("/ui/maps", status_code=303)

    def safe_next(target: str | None) -> str:
        return target if target and target.startswith("/ui/") and not target.startswith("//") else "/ui/maps"

    @router.get("/ui/signin")
    async def signin_page(request: Request, next: str | None = None) -> Response:
        return render(request, "signin.html", next=safe_next(next), error=None)

    @router.post("/ui/signin")
    async def signin(request: Request, key: str = Form(""), next: str = Form("/ui/maps")) -> Response:
        origin = request.headers.get("origin")
        hosts = {request.headers.get("host"), request.headers.get("x-forwarded-host")}
        if origin and urlsplit(origin).netloc not in hosts:  # a sign-in posted from another site
            return error_page(request, 403, "Sign-in is only accepted from this server's own sign-in page.")
        key = key.strip()
        principal = ctx.keys.verify(key) if key else None
        error = None
        if not key:
            error = "Enter an API key."
        elif principal is None:
            error = "That API key is not valid (mistyped, revoked or unknown)."
        elif not principal.allows(Scope.OPERATOR):
            error = (f"That key has the '{Scope(principal.scope).value}' scope; the dashboard needs an "
                     "operator or admin key.")
        if error:
            return render(request, "signin.html", status=401, next=safe_next(next), error=error)
        token = sessions.create(key)
        response = RedirectResponse(safe_next(next), status_code=303)
        response.set_cookie(COOKIE, token, max_age=int(sessions.ttl_s), path="/", secure=True, httponly=True,
                            samesite="strict")
        return response

    @router.post("/ui/signout")
    async def signout(request: Request) -> Response:
        sessions.drop(request.cookies.get(COOKIE))
        response = RedirectResponse("/ui/signin", status_code=303)
        response.delete_cookie(COOKIE, path="/", secure=True, httponly=True, samesite="strict")
        return response

    # ---- maps

    @router.get("/ui/maps")
    async def maps_page(request: Request) -> Response:
        viewer = viewer_of(request)
        maps = (await viewer.api("/maps"))["maps"]
        return render(request, "maps.html", maps=maps)

    @router.get("/ui/maps/{name}")
    async def map_page(request: Request, name: str) -> Response:
        viewer = viewer_of(request)
        doc = await viewer.api(f"/maps/{quote(name)}")
        jobs = (await viewer.api("/jobs", map=name, limit=20))["jobs"]
        for v in doc["versions"]:
            n = v["n_places"]
            k = min(n, 6)
            v["thumbs"] = sorted({round(i * (n - 1) / max(k - 1, 1)) for i in range(k)}) if n else []
        return render(request, "map.html", map=doc, jobs=jobs, techniques=trainable_names(),
                      default_techniques=list(ctx.settings.default_techniques))

    @router.get("/ui/maps/{name}/versions/{version}/thumbs/{index}")
    async def thumbnail(request: Request, name: str, version: int, index: int) -> Response:
        await viewer_of(request).api(f"/maps/{quote(name)}/versions/{version}")  # 404s and scopes as the API
        data = await run_in_threadpool(make_thumbnail, ctx.store, name, version, index)
        if data is None:
            return Response(status_code=404)
        return Response(data, media_type="image/jpeg", headers={"cache-control": "private, max-age=3600"})

    # ---- jobs

    @router.get("/ui/jobs")
    async def jobs_page(request: Request, kind: str | None = None, status: str | None = None) -> Response:
        viewer = viewer_of(request)
        jobs = (await viewer.api("/jobs", kind=kind or None, status=status or None, limit=100))["jobs"]
        return render(request, "jobs.html", jobs=jobs, kind=kind or "", job_status=status or "")

    @router.get("/ui/jobs/{job_id}")
    async def job_page(request: Request, job_id: int) -> Response:
        viewer = viewer_of(request)
        job = await viewer.api(f"/jobs/{job_id}")
        if job["kind"] == "evaluate":
            return RedirectResponse(f"/ui/evaluations/{job_id}", status_code=303)
        return render(request, "job.html", job=job, loss=loss_curves(job))

    @router.get("/ui/jobs/{job_id}/fragment")
    async def job_fragment(request: Request, job_id: int) -> Response:
        viewer = viewer_of(request)
        job = await viewer.api(f"/jobs/{job_id}")
        return render(request, "job_result.html", job=job, loss=loss_curves(job))

    @router.get("/ui/jobs/{job_id}/loss.svg")
    async def loss_svg(request: Request, job_id: int) -> Response:
        viewer = viewer_of(request)
        job = await viewer.api(f"/jobs/{job_id}")
        curves = loss_curves(job)
        if not curves:
            return Response(status_code=404)
        return Response(svg_plot(curves), media_type="image/svg+xml", headers={"cache-control": "no-store"})

    # ---- evaluations

    @router.get("/ui/evaluations")
    async def evaluations_page(request: Request) -> Response:
        viewer = viewer_of(request)
        evaluations = (await viewer.api("/evaluations", limit=100))["evaluations"]
        maps = (await viewer.api("/maps"))["maps"]
        return render(request, "evaluations.html", evaluations=evaluations, maps=maps, methods=METHOD_CHOICES,
                      is_admin=viewer.is_admin)

    async def evaluation_doc(viewer: Viewer, job_id: int) -> dict:
        doc = await viewer.api(f"/evaluations/{job_id}")
        doc["plots"] = {k: relative(u) for k, u in doc.get("plots", {}).items()}
        return doc

    @router.get("/ui/evaluations/{job_id}")
    async def evaluation_page(request: Request, job_id: int) -> Response:
        doc = await evaluation_doc(viewer_of(request), job_id)
        return render(request, "evaluation.html", job=doc["job"], results=doc["results"], plots=doc["plots"])

    @router.get("/ui/evaluations/{job_id}/fragment")
    async def evaluation_fragment(request: Request, job_id: int) -> Response:
        doc = await evaluation_doc(viewer_of(request), job_id)
        return render(request, "evaluation_result.html", job=doc["job"], results=doc["results"], plots=doc["plots"])

    @router.get("/ui/evaluations/{job_id}/results.json")
    async def evaluation_json(request: Request, job_id: int) -> Response:
        doc = await evaluation_doc(viewer_of(request), job_id)
        if not doc["results"]:
            raise ApiError(409, f"evaluation {job_id} has no results yet (status {doc['job']['status']})")
        return Response(json.dumps(doc["results"], indent=1), media_type="application/json",
                        headers={"content-disposition": f'attachment; filename="evaluation-{job_id}.json"'})

    @router.get("/ui/evaluations/{job_id}/results.csv")
    async def evaluation_csv(request: Request, job_id: int) -> Response:
        doc = await evaluation_doc(viewer_of(request), job_id)
        if not doc["results"]:
            raise ApiError(409, f"evaluation {job_id} has no results yet (status {doc['job']['status']})")
        return Response(results_csv(doc["results"]), media_type="text/csv",
                        headers={"content-disposition": f'attachment; filename="evaluation-{job_id}.csv"'})

    # ---- live sessions

    @router.get("/ui/sessions")
    async def sessions_page(request: Request) -> Response:
        viewer = viewer_of(request)
        live = (await viewer.api("/sessions"))["sessions"]
        return render(request, "sessions.html", sessions=live, now=time.time())

    app.include_router(router)
    app.mount("/ui/static", StaticFiles(directory=str(HERE / "static")), name="dashboard-static")


# ------------------------------------------------------------------------------------ helpers

def make_thumbnail(store, name: str, version: int, index: int, width: int = 160) -> bytes | None:
    import cv2

    from ..vpr.images import decode_image

    paths = store.reference_paths(name, version)
    if not 0 <= index < len(paths):
        return None
    image = decode_image(paths[index].read_bytes(), what=str(paths[index]))
    h, w = image.shape[:2]
    if w > width:
        image = cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return data.tobytes() if ok else None


def loss_curves(job: dict) -> dict[str, list[tuple[int, float]]]:
    """Training loss per technique as ``(epoch, loss)``: from the job's result when it records one
    (``result.loss_history`` or ``result.techniques[t].loss_history``), else parsed from its log tail
    (which holds the last 8000 characters of the log, so a long log may show only the last epochs)."""
    if job.get("kind") != "train" or job.get("status") != "succeeded":
        return {}
    result = job.get("result") or {}
    curves: dict[str, list[tuple[int, float]]] = {}
    if isinstance(result.get("loss_history"), list):
        curves["loss"] = [(i + 1, float(x)) for i, x in enumerate(result["loss_history"])]
    for name, tech in (result.get("techniques") or {}).items():
        if isinstance(tech, dict) and isinstance(tech.get("loss_history"), list):
            curves[name] = [(i + 1, float(x)) for i, x in enumerate(tech["loss_history"])]
    if curves:
        return curves
    by_stage: dict[str, dict[int, float]] = {}
    for match in LOSS_LINE.finditer(job.get("log_tail") or ""):
        stage, epoch, _, loss = match.groups()
        by_stage.setdefault(stage.split(":")[-1], {})[int(epoch)] = float(loss)
    return {stage: sorted(points.items()) for stage, points in by_stage.items() if len(points) >= 2}


def svg_plot(curves: dict[str, list[tuple[int, float]]], width: int = 640, height: int = 280) -> str:
    """A small line plot (SVG) of loss against epoch, one line per technique."""
    colors = ("#1f5fa8", "#b3471d", "#2e7d32", "#6a3d9a", "#8a6d00")
    left, right, top, bottom = 56, 16, 16, 36
    values = [v for c in curves.values() for _, v in c if math.isfinite(v)]
    lo, hi = (min(values), max(values)) if values else (0.0, 1.0)
    if hi - lo < 1e-12:
        hi = lo + 1.0
    first = min(e for c in curves.values() for e, _ in c)
    last = max(e for c in curves.values() for e, _ in c)
    pw, ph = width - left - right, height - top - bottom

    def x(epoch: int) -> float:
        return left + pw * ((epoch - first) / max(last - first, 1))

    def y(v: float) -> float:
        return top + ph * (1 - (v - lo) / (hi - lo))

    font = 'font-family="sans-serif" font-size="11" fill="#1b1f24"'
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" width="{width}" '
           f'height="{height}" role="img" aria-label="training loss per epoch">',
           f'<rect x="0" y="0" width="{width}" height="{height}" fill="#fff"/>',
           f'<line x1="{left}" y1="{top + ph}" x2="{left + pw}" y2="{top + ph}" stroke="#333"/>',
           f'<line x1="{left}" y1="{top}" x2="{left}" y2="{top + ph}" stroke="#333"/>',
           f'<text x="12" y="{top + ph / 2:.0f}" {font} transform="rotate(-90 12 {top + ph / 2:.0f})" '
           f'text-anchor="middle">loss</text>']
    for frac in (0, 0.5, 1):
        v = lo + (hi - lo) * frac
        out.append(f'<text x="{left - 6}" y="{y(v) + 4:.1f}" {font} text-anchor="end">{v:.3g}</text>')
    out.append(f'<text x="{left}" y="{height - 10}" {font}>epoch {first}</text>')
    out.append(f'<text x="{left + pw}" y="{height - 10}" {font} text-anchor="end">epoch {last}</text>')
    for k, (name, curve) in enumerate(curves.items()):
        color = colors[k % len(colors)]
        points = " ".join(f"{x(e):.1f},{y(v):.1f}" for e, v in curve if math.isfinite(v))
        out.append(f'<polyline fill="none" stroke="{color}" stroke-width="2" points="{points}"/>')
        out.append(f'<text x="{left + pw - 4}" y="{top + 14 + 14 * k}" font-family="sans-serif" font-size="12" '
                   f'text-anchor="end" fill="{color}">{_xml(name)}</text>')
    out.append("</svg>")
    return "".join(out)


def _xml(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def results_csv(results: dict) -> str:
    """One row per method: the scalar metrics (the per-query arrays stay in the JSON)."""
    methods = results.get("methods") or {}
    keys: list[str] = []
    for metrics in methods.values():
        for key, value in metrics.items():
            if key != "per_query" and not isinstance(value, (dict, list)) and key not in keys:
                keys.append(key)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["method", *keys])
    for name, metrics in methods.items():
        writer.writerow([name, *("" if metrics.get(k) is None else metrics.get(k) for k in keys)])
    return buffer.getvalue()
