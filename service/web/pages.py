"""Dashboard routes: sign-in/out, maps, jobs, evaluations, live sessions (see :mod:`service.web`).

One module-level ``router``; a page that needs a signed-in operator takes the :data:`ViewerDep`
dependency (its key reads the API in-process). :func:`service.web.mount_dashboard` puts the
dashboard's shared parts (the browser sign-ins and the in-process API client) on ``app.state``.
"""
from __future__ import annotations

import json
import time
from typing import Annotated, Any
from urllib.parse import quote, urlsplit

from fastapi import APIRouter, Depends, Form, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, RedirectResponse, Response
from markupsafe import Markup

from sqlalchemy.exc import SQLAlchemyError

from ..auth import AUTH_DISABLED, KeyStoreUnavailable, verify_off_loop
from ..db.models import Scope
from ..ops import OpsContext
from ..vpr.sequence.spec import KINDS, ONE_TECHNIQUE_KINDS
from ..vpr.techniques import DEFAULT_TECHNIQUES, trainable_names
from .auth import COOKIE, DbWebSessions, WebSessions
from .figures import loss_curves, make_thumbnail, results_csv, svg_plot, trajectory_svg
from .render import HERE, ApiError, DashboardRoute, NeedSignIn, Viewer, error_page, relative, render



def method_choices() -> tuple[str, ...]:
    """Methods the evaluation form offers (more can be typed in), from the registries: every technique
    an evaluation can fit (:func:`~service.vpr.techniques.trainable_names`; not those needing a user
    file), then each sequence method (:data:`~service.vpr.sequence.spec.KINDS`) over the default
    techniques, a one-technique method over the first cheap one."""
    one = DEFAULT_TECHNIQUES[1]
    every = ",".join(DEFAULT_TECHNIQUES)
    return trainable_names() + tuple(f"{kind}({one if kind in ONE_TECHNIQUE_KINDS else every})" for kind in KINDS)

router = APIRouter(route_class=DashboardRoute, include_in_schema=False)
#: Trajectories the sessions page draws besides those robots localize on (the served versions of maps with poses).
MAX_SESSION_PLOTS = 6


# ------------------------------------------------------------------------------------ dependencies

def get_ctx(request: Request):
    """The running :class:`service.app.ServiceContext`."""
    return request.app.state.ctx


def get_ops(request: Request) -> OpsContext:
    """What the use cases work on (:class:`service.ops.OpsContext`): the store, the defaults."""
    return request.app.state.ops


def get_web_sessions(request: Request) -> WebSessions | DbWebSessions:
    return request.app.state.web_sessions


def get_viewer(request: Request) -> Viewer:
    """The signed-in operator (or the local admin with auth off); a sign-in redirect otherwise."""
    ctx = request.app.state.ctx
    client = request.app.state.web_client
    if not ctx.settings.auth:
        viewer = Viewer(AUTH_DISABLED, None, client)
    else:
        key = request.app.state.web_sessions.key_of(request.cookies.get(COOKIE))
        principal = ctx.keys.verify(key) if key else None
        if principal is None or not principal.allows(Scope.OPERATOR):
            raise NeedSignIn()
        viewer = Viewer(principal, key, client)
    request.state.viewer = viewer
    return viewer


CtxDep = Annotated[Any, Depends(get_ctx)]  # service.app.ServiceContext (a higher layer: not imported)
OpsDep = Annotated[OpsContext, Depends(get_ops)]
SessionsDep = Annotated[WebSessions | DbWebSessions, Depends(get_web_sessions)]
ViewerDep = Annotated[Viewer, Depends(get_viewer)]


def safe_next(target: str | None) -> str:
    """Where to go after signing in: a dashboard path only (never another site)."""
    return target if target and target.startswith("/ui/") and not target.startswith("//") else "/ui/maps"


# ------------------------------------------------------------------------------------ favicon

@router.get("/favicon.ico")
async def favicon() -> Response:
    """The tab icon (SVG; browsers ask for /favicon.ico whatever the page links)."""
    return FileResponse(HERE / "static" / "favicon.svg", media_type="image/svg+xml",
                        headers={"cache-control": "public, max-age=86400"})


# ------------------------------------------------------------------------------------ sign-in

@router.get("/")
async def root() -> Response:
    return RedirectResponse("/ui/maps", status_code=303)


@router.get("/ui")
async def ui_root() -> Response:
    return RedirectResponse("/ui/maps", status_code=303)


@router.get("/ui/signin")
async def signin_page(request: Request, next: str | None = None) -> Response:
    return render(request, "signin.html", next=safe_next(next), error=None)


