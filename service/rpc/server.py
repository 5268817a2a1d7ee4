"""The gRPC server: the ``vprloc.v1.Localization`` servicer behind its interceptors, health and reflection.

- **Interceptors**: :class:`~service.rpc.errors.ErrorInterceptor` first (it answers every handler's
  and the key check's exception from :data:`service.errors.ERRORS`), then, with auth on,
  :class:`~service.rpc.auth.AuthInterceptor`; the servicer is :mod:`service.rpc.servicer`.
- **Health**: the standard ``grpc.health.v1`` service, overall and per map (service name
  ``vprloc.map.<map>``), plus reflection; overall NOT_SERVING until the served maps are loaded
  (:meth:`GrpcServer.set_serving`) and again from the start of a drain; keepalive, message-size limits and
  ``maximum_concurrent_rpcs`` from the settings.
- **Graceful shutdown** (:meth:`GrpcServer.stop`): health goes NOT_SERVING, streams stop reading,
  answer the frames they already accepted and end with UNAVAILABLE ("reconnect to resume"), then the
  server stops.
"""
from __future__ import annotations

import asyncio
import logging
from typing import Callable

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1.health import aio as health_aio
from grpc_reflection.v1alpha import reflection

from ..serving.localizer import Localizer
from .auth import AuthInterceptor
from .errors import ErrorInterceptor, method_kinds
from .gen.vprloc.v1 import localization_pb2 as pb
from .gen.vprloc.v1 import localization_pb2_grpc as pb_grpc
from .servicer import LocalizationServicer

log = logging.getLogger("vprloc.rpc")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["Localization"].full_name


def map_health_name(map_id: str) -> str:
    return f"vprloc.map.{map_id}"


