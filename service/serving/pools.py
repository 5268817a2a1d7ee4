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
import multiprocessing
import os
import pickle
import socket
import struct
import threading
import time
import weakref
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ..vpr.candidates import Candidates
from . import technique_process
from .frames import FrameInput, check_deadline


class Overloaded(RuntimeError):
    """The technique's pool is full; the frame is not scored by it."""


class _Admission:
    """What every technique pool shares: a bound on frames in flight and a measured cost."""

    def __init__(self, name: str, queue_limit: int, initial_cost_ms: float | None = None):
        self.name = name
        self.queue_limit = queue_limit
        self._inflight = 0
        self._lock = threading.Lock()
        self.cost_ms = initial_cost_ms
        self.runs = 0
        self.rejected = 0
        self.batches = 0  # score_batch calls and the frames in them (dynamic batching)
        self.batched_frames = 0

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

    @property
    def inflight(self) -> int:
        return self._inflight


@dataclass(eq=False)
class _Item:
    """One frame waiting for a batch: its technique object (one map version's), its decoded image or
    the decode to run first, its deadline and how many candidates it wants (0: the whole vector)."""

    technique: Any
    image: np.ndarray | None
    prepare: Callable[[], np.ndarray] | None
    deadline: float | None
    keep: int
    future: asyncio.Future
    loop: asyncio.AbstractEventLoop
    queued: float = field(default_factory=time.perf_counter)


def _settle(future: asyncio.Future, result, exc) -> None:
    if not future.done():  # its caller may have gone (the stream ended)
        future.set_exception(exc) if exc is not None else future.set_result(result)


def _settle_all(done: list[tuple[asyncio.Future, Any, BaseException | None]]) -> None:
    for future, result, exc in done:
        _settle(future, result, exc)


