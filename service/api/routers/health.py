"""Health probes and Prometheus metrics.

``/health/live`` and ``/health/ready`` answer without a key (load balancers and orchestrators
probe them) and name no map; ready means started, the served maps loaded and warmed
(``serve_maps``) and not draining. Per-map readiness, and ``/health/info`` (the CPU, its flags and
the kernel path of each DrosoNet operation, :mod:`service.vpr.cpu`), need a key like every other read.
``/metrics`` takes any key, the least being a ``metrics`` key, which reads nothing else (Prometheus
sends it with ``authorization: {credentials_file: ...}`` in its scrape config).
"""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Response
from fastapi.responses import JSONResponse
from prometheus_client import Gauge

from ... import errors
from ...auth import Principal
from ...db.models import Scope
from ...ops import jobs as job_ops
from ...ops import maps as map_ops
from ...vpr import cpu
from ..deps import Ctx, Ops, Reader, require_scope

router = APIRouter(tags=["health"])


@router.get("/api/v1/health/live", summary="Liveness: the process answers")
def live() -> dict:
    return {"status": "live"}


@router.get("/api/v1/health/ready",
            summary="Readiness: serving, the served maps loaded, not draining (503 otherwise)")
def ready(ctx: Ctx) -> Response:
    maps_ready = getattr(ctx, "maps_ready", True)
    ok = ctx.started and maps_ready and not ctx.draining
    status = ("ready" if ok else "draining" if ctx.draining else "loading maps" if ctx.started and not maps_ready
              else "not ready")
    return JSONResponse({"status": status}, status_code=200 if ok else 503)


@router.get("/api/v1/health/maps", summary="Per-map readiness: whether each map has a loaded version")
def maps_ready(_: Reader, ctx: Ctx, ops: Ops) -> dict:
    maps = {}
    for name in map_ops.names(ops):
        last_error = ctx.registry.last_error(name)
        maps[name] = {"ready": bool(ctx.registry.ready(name)), "version": ctx.registry.current_version(name),
                      "last_error": None if last_error is None else errors.public_text(last_error)}
    return {"maps": maps}


@router.get("/api/v1/health/info", summary="The server's CPU and the DrosoNet kernels chosen for it")
def info(_: Reader) -> dict:
    return cpu.describe()


@router.get("/metrics", include_in_schema=False)
def metrics(_: Annotated[Principal, Depends(require_scope(Scope.METRICS))], ctx: Ctx, ops: Ops) -> Response:
    ctx.metrics.models_loaded.set(len(ctx.registry.loaded()))
    ctx.metrics.active_sessions.set(len(ctx.sessions))
    _jobs_queued(ctx).set(job_ops.queued(ops))
    return Response(ctx.metrics.render(), media_type="text/plain; version=0.0.4")


def _jobs_queued(ctx) -> Gauge:
    """The ``vprloc_jobs_queued`` gauge, registered once on the server's metrics registry."""
    gauge = getattr(ctx.metrics, "jobs_queued", None)
    if gauge is None:
        gauge = Gauge("vprloc_jobs_queued", "Jobs waiting for a worker.", registry=ctx.metrics.registry)
        ctx.metrics.jobs_queued = gauge
    return gauge