class GrpcServer:
    """Owns the grpc.aio server, the health service and the servicer."""

    def __init__(self, settings, localizer: Localizer, verify=None, scope_allows=None,
                 maps: Callable[[], list] | None = None, tls=None):
        """``tls``: a :class:`service.tls.ServerTLS` (checked PEM material) to serve over TLS, mutual TLS
        when it carries a client CA; None: plaintext."""
        self.settings = settings
        self.localizer = localizer
        self.tls = tls
        interceptors: list[grpc.aio.ServerInterceptor] = []
        self.auth: AuthInterceptor | None = None
        lookups = 64  # calls waiting on key checks at most (AuthInterceptor.max_lookups)
        if settings.auth:
            if verify is None:
                raise ValueError("auth is on but no key verifier was given")
            self.auth = AuthInterceptor(verify, "robot", scope_allows, cache_s=settings.key_cache_s,
                                        verify_timeout_s=settings.key_check_timeout_s, max_lookups=lookups,
                                        max_open_calls=settings.max_open_rpcs,
                                        open_lifetime_s=settings.open_stream_lifetime_s,
                                        max_calls=settings.max_concurrent_rpcs)
            interceptors.append(self.auth)
        # The transport limit sits well above the frame limit, so an oversized frame gets a per-frame
        # TOO_LARGE answer and the stream goes on; only a message past twice the limit ends the stream.
        limit = 2 * settings.max_frame_bytes + 64 * 1024
        self.server = grpc.aio.server(
            # errors first: it answers the handlers' and the key check's exceptions from service.errors.ERRORS
            interceptors=[ErrorInterceptor(method_kinds(pb.DESCRIPTOR.services_by_name["Localization"])),
                          *interceptors],
            # the authenticated calls' share, the open methods' share (and as many refused open streams
            # reading their first message) and the calls waiting on a key check: the interceptor keeps
            # each within its own (so a key-less flood cannot take the robots' calls)
            maximum_concurrent_rpcs=settings.max_concurrent_rpcs + 2 * settings.max_open_rpcs + lookups,
            options=[
                ("grpc.max_receive_message_length", limit),
                ("grpc.max_send_message_length", 4 << 20),
                ("grpc.keepalive_time_ms", settings.keepalive_time_ms),
                ("grpc.keepalive_timeout_ms", settings.keepalive_timeout_ms),
                ("grpc.keepalive_permit_without_calls", 1),
                ("grpc.http2.min_ping_interval_without_data_ms", 5000),
                ("grpc.http2.max_pings_without_data", 0),
                # the port is this server's alone: with grpc's default SO_REUSEPORT a second server on
                # the same port would bind too and robots would reach either at random
                ("grpc.so_reuseport", 0),
            ],
        )
        self.servicer = LocalizationServicer(
            localizer, max_frame_age_ms=settings.max_frame_age_ms, auth=settings.auth,
            max_streams_per_key=settings.max_streams_per_key, stream_idle_s=settings.stream_idle_s,
            key_cache_s=settings.key_cache_s)
        pb_grpc.add_LocalizationServicer_to_server(self.servicer, self.server)
        self.health = health_aio.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        reflection.enable_server_reflection(
            (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
            self.server,
        )
        self._maps = maps or (lambda: [])
        self._health_task: asyncio.Task | None = None
        self.port: int | None = None

    def bind(self, host: str, port: int) -> int:
        """Bind the port (exclusively; over TLS when configured) without serving yet; returns the port.
        Raises ``OSError`` when it cannot be bound."""
        address = f"[{host}]:{port}" if ":" in host and not host.startswith("[") else f"{host}:{port}"
        try:
            if self.tls is None:
                bound = self.server.add_insecure_port(address)
            else:
                credentials = grpc.ssl_server_credentials(
                    [(self.tls.key_pem, self.tls.cert_pem)], root_certificates=self.tls.client_ca_pem,
                    require_client_auth=self.tls.mutual)
                bound = self.server.add_secure_port(address, credentials)
        except RuntimeError as exc:  # grpc: "Failed to bind to address ..."
            raise OSError(f"cannot bind gRPC to {address}") from exc
        if not bound:
            raise OSError(f"cannot bind gRPC to {address}")
        self.port = bound
        return bound

    async def start(self, host: str, port: int, serving: bool = True) -> int:
        """Serve; with ``serving=False`` the overall health stays NOT_SERVING until :meth:`set_serving`
        (a load balancer sends no robot before the maps are loaded)."""
        bound = self.port if self.port is not None else self.bind(host, port)
        await self.server.start()
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        await self.health.set("", status)
        await self.health.set(SERVICE_NAME, status)
        await self.refresh_map_health()
        self._health_task = asyncio.create_task(self._health_loop())
        log.info("gRPC listening on %s:%s%s", host, self.port,
                 "" if self.tls is None else " (mutual TLS)" if self.tls.mutual else " (TLS)")
        return bound

    async def set_serving(self) -> None:
        if not self.servicer.draining.is_set():
            await self.health.set("", health_pb2.HealthCheckResponse.SERVING)
            await self.health.set(SERVICE_NAME, health_pb2.HealthCheckResponse.SERVING)
            await self.refresh_map_health()

    async def refresh_map_health(self) -> None:
        registry = self.localizer.registry
        for map_id in self._maps():
            ready = False
            try:
                ready = bool(registry.ready(map_id))
            except Exception:  # a broken map is simply not ready
                ready = False
            status = health_pb2.HealthCheckResponse.SERVING if ready else health_pb2.HealthCheckResponse.NOT_SERVING
            await self.health.set(map_health_name(map_id), status)

    async def _health_loop(self) -> None:
        while True:
            await asyncio.sleep(5.0)
            try:
                await self.refresh_map_health()
            except Exception:
                log.exception("refreshing per-map health failed")

    async def stop(self, grace: float | None = None) -> None:
        """Graceful shutdown: NOT_SERVING, drain the streams, then stop."""
        grace = self.settings.shutdown_grace_s if grace is None else grace
        if self._health_task:
            self._health_task.cancel()
        await self.health.enter_graceful_shutdown()
        self.servicer.begin_drain()
        await self.server.stop(grace)
        if self.auth is not None:
            self.auth.close()