class TechniquePool(_Admission):
    """A technique's bounded pool of threads (in the server's process).

    **Dynamic batching** (:meth:`score`, ``max_batch`` > 1, techniques whose ``batch_exact`` holds):
    frames of any robots waiting for the same technique object (the same map version) are scored
    together by ``Technique.score_batch``, which gives each frame exactly what scoring it alone
    gives, at a fraction of the cost per frame (RegionDrosoNet on this AVX2 CPU: 0.73 ms per query in
    a batch of 16 against 2.33 ms alone). A free worker thread takes every frame waiting, up to
    ``max_batch``, in arrival order; with ``max_batch_delay_us`` > 0 it first waits that long after the
    oldest frame's arrival for the batch to fill. Under load the frames queue while the workers are
    busy, so batches form without waiting. Each frame's deadline is checked when its batch is formed
    (a stale frame is neither decoded nor scored) and its decode runs in the batch's thread; one
    frame the decoder refuses fails alone. A batch smaller than the technique's measured crossover
    (:attr:`min_batch`) is scored frame by frame on the single-frame path, in the same thread.
    """

    def __init__(self, name: str, workers: int, queue_limit: int, initial_cost_ms: float | None = None,
                 max_batch: int = 1, max_batch_delay_us: int = 0):
        super().__init__(name, queue_limit, initial_cost_ms)
        self.workers = int(workers)
        self.executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"tech-{name}")
        self.max_batch = max(1, int(max_batch))
        self.max_batch_delay_s = max(0, int(max_batch_delay_us)) / 1e6
        #: per technique object, the smallest batch scored by score_batch (smaller ones frame by frame):
        #: measured when its map version is warmed up (technique_process.batch_crossover); default 8
        self.min_batch: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._queue: deque[_Item] = deque()
        self._ready = threading.Condition()
        self._draining = 0  # worker threads taking batches from the queue

    async def score(self, technique, image: np.ndarray | None = None, *,
                    prepare: Callable[[], np.ndarray] | None = None, deadline: float | None = None, keep: int = 0):
        """``technique``'s output for one frame (``image``, or ``prepare()``'s decode, run on the worker
        and not counted in the cost): its (N,) scores, or with ``keep`` > 0 its ``keep`` best places;
        batched with other robots' frames where the technique allows it (class docstring).
        :class:`FrameStale` if the frame's batch forms after ``deadline``."""
        if self.max_batch <= 1 or not getattr(technique, "batch_exact", False):
            def one(im: np.ndarray):
                return technique.score_candidates(im, keep) if keep > 0 else technique.score(im)

            if image is None:
                return await self.run(one, deadline=deadline, prepare=prepare)
            return await self.run(lambda: one(image), deadline=deadline)
        self._admit()
        loop = asyncio.get_running_loop()
        item = _Item(technique, image, prepare, deadline, keep, loop.create_future(), loop)
        with self._ready:
            self._queue.append(item)
            start = self._draining < self.workers
            if start:
                self._draining += 1
            else:
                self._ready.notify()
        if start:
            try:
                self.executor.submit(self._drain)
            except RuntimeError:  # shut down
                with self._ready:
                    self._draining -= 1
                raise
        return await item.future

    def _take(self) -> list[_Item] | None:
        """The next batch: the oldest waiting frame and those after it for the same technique object,
        up to ``max_batch`` (others stay queued, in order); None when nothing waits."""
        with self._ready:
            if not self._queue:
                self._draining -= 1
                return None
            if self.max_batch_delay_s > 0:
                until = self._queue[0].queued + self.max_batch_delay_s
                while len(self._queue) < self.max_batch and (wait := until - time.perf_counter()) > 0:
                    self._ready.wait(wait)
            first = self._queue[0].technique
            batch: list[_Item] = []
            others: list[_Item] = []
            while self._queue and len(batch) < self.max_batch:
                item = self._queue.popleft()
                (batch if item.technique is first else others).append(item)
            self._queue.extendleft(reversed(others))
            return batch

    def _drain(self) -> None:
        while (batch := self._take()) is not None:
            self._run_batch(batch)

    def _finish(self, item: _Item, result=None, exc: BaseException | None = None, ms: float | None = None) -> None:
        self._release(ms)
        item.loop.call_soon_threadsafe(_settle, item.future, result, exc)

    def _run_batch(self, batch: list[_Item]) -> None:
        images, live = [], []
        for item in batch:
            try:
                check_deadline(self.name, item.deadline)
                images.append(item.image if item.image is not None else item.prepare())  # type: ignore[misc]
                live.append(item)
            except BaseException as exc:  # noqa: BLE001 - stale or refused: this frame's answer alone
                self._finish(item, exc=exc)
        if not live:
            return
        technique = live[0].technique
        t0 = time.perf_counter()
        together = len(live) >= max(2, self.min_batch.get(technique, 8))  # else one by one costs less (measured)
        try:
            if not together:
                outs = [technique.score_candidates(im, item.keep) if item.keep > 0 else technique.score(im)
                        for im, item in zip(images, live)]
            else:
                scores = technique.score_batch(images)
                outs = [Candidates.from_vector(row, item.keep) if item.keep > 0 else row
                        for row, item in zip(scores, live)]
        except Exception as exc:  # noqa: BLE001 - the technique failed: every frame of the batch hears it
            for item in live:
                self._finish(item, exc=exc)
            return
        ms = (time.perf_counter() - t0) * 1e3 / len(live)
        if together:
            self.batches += 1
            self.batched_frames += len(live)
        by_loop: dict[asyncio.AbstractEventLoop, list] = {}
        for item, out in zip(live, outs):
            self._release(ms)
            by_loop.setdefault(item.loop, []).append((item.future, out, None))
        for loop, done in by_loop.items():  # one wake-up of the event loop per batch, not per frame
            loop.call_soon_threadsafe(_settle_all, done)

    async def run(self, fn: Callable, deadline: float | None = None, prepare: Callable | None = None) -> np.ndarray:
        """``fn()`` on a worker thread, or ``fn(prepare())`` with ``prepare`` (a decode) run first and
        not counted in the measured cost; :class:`FrameStale` without running either if the thread
        only gets to it after ``deadline``."""
        self._admit()
        loop = asyncio.get_running_loop()
        ms: float | None = None

        def timed():
            check_deadline(self.name, deadline)
            args = (prepare(),) if prepare is not None else ()
            t0 = time.perf_counter()
            out = fn(*args)
            return out, (time.perf_counter() - t0) * 1e3

        try:
            out, ms = await loop.run_in_executor(self.executor, timed)
            return out
        finally:
            self._release(ms)

    def shutdown(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)


class WorkerDied(RuntimeError):
    """The technique worker process that had the frame died before answering."""


