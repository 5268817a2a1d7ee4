"""FastAPI application: health and Prometheus metrics (the control-plane routers build on this).

``create_app(ctx)`` takes the running :class:`service.app.ServiceContext`, so HTTP and gRPC share one
models store, one map registry, one session registry and one metrics registry.
"""
from __future__ import annotations

from fastapi import FastAPI, Response
from fastapi.responses import JSONResponse


def create_app(ctx) -> FastAPI:
    app = FastAPI(title="vprloc", version="0.1.0", description="Visual place recognition localization service")
    app.state.ctx = ctx

    @app.get("/api/v1/health/live", tags=["health"])
    def live() -> dict:
        return {"status": "live"}

    @app.get("/api/v1/health/ready", tags=["health"])
    def ready() -> Response:
        maps = {}
        for name in ctx.store.list_maps():
            try:
                maps[name] = bool(ctx.registry.ready(name))
            except Exception:
                maps[name] = False
        ok = ctx.started and not ctx.draining
        return JSONResponse({"status": "ready" if ok else "not ready", "maps": maps}, status_code=200 if ok else 503)

    @app.get("/metrics", tags=["health"], include_in_schema=False)
    def metrics() -> Response:
        ctx.metrics.models_loaded.set(len(ctx.registry.loaded()))
        ctx.metrics.active_sessions.set(len(ctx.sessions))
        return Response(ctx.metrics.render(), media_type="text/plain; version=0.0.4")

    return app
