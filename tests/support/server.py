"""A real vprloc server (gRPC + HTTP on free loopback ports) running in a background thread."""
from __future__ import annotations

import asyncio
import threading
from pathlib import Path

import cv2

from service.app import ServiceContext
from service.config import Settings
from service.vpr.datasets import synthetic_route
from tests.support.waits import patience_s

FAST_PARAMS = {"region_drosonet": {"epochs": 8, "lr": 1e-2, "batch_size": 16}}


def encode_all(images, ext=".png") -> list[bytes]:
    return [cv2.imencode(ext, im)[1].tobytes() for im in images]


def build_map(data_dir: Path, name: str = "route", places: int = 40, seed: int = 0,
              techniques=("region_drosonet", "hog", "sad")):
    """A trained map of a synthetic route in a models store; returns (references, queries)."""
    from service.store import ModelsStore

    refs, queries = synthetic_route(places, seed=seed)
    store = ModelsStore(data_dir)
    info = store.create_version(name, [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))])
    params = {t: p for t, p in FAST_PARAMS.items() if t in techniques}  # (params of a technique not trained: refused)
    store.train_version(name, info.version, techniques=techniques, params=params, seed=seed)
    return refs, queries


class RunningServer:
    """``with RunningServer(settings) as srv:`` -> srv.grpc_target, srv.http_url, srv.ctx."""

    def __init__(self, settings: Settings, wait_ready: bool = True):
        self.settings = settings
        self.wait_ready = wait_ready
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.ctx: ServiceContext | None = None

    def call(self, coro, timeout: float | None = None):
        """Run ``coro`` on the server's loop and wait for its result; the outer bound is the tests'
        patience (``VPRLOC_TEST_PATIENCE_S``): a start that spawns worker processes on a loaded machine
        is slow, not stuck."""
        bound = patience_s() if timeout is None else timeout
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(bound)

    def __enter__(self) -> "RunningServer":
        self.thread.start()

        async def start():
            self.ctx = ServiceContext(self.settings)
            await self.ctx.start(grpc_port=0, http_port=0)
            if self.wait_ready:
                await self.ctx.wait_ready()  # the maps in the store are loaded: health says SERVING

        self.call(start())
        self.grpc_target = f"127.0.0.1:{self.ctx.grpc_port}"
        self.http_url = f"http://127.0.0.1:{self.ctx.http_port}"
        return self

    def stop(self) -> None:
        if self.ctx is not None and self.ctx.started:
            self.call(self.ctx.stop())

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(timeout=10)

    def create_key(self, scope: str = "robot") -> str:
        key, _ = self.ctx.keys.create(scope, f"test {scope}")
        return key
