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
    def __init__(self, name: str, workers: int, queue_limit: int, initial_cost_ms: float | None = None,
                 executor=None):
        self.name = name
        self.executor = executor or ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"tech-{name}")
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


class ProcessTechniquePool(TechniquePool):
    """A technique's pool of worker *processes* (spawned), for techniques whose per-frame cost should
    not share the server's GIL: the frame's encoded bytes go to a worker, which decodes it, loads the
    map version's artifact from the models store on first use (:mod:`service.score_worker`) and
    returns the scores with its own measured cost. A worker that dies breaks only the frames it had:
    the pool is rebuilt for the next frame. Admission (``queue_limit``) is as for threads."""

    def __init__(self, name: str, workers: int, queue_limit: int, data_dir: str, max_frame_bytes: int,
                 max_frame_pixels: int):
        self._workers = workers
        self._initargs = (str(data_dir), int(max_frame_bytes), int(max_frame_pixels))
        self.restarts = 0
        super().__init__(name, workers, queue_limit, executor=self._new_executor())

    def _new_executor(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        from . import score_worker

        return ProcessPoolExecutor(max_workers=self._workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=score_worker.init, initargs=self._initargs)

    async def _call(self, fn, *args):
        from concurrent.futures.process import BrokenProcessPool

        executor = self.executor
        try:
            return await asyncio.get_running_loop().run_in_executor(executor, fn, *args)
        except BrokenProcessPool:
            with self._lock:
                if self.executor is executor:  # the first frame to see it rebuilds the pool
                    self.restarts += 1
                    self.executor = self._new_executor()
            raise

    async def run_frame(self, map_id: str, version: int, frame) -> np.ndarray:
        """Scores of one frame (a :class:`service.localizer.FrameInput`) with this technique."""
        from . import score_worker

        self._admit()
        ms: float | None = None
        try:
            out, ms = await self._call(score_worker.score, map_id, version, self.name, frame.seq, frame.encoded,
                                       frame.raw)
            return out
        finally:
            self._release(ms)

    async def start(self) -> None:
        """Spawn every worker now (one start-up task each)."""
        from . import score_worker

        await asyncio.gather(*(self._call(score_worker.ready) for _ in range(self._workers)))

    async def warm(self, map_id: str, version: int) -> None:
        """Load the version in every worker (one warm-up task each; they overlap, so each worker
        takes one) and seed the cost."""
        from . import score_worker

        costs = await asyncio.gather(*(self._call(score_worker.warm, map_id, version, self.name)
                                       for _ in range(self._workers)))
        if self.cost_ms is None:
            self.cost_ms = float(np.median(costs))


class WorkerPools:
    """One :class:`TechniquePool` per technique name, created on first use; the techniques named in
    ``process_techniques`` get a :class:`ProcessTechniquePool` of ``processes`` workers instead."""

    def __init__(self, workers: int = 2, queue_limit: int = 64, process_techniques: tuple[str, ...] = (),
                 processes: int = 2, data_dir: str | None = None, max_frame_bytes: int = 0,
                 max_frame_pixels: int = 0):
        self.workers = workers
        self.queue_limit = queue_limit
        self.process_techniques = frozenset(process_techniques)
        if self.process_techniques and data_dir is None:
            raise ValueError("technique worker processes need the models store's data dir")
        self._process_args = (processes, data_dir, max_frame_bytes, max_frame_pixels)
        self._pools: dict[str, TechniquePool] = {}
        self._lock = threading.Lock()
        self.decode = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="decode")

    async def start_processes(self) -> None:
        """Spawn every technique worker process now (each imports the engine, ~1-2 s), not at a
        robot's first frame."""
        for name in sorted(self.process_techniques):
            await self.pool(name).start()

    def remote(self, name: str) -> bool:
        """Does this technique run in worker processes (and decode the frame there)?"""
        return name in self.process_techniques

    def pool(self, name: str) -> TechniquePool:
        with self._lock:
            if name not in self._pools:
                if name in self.process_techniques:
                    processes, data_dir, max_bytes, max_pixels = self._process_args
                    self._pools[name] = ProcessTechniquePool(name, processes, self.queue_limit, data_dir,
                                                             max_bytes, max_pixels)
                else:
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
