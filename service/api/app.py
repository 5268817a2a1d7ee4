"""FastAPI application: the control plane under ``/api/v1``, one router per domain.

``create_app(ctx)`` takes the running :class:`service.app.ServiceContext`, so HTTP and gRPC share one
models store, one map registry, one session registry and one metrics registry.

Errors are answered as ``{"detail": "..."}``, from the one table :data:`service.errors.ERRORS`
that the gRPC server uses too: the store's errors are 400/404/409, upload rejections 400/413,
validation 422. A server fault (a damaged model file, the database unavailable, anything the table
does not list) is 500 or 503 with ``"error_id"`` in the body and the ``x-vprloc-error-id`` header;
its details are in the server's log under that id, never in the answer.

Before a route runs, two ASGI middlewares check the request from its headers alone:
:class:`~service.api.uploads.AuthBeforeBody` (the API key, 401/403) and
:class:`~service.api.uploads.BodySizeLimit` (413).
"""
from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .. import errors
from .routers import evaluations, health, jobs, keys, maps, sessions
from .uploads import AuthBeforeBody, BodySizeLimit, UploadLimits

API_PREFIX = "/api/v1"


def error_response(answer: errors.Answer) -> JSONResponse:
    """The JSON answer to a failure: ``{"detail": ...}`` (and ``"error_id"`` for a server fault)."""
    if answer.error_id is None:
        return JSONResponse({"detail": answer.message}, status_code=answer.http)
    return JSONResponse({"detail": answer.message, "error_id": answer.error_id}, status_code=answer.http,
                        headers={errors.ERROR_ID_KEY: answer.error_id})


class UnexpectedErrors:
    """ASGI middleware: an exception no handler answered becomes the table's 500 with an error id.

    (Starlette's own last resort answers a bare "Internal Server Error" and logs without an id.)
    An exception after the answer started can only be logged; the connection is then cut."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:  # noqa: BLE001 - the last resort: every exception gets an answer
            answer = errors.answer(exc, f"{scope.get('method')} {scope.get('path')}")
            if not started:
                await error_response(answer)(scope, receive, send)


def create_app(ctx) -> FastAPI:
    """The HTTP API over ``ctx`` (upload limits from ``ctx.upload_limits`` or ``VPRLOC_UPLOAD_*``).
    The server adds the web dashboard to it (:func:`service.web.mount_dashboard`)."""
    app = FastAPI(title="vprloc", version="0.1.0",
                  description="Visual place recognition localization service: maps, training and evaluation "
                              "jobs, robot sessions. Every route but the health probes needs "
                              "`authorization: Bearer <API key>`. A server fault is answered with an "
                              "`error_id` that finds its details in the server's log.")
    app.state.ctx = ctx
    app.state.ops = ctx.ops  # what the routes' use cases work on (service.ops)
    if getattr(ctx, "upload_limits", None) is None:
        ctx.upload_limits = UploadLimits()
    # A middleware added later runs first: the catch-all, then the key, then the body size.
    app.add_middleware(BodySizeLimit, max_bytes=ctx.upload_limits.max_body_bytes)
    app.add_middleware(AuthBeforeBody, verify=ctx.keys.verify, enabled=bool(ctx.settings.auth),
                       timeout_s=getattr(ctx.settings, "key_check_timeout_s", 3.0))
    app.add_middleware(UnexpectedErrors)

    async def mapped_error(request: Request, exc: Exception) -> JSONResponse:
        return error_response(errors.answer(exc, f"{request.method} {request.url.path}"))

    for exc_type in errors.ERRORS:
        app.add_exception_handler(exc_type, mapped_error)

    include_routes(app)
    return app


#: Every router of the API and the prefix it is mounted under (the health probes and ``/metrics``
#: name their own paths).
ROUTERS = ((health.router, ""), (maps.router, API_PREFIX), (jobs.router, API_PREFIX),
           (evaluations.router, API_PREFIX), (sessions.router, API_PREFIX), (keys.router, API_PREFIX))


def include_routes(app: FastAPI) -> None:
    """Add every route of the API (:data:`ROUTERS`) to ``app``."""
    for router, prefix in ROUTERS:
        app.include_router(router, prefix=prefix)