class _WorkerProcess:
    """One spawned worker and the parent's end of its socket (read and written on the event loop)."""

    def __init__(self, proc, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.proc = proc
        self.reader = reader
        self.writer = writer
        self.pending: dict[int, asyncio.Future] = {}
        self.alive = True
        self.read_task: asyncio.Task | None = None


class ProcessTechniquePool(_Admission):
    """A technique's pool of worker *processes* (spawned), for techniques whose per-frame cost should
    not share the server's GIL: the frame's encoded bytes go to a worker, which decodes it, loads the
    map version's artifact from the models store on first use (:mod:`service.serving.technique_process`) and
    returns the scores with its own measured cost.

    Each worker has one socket to this process, read and written by the event loop itself:
    length-prefixed pickled requests ``(id, op, args)`` one way and ``(id, ok, value)`` answers the
    other (``multiprocessing.Connection``'s framing, which the worker uses as is). There is no feeder
    or result thread, so a frame costs the server one write and one read on the loop (about half of
    ``ProcessPoolExecutor``'s CPU per frame: x2.2 less in ``benchmarks/worker_ipc.py``). A frame goes to the
    worker with the fewest frames in flight; a worker scores the frames waiting on its socket
    together (up to ``max_batch``, :func:`service.serving.technique_process.main`). A worker that
    dies (its socket reaches EOF) fails only the frames it had (:class:`WorkerDied`) and is
    replaced at once; admission (``queue_limit``) is as for threads. The pool belongs to the event
    loop that started it."""

    def __init__(self, name: str, workers: int, queue_limit: int, data_dir: str, max_frame_bytes: int,
                 max_frame_pixels: int, max_batch: int = 1):
        super().__init__(name, queue_limit)
        self._n_workers = workers
        self._initargs = (str(data_dir), int(max_frame_bytes), int(max_frame_pixels), max(1, int(max_batch)))
        self._workers: list[_WorkerProcess] = []
        self._next_id = 0
        self._closed = False
        self._starting = asyncio.Lock()  # start() runs once however many callers race it
        self.restarts = 0

    # -- workers ---------------------------------------------------------------------------------
    async def _spawn(self) -> _WorkerProcess:
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)  # a socketpair on POSIX
        proc = ctx.Process(target=technique_process.main, args=(child, *self._initargs), daemon=True,
                           name=f"vprloc-{self.name}")
        proc.start()
        child.close()
        sock = socket.socket(fileno=os.dup(parent.fileno()))
        parent.close()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        reader, writer = await asyncio.open_unix_connection(sock=sock, limit=1 << 20)
        worker = _WorkerProcess(proc, reader, writer)
        worker.read_task = asyncio.create_task(self._read_answers(worker))
        return worker

    async def _read_answers(self, worker: _WorkerProcess) -> None:
        try:
            while True:
                (size,) = struct.unpack("!i", await worker.reader.readexactly(4))
                if size == -1:
                    (size,) = struct.unpack("!Q", await worker.reader.readexactly(8))
                req_id, ok, value = pickle.loads(await worker.reader.readexactly(size))
                future = worker.pending.pop(req_id, None)
                if future is not None and not future.done():
                    future.set_result(value) if ok else future.set_exception(value)
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass  # EOF: the worker exited or was killed
        finally:
            await self._lost(worker)

    async def _lost(self, worker: _WorkerProcess) -> None:
        worker.alive = False
        worker.writer.close()
        pid = worker.proc.pid
        for future in worker.pending.values():
            if not future.done():
                future.set_exception(WorkerDied(f"{self.name}: worker process {pid} died"))
        worker.pending.clear()
        if self._closed or worker not in self._workers:
            return
        self.restarts += 1
        await asyncio.get_running_loop().run_in_executor(None, worker.proc.join, 5)
        replacement = await self._spawn()
        self._workers[self._workers.index(worker)] = replacement

    def pids(self) -> list[int]:
        """Process ids of the live workers."""
        return [w.proc.pid for w in self._workers if w.alive]

    async def _request(self, worker: _WorkerProcess | None, op: str, *args):
        if self._closed:
            raise RuntimeError(f"{self.name}: the worker pool is shut down")
        if worker is None:
            if not self._workers:
                await self.start()
            live = [w for w in self._workers if w.alive]
            if not live:
                raise WorkerDied(f"{self.name}: no live worker process (being replaced)")
            worker = min(live, key=lambda w: len(w.pending))
        self._next_id += 1
        req_id = self._next_id
        payload = pickle.dumps((req_id, op, args), protocol=pickle.HIGHEST_PROTOCOL)
        future = asyncio.get_running_loop().create_future()
        worker.pending[req_id] = future
        if len(payload) > 0x7FFFFFFF:
            worker.writer.write(struct.pack("!iQ", -1, len(payload)))
        else:
            worker.writer.write(struct.pack("!i", len(payload)))
        worker.writer.write(payload)
        try:
            return await future
        finally:
            worker.pending.pop(req_id, None)

    # -- the pool's interface --------------------------------------------------------------------
    async def run_frame(self, map_id: str, version: int, frame: FrameInput, candidates: int = 0):
        """Scores of one frame with this technique (its ``candidates`` best places when > 0)."""
        self._admit()
        ms: float | None = None
        try:
            out, ms = await self._request(None, "score", map_id, version, self.name, frame.seq, frame.encoded,
                                          frame.raw, frame.deadline, candidates)
            return out
        finally:
            self._release(ms)

    async def start(self) -> None:
        """Spawn every worker now and wait until each has imported the engine (once)."""
        async with self._starting:
            if self._workers:
                return
            workers = [await self._spawn() for _ in range(self._n_workers)]
            await asyncio.gather(*(self._request(w, "ready") for w in workers))
            self._workers = workers

    async def warm(self, map_id: str, version: int) -> None:
        """Load the version in every worker and seed the cost."""
        if not self._workers:
            await self.start()
        costs = await asyncio.gather(*(self._request(w, "warm", map_id, version, self.name)
                                       for w in self._workers if w.alive))
        if self.cost_ms is None and costs:
            self.cost_ms = float(np.median(costs))

    def shutdown(self) -> list[int | None]:
        """Shut every worker's socket (a worker exits at EOF) and reap the processes; returns their
        exit codes (0: exited by itself; negative: killed after 5 s)."""
        self._closed = True
        for w in self._workers:
            if w.read_task is not None:
                w.read_task.cancel()
            sock = w.writer.get_extra_info("socket")
            try:  # now: closing the transport would only take effect on the event loop's next turn
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass  # already closed (the worker died)
            w.writer.close()
        codes = []
        for w in self._workers:
            w.proc.join(timeout=5)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(timeout=5)
            codes.append(w.proc.exitcode)
        self._workers = []
        return codes