@router.post("/ui/signin")
async def signin(request: Request, ctx: CtxDep, sessions: SessionsDep, key: str = Form(""),
                 next: str = Form("/ui/maps")) -> Response:
    origin = request.headers.get("origin")
    hosts = {request.headers.get("host"), request.headers.get("x-forwarded-host")}
    if origin and urlsplit(origin).netloc not in hosts:  # a sign-in posted from another site
        return error_page(request, 403, "Sign-in is only accepted from this server's own sign-in page.")
    key = key.strip()
    try:  # off the event loop, bounded: a database that is down or hangs is a 503 page, never a 500
        principal = await verify_off_loop(ctx.keys.verify, key, ctx.settings.key_check_timeout_s) if key else None
    except KeyStoreUnavailable:
        return error_page(request, 503, "The database is unavailable, so keys cannot be checked; try again in "
                                        "a moment.")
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
    try:
        token = await run_in_threadpool(sessions.create, key)
    except SQLAlchemyError:
        return error_page(request, 503, "The database is unavailable, so you cannot sign in now; try again in "
                                        "a moment.")
    response = RedirectResponse(safe_next(next), status_code=303)
    response.set_cookie(COOKIE, token, max_age=int(sessions.ttl_s), path="/", secure=True, httponly=True,
                        samesite="strict")
    return response


@router.post("/ui/signout")
async def signout(request: Request, sessions: SessionsDep) -> Response:
    await run_in_threadpool(sessions.drop, request.cookies.get(COOKIE))
    response = RedirectResponse("/ui/signin", status_code=303)
    response.delete_cookie(COOKIE, path="/", secure=True, httponly=True, samesite="strict")
    return response


# ------------------------------------------------------------------------------------ maps

@router.get("/ui/maps")
async def maps_page(request: Request, viewer: ViewerDep) -> Response:
    maps = (await viewer.api("/maps"))["maps"]
    return render(request, "maps.html", maps=maps)


@router.get("/ui/maps/{name}")
async def map_page(request: Request, name: str, viewer: ViewerDep, ops: OpsDep) -> Response:
    doc = await viewer.api(f"/maps/{quote(name)}")
    jobs = (await viewer.api("/jobs", map=name, limit=20))["jobs"]
    robots = (await viewer.api("/sessions"))["sessions"] if any(v.get("has_poses") for v in doc["versions"]) else []
    for v in doc["versions"]:
        n = v["n_places"]
        k = min(n, 6)
        v["thumbs"] = sorted({round(i * (n - 1) / max(k - 1, 1)) for i in range(k)}) if n else []
        if v.get("has_poses"):
            v["trajectory"] = await trajectory_of(viewer, name, v["version"], robots)
    return render(request, "map.html", map=doc, jobs=jobs, techniques=trainable_names(),
                  default_techniques=list(ops.default_techniques))


async def trajectory_of(viewer: Viewer, name: str, version: int, sessions: list[dict]) -> Markup | None:
    """The inline SVG of a map version's trajectory with the robots localizing on it at their
    estimated positions (None when the version's places have no poses)."""
    try:
        poses = await viewer.api(f"/maps/{quote(name)}/versions/{version}/poses")
    except ApiError as err:
        if err.status == 404:
            return None
        raise
    robots = [{"robot_id": s["robot_id"], **s["estimate"]} for s in sessions
              if s["map_id"] == name and s["map_version"] == version and s.get("estimate")]
    return Markup(trajectory_svg(poses, name, version, robots))  # noqa: S704 - built from escaped parts


@router.get("/ui/maps/{name}/versions/{version}/thumbs/{index}")
async def thumbnail(name: str, version: int, index: int, viewer: ViewerDep, ops: OpsDep) -> Response:
    await viewer.api(f"/maps/{quote(name)}/versions/{version}")  # 404s and scopes as the API
    data = await run_in_threadpool(make_thumbnail, ops.store, name, version, index)
    if data is None:
        return Response(status_code=404)
    return Response(data, media_type="image/jpeg", headers={"cache-control": "private, max-age=3600"})


# ------------------------------------------------------------------------------------ jobs

@router.get("/ui/jobs")
async def jobs_page(request: Request, viewer: ViewerDep, kind: str | None = None,
                    status: str | None = None) -> Response:
    jobs = (await viewer.api("/jobs", kind=kind or None, status=status or None, limit=100))["jobs"]
    return render(request, "jobs.html", jobs=jobs, kind=kind or "", job_status=status or "")


