"""Technique workers: bounded thread pools that score decoded frames, one pool per technique.

A frame's techniques run concurrently on their own pools, all reading the one decoded image, so a slow
technique (CoHOG, tens of ms) queues only behind other CoHOG work and never in front of another robot's
RegionDrosoNet frame. The numeric kernels (numba, OpenCV, torch) release the GIL, so threads give real
parallelism. Each pool admits at most ``queue_limit`` frames (running + waiting); one more fails at once
with :class:`Overloaded` instead of queueing without bound — A-MuSIC then carries on with the
techniques that did answer.

Each pool keeps an exponential moving average of its measured cost (ms per frame), which the
sessions' latency budgets use (thesis ch. 5.4: cost-aware technique selection).
"""
from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np


class Overloaded(RuntimeError):
    """The technique's pool is full; the frame is not scored by it."""


class TechniquePool:
    def __init__(self, name: str, workers: int, queue_limit: int, initial_cost_ms: float | None = None):
        self.name = name
        self.executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"tech-{name}")
        self.queue_limit = queue_limit
        self._inflight = 0
        self._lock = threading.Lock()
        self.cost_ms = initial_cost_ms
        self.runs = 0
        self.rejected = 0

    def _admit(self) -> None:
        with self._lock:
            if self._inflight >= self.queue_limit:
                self.rejected += 1
                raise Overloaded(f"{self.name}: {self._inflight} frames already queued")
            self._inflight += 1

    def _release(self, ms: float | None) -> None:
        with self._lock:
            self._inflight -= 1
            if ms is not None:
                self.runs += 1
                self.cost_ms = ms if self.cost_ms is None else 0.9 * self.cost_ms + 0.1 * ms

    async def run(self, fn: Callable[[], np.ndarray]) -> np.ndarray:
        self._admit()
        loop = asyncio.get_running_loop()
        ms: float | None = None

        def timed():
            t0 = time.perf_counter()
            out = fn()
            return out, (time.perf_counter() - t0) * 1e3

        try:
            out, ms = await loop.run_in_executor(self.executor, timed)
            return out
        finally:
            self._release(ms)

    @property
    def inflight(self) -> int:
        return self._inflight

    def shutdown(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)


class WorkerPools:
    """One :class:`TechniquePool` per technique name, created on first use."""

    def __init__(self, workers: int = 2, queue_limit: int = 64):
        self.workers = workers
        self.queue_limit = queue_limit
        self._pools: dict[str, TechniquePool] = {}
        self._lock = threading.Lock()
        self.decode = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="decode")

    def pool(self, name: str) -> TechniquePool:
        with self._lock:
            if name not in self._pools:
                self._pools[name] = TechniquePool(name, self.workers, self.queue_limit)
            return self._pools[name]

    def costs(self) -> dict[str, float]:
        return {n: p.cost_ms for n, p in self._pools.items() if p.cost_ms is not None}

    def seed_cost(self, name: str, ms: float) -> None:
        pool = self.pool(name)
        if pool.cost_ms is None:
            pool.cost_ms = ms

    def stats(self) -> dict[str, dict]:
        return {n: {"cost_ms": p.cost_ms, "runs": p.runs, "rejected": p.rejected, "inflight": p.inflight}
                for n, p in self._pools.items()}

    def shutdown(self) -> None:
        for p in self._pools.values():
            p.shutdown()
        self.decode.shutdown(wait=False, cancel_futures=True)