class WorkerPools:
    """One :class:`TechniquePool` per technique name, created on first use; the techniques named in
    ``process_techniques`` get a :class:`ProcessTechniquePool` of ``processes`` workers instead."""

    def __init__(self, workers: int = 2, queue_limit: int = 64, process_techniques: tuple[str, ...] = (),
                 processes: int = 2, data_dir: str | None = None, max_frame_bytes: int = 0,
                 max_frame_pixels: int = 0, max_batch: int = 1, max_batch_delay_us: int = 0):
        self.workers = workers
        self.queue_limit = queue_limit
        self.max_batch = max(1, int(max_batch))
        self.max_batch_delay_us = max(0, int(max_batch_delay_us))
        self.process_techniques = frozenset(process_techniques)
        if self.process_techniques and data_dir is None:
            raise ValueError("technique worker processes need the models store's data dir")
        self._process_args = (processes, str(data_dir or ""), max_frame_bytes, max_frame_pixels)
        self._pools: dict[str, TechniquePool | ProcessTechniquePool] = {}
        self._lock = threading.Lock()
        self.decode = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="decode")

    async def start_processes(self) -> None:
        """Spawn every technique worker process now (each imports the engine, ~1-2 s), not at a
        robot's first frame."""
        for name in sorted(self.process_techniques):
            await self.process_pool(name).start()

    def remote(self, name: str) -> bool:
        """Does this technique run in worker processes (and decode the frame there)?"""
        return name in self.process_techniques

    def pool(self, name: str) -> TechniquePool | ProcessTechniquePool:
        with self._lock:
            if name not in self._pools:
                if name in self.process_techniques:
                    processes, data_dir, max_bytes, max_pixels = self._process_args
                    self._pools[name] = ProcessTechniquePool(name, processes, self.queue_limit, data_dir,
                                                             max_bytes, max_pixels, self.max_batch)
                else:
                    self._pools[name] = TechniquePool(name, self.workers, self.queue_limit,
                                                      max_batch=self.max_batch,
                                                      max_batch_delay_us=self.max_batch_delay_us)
            return self._pools[name]

    def process_pool(self, name: str) -> ProcessTechniquePool:
        """The worker-process pool of a technique in ``process_techniques``."""
        pool = self.pool(name)
        if not isinstance(pool, ProcessTechniquePool):
            raise ValueError(f"{name} is not scored in worker processes")
        return pool

    def thread_pool(self, name: str) -> TechniquePool:
        """The thread pool of a technique scored in this process."""
        pool = self.pool(name)
        if not isinstance(pool, TechniquePool):
            raise ValueError(f"{name} is scored in worker processes")
        return pool

    def costs(self) -> dict[str, float]:
        return {n: p.cost_ms for n, p in self._pools.items() if p.cost_ms is not None}

    def seed_cost(self, name: str, ms: float) -> None:
        pool = self.pool(name)
        if pool.cost_ms is None:
            pool.cost_ms = ms

    def stats(self) -> dict[str, dict]:
        return {n: {"cost_ms": p.cost_ms, "runs": p.runs, "rejected": p.rejected, "inflight": p.inflight,
                    "batches": p.batches, "batched_frames": p.batched_frames}
                for n, p in self._pools.items()}

    def shutdown(self) -> None:
        for p in self._pools.values():
            p.shutdown()
        self.decode.shutdown(wait=False, cancel_futures=True)