@router.get("/ui/jobs/{job_id}")
async def job_page(request: Request, job_id: int, viewer: ViewerDep) -> Response:
    job = await viewer.api(f"/jobs/{job_id}")
    if job["kind"] == "evaluate":
        return RedirectResponse(f"/ui/evaluations/{job_id}", status_code=303)
    return render(request, "job.html", job=job, loss=loss_curves(job))


@router.get("/ui/jobs/{job_id}/fragment")
async def job_fragment(request: Request, job_id: int, viewer: ViewerDep) -> Response:
    job = await viewer.api(f"/jobs/{job_id}")
    return render(request, "job_result.html", job=job, loss=loss_curves(job))


@router.get("/ui/jobs/{job_id}/loss.svg")
async def loss_svg(job_id: int, viewer: ViewerDep) -> Response:
    curves = loss_curves(await viewer.api(f"/jobs/{job_id}"))
    if not curves:
        return Response(status_code=404)
    return Response(svg_plot(curves), media_type="image/svg+xml", headers={"cache-control": "no-store"})


# ------------------------------------------------------------------------------------ evaluations

@router.get("/ui/evaluations")
async def evaluations_page(request: Request, viewer: ViewerDep) -> Response:
    evaluations = (await viewer.api("/evaluations", limit=100))["evaluations"]
    maps = (await viewer.api("/maps"))["maps"]
    return render(request, "evaluations.html", evaluations=evaluations, maps=maps, methods=method_choices(),
                  is_admin=viewer.is_admin)


async def evaluation_doc(viewer: Viewer, job_id: int) -> dict:
    doc = await viewer.api(f"/evaluations/{job_id}")
    doc["plots"] = {k: relative(u) for k, u in doc.get("plots", {}).items()}
    return doc


async def finished_results(viewer: Viewer, job_id: int) -> dict:
    """An evaluation's results, or a 409 page while it has none."""
    doc = await evaluation_doc(viewer, job_id)
    if not doc["results"]:
        raise ApiError(409, f"evaluation {job_id} has no results yet (status {doc['job']['status']})")
    return doc["results"]


@router.get("/ui/evaluations/{job_id}")
async def evaluation_page(request: Request, job_id: int, viewer: ViewerDep) -> Response:
    doc = await evaluation_doc(viewer, job_id)
    return render(request, "evaluation.html", job=doc["job"], results=doc["results"], plots=doc["plots"])


@router.get("/ui/evaluations/{job_id}/fragment")
async def evaluation_fragment(request: Request, job_id: int, viewer: ViewerDep) -> Response:
    doc = await evaluation_doc(viewer, job_id)
    return render(request, "evaluation_result.html", job=doc["job"], results=doc["results"], plots=doc["plots"])


@router.get("/ui/evaluations/{job_id}/results.json")
async def evaluation_json(job_id: int, viewer: ViewerDep) -> Response:
    results = await finished_results(viewer, job_id)
    return Response(json.dumps(results, indent=1), media_type="application/json",
                    headers={"content-disposition": f'attachment; filename="evaluation-{job_id}.json"'})


@router.get("/ui/evaluations/{job_id}/results.csv")
async def evaluation_csv(job_id: int, viewer: ViewerDep) -> Response:
    results = await finished_results(viewer, job_id)
    return Response(results_csv(results), media_type="text/csv",
                    headers={"content-disposition": f'attachment; filename="evaluation-{job_id}.csv"'})


# ------------------------------------------------------------------------------------ live sessions

@router.get("/ui/sessions")
async def sessions_page(request: Request, viewer: ViewerDep) -> Response:
    live = (await viewer.api("/sessions"))["sessions"]
    plots = []
    wanted = {(s["map_id"], s["map_version"]) for s in live if s.get("estimate")}
    for m in (await viewer.api("/maps"))["maps"]:  # the served version of maps with poses: robots may come
        served = next((v for v in m["versions"] if v["version"] == m["ready_version"]), None)
        if served is not None and served.get("has_poses") and len(wanted) < MAX_SESSION_PLOTS:
            wanted.add((m["name"], served["version"]))
    for map_name, version in sorted(wanted):
        svg = await trajectory_of(viewer, map_name, version, live)
        if svg is not None:
            plots.append({"map": map_name, "version": version, "svg": svg})
    return render(request, "sessions.html", sessions=live, plots=plots, now=time.time(), pose_text=pose_text)


def pose_text(pose: dict | None) -> str:
    """A robot's estimated position in a few characters (the page's script writes the same)."""
    if not pose:
        return "-"
    if "latitude" in pose:
        return f"{pose['latitude']:.5f}, {pose['longitude']:.5f}"
    p = pose["position"]
    return f"({p['x']:.1f}, {p['y']:.1f}) m in {pose.get('frame_id') or '?'}"
