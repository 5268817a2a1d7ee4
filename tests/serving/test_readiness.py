"""Readiness for a load balancer: not ready (HTTP 503, gRPC NOT_SERVING) until the served maps are
loaded and warmed; ready after; a named map that never loads keeps the replica out of rotation."""
from __future__ import annotations

import grpc
import httpx
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.config import Settings
from service.store import ModelsStore
from service.vpr.datasets import synthetic_route
from tests.support.server import RunningServer, encode_all
from tests.support.waits import wait_for


def _grpc_status(target: str) -> int:
    with grpc.insecure_channel(target) as channel:
        return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=""), timeout=10).status


def build_map(data_dir, name="route", places=12):
    """A map of a synthetic route trained with HOG only (no network to fit)."""
    refs, _ = synthetic_route(places, seed=0)
    store = ModelsStore(data_dir)
    info = store.create_version(name, [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))])
    store.train_version(name, info.version, techniques=("hog",), seed=0)


def _wait(predicate):
    wait_for(predicate, "the awaited state never came", interval=0.05)


def test_ready_only_once_the_served_maps_are_loaded(tmp_path, monkeypatch):
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    build_map(tmp_path)
    settings = Settings(data_dir=tmp_path, serve_maps=("route", "nosuch"), version_watch_s=0.2)
    with RunningServer(settings, wait_ready=False) as srv:
        _wait(lambda: srv.ctx.preload_passes >= 2)  # "route" loaded, "nosuch" tried and tried again
        assert srv.ctx.maps_pending == ["nosuch"] and srv.ctx.registry.ready("route")
        ready = httpx.get(f"{srv.http_url}/api/v1/health/ready", timeout=10)
        assert ready.status_code == 503 and ready.json() == {"status": "loading maps"}
        assert httpx.get(f"{srv.http_url}/api/v1/health/live", timeout=10).status_code == 200
        assert _grpc_status(srv.grpc_target) == health_pb2.HealthCheckResponse.NOT_SERVING

    settings = Settings(data_dir=tmp_path, serve_maps=("route",))
    with RunningServer(settings) as srv:  # waits for readiness
        assert srv.ctx.registry.ready("route")
        assert httpx.get(f"{srv.http_url}/api/v1/health/ready", timeout=10).json() == {"status": "ready"}
        assert _grpc_status(srv.grpc_target) == health_pb2.HealthCheckResponse.SERVING


def test_by_default_every_map_with_a_ready_version_is_loaded_first(tmp_path, monkeypatch):
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    build_map(tmp_path)
    ModelsStore(tmp_path).create_version("untrained", [("a.png", _png()), ("b.png", _png())])
    with RunningServer(Settings(data_dir=tmp_path)) as srv:  # an untrained map does not hold readiness up
        assert srv.ctx.registry.ready("route") and not srv.ctx.registry.ready("untrained")
        assert srv.ctx.maps_ready and srv.ctx.maps_pending == []


def _png() -> bytes:
    import cv2
    import numpy as np

    return cv2.imencode(".png", np.full((32, 64), 90, np.uint8))[1].tobytes()
