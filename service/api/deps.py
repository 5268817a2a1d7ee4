"""Dependencies injected into the routers: the use cases' context, the server's state, the caller.

A route does its work through :mod:`service.ops` with the :data:`Ops` context (the models store, the
database, the defaults, the live sessions); :data:`Ctx` is the server's own state, for what only a
server has (upload limits and decoders, the key store, the sessions and metrics registries, readiness).

Auth is the gRPC side's: an API key sent as ``authorization: Bearer <key>``, verified by
:class:`service.auth.KeyStore` (once per request, from the headers, by
:class:`service.api.uploads.AuthBeforeBody`), with ordered scopes robot < operator < admin. Every route except
the liveness/readiness probes needs a key; :func:`require_scope` adds the scope a route needs.
With auth switched off (``--no-auth``, local experiments only) every caller is a local admin.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Protocol

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..auth import AUTH_DISABLED, KeyStore, Principal
from ..config import Settings
from ..db.models import Scope
from ..decoding import DecoderPool
from ..metrics import Metrics
from ..ops import OpsContext
from ..serving.sessions import SessionRegistry
from ..store import MapRegistry
from .uploads import PRINCIPAL_STATE, UploadLimits

class ServerState(Protocol):
    """What the routes read of the running server besides the use cases' context (the
    :class:`service.app.ServiceContext` has these; the routes reach the store and the database
    only through :data:`Ops`)."""

    settings: Settings
    keys: KeyStore
    upload_limits: UploadLimits
    decoders: DecoderPool
    registry: MapRegistry
    sessions: SessionRegistry
    metrics: Metrics
    started: bool
    draining: bool
    maps_ready: bool
    ops: OpsContext


bearer = HTTPBearer(auto_error=False, description="an API key: `authorization: Bearer vprloc_...`")


def get_ctx(request: Request) -> ServerState:
    """The running server's state (a :class:`service.app.ServiceContext`)."""
    return request.app.state.ctx


def get_ops(request: Request) -> OpsContext:
    """What the use cases work on (:class:`service.ops.OpsContext`)."""
    return request.app.state.ops


Ctx = Annotated[ServerState, Depends(get_ctx)]
Ops = Annotated[OpsContext, Depends(get_ops)]
_Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


def current_principal(request: Request, ctx: Ctx, credentials: _Credentials) -> Principal:
    """The verified caller; 401 without a valid, unrevoked key.

    :class:`~service.api.uploads.AuthBeforeBody` has already verified the key from the headers,
    before the body was read, and left the principal in the request's state; the check here is for
    an app mounted without that middleware."""
    if not ctx.settings.auth:
        return AUTH_DISABLED
    verified = getattr(request.state, PRINCIPAL_STATE, None)
    if verified is not None:
        return verified
    if credentials is None or credentials.scheme.lower() != "bearer" or not credentials.credentials:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing 'authorization: Bearer <key>' header",
                            headers={"WWW-Authenticate": "Bearer"})
    principal = ctx.keys.verify(credentials.credentials)
    if principal is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid or revoked API key",
                            headers={"WWW-Authenticate": "Bearer"})
    return principal


def require_scope(scope: Scope | str) -> Callable[..., Principal]:
    """A dependency: the caller, who must hold ``scope`` or a higher one (403 otherwise)."""
    required = Scope(scope)

    def dependency(principal: Annotated[Principal, Depends(current_principal)]) -> Principal:
        if not principal.allows(required):
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                f"this needs a key of scope '{required.value}' or higher; "
                                f"key {principal.prefix or '-'} has '{Scope(principal.scope).value}'")
        return principal

    return dependency


Reader = Annotated[Principal, Depends(require_scope(Scope.ROBOT))]
Operator = Annotated[Principal, Depends(require_scope(Scope.OPERATOR))]
Admin = Annotated[Principal, Depends(require_scope(Scope.ADMIN))]
