"""FastAPI application: the control plane under ``/api/v1``, one router per domain.

``create_app(ctx)`` takes the running :class:`service.app.ServiceContext`, so HTTP and gRPC share one
models store, one map registry, one session registry and one metrics registry. Errors are answered
as ``{"detail": "..."}`` with a 4xx status: the store's errors map to 400/404/409, upload
rejections to 400/413, validation to 422.
"""
from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from ..store.models_store import (
    InvalidParameters,
    InvalidUpload,
    MapNotFound,
    StoreError,
    VersionConflict,
    VersionNotFound,
    VersionNotReady,
)
from .routers import evaluations, health, jobs, keys, maps, sessions
from .uploads import BodySizeLimit, UploadLimits, UploadRejected

API_PREFIX = "/api/v1"

#: HTTP status of each models-store error (anything else from the store is a server fault: 500).
STORE_ERROR_STATUS: dict[type[StoreError], int] = {
    MapNotFound: 404, VersionNotFound: 404, VersionNotReady: 409, VersionConflict: 409,
    InvalidUpload: 400, InvalidParameters: 400,
}


def create_app(ctx) -> FastAPI:
    """The HTTP API over ``ctx`` (upload limits from ``ctx.upload_limits`` or ``VPRLOC_UPLOAD_*``).
    The server adds the web dashboard to it (:func:`service.web.mount_dashboard`)."""
    app = FastAPI(title="vprloc", version="0.1.0",
                  description="Visual place recognition localization service: maps, training and evaluation "
                              "jobs, robot sessions. Every route but the health probes needs "
                              "`authorization: Bearer <API key>`.")
    app.state.ctx = ctx
    if getattr(ctx, "upload_limits", None) is None:
        ctx.upload_limits = UploadLimits()
    app.add_middleware(BodySizeLimit, max_bytes=ctx.upload_limits.max_body_bytes)

    @app.exception_handler(UploadRejected)
    async def upload_rejected(_: Request, exc: UploadRejected) -> JSONResponse:
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.exception_handler(StoreError)
    async def store_error(_: Request, exc: StoreError) -> JSONResponse:
        code = next((c for cls, c in STORE_ERROR_STATUS.items() if isinstance(exc, cls)), 500)
        return JSONResponse({"detail": str(exc)}, status_code=code)

    app.include_router(health.router)
    for router in (maps.router, jobs.router, evaluations.router, sessions.router, keys.router):
        app.include_router(router, prefix=API_PREFIX)
    return app
