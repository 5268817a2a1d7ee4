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
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np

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


class TechniquePool(_Admission):
    """A technique's bounded pool of threads (in the server's process)."""

    def __init__(self, name: str, workers: int, queue_limit: int, initial_cost_ms: float | None = None):
        super().__init__(name, queue_limit, initial_cost_ms)
        self.executor = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=f"tech-{name}")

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
    worker with the fewest frames in flight. A worker that dies (its socket reaches EOF) fails only
    the frames it had (:class:`WorkerDied`) and is replaced at once; admission (``queue_limit``) is as
    for threads. The pool belongs to the event loop that started it."""

    def __init__(self, name: str, workers: int, queue_limit: int, data_dir: str, max_frame_bytes: int,
                 max_frame_pixels: int):
        super().__init__(name, queue_limit)
        self._n_workers = workers
        self._initargs = (str(data_dir), int(max_frame_bytes), int(max_frame_pixels))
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
                 max_frame_pixels: int = 0):
        self.workers = workers
        self.queue_limit = queue_limit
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
                                                             max_bytes, max_pixels)
                else:
                    self._pools[name] = TechniquePool(name, self.workers, self.queue_limit)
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
        return {n: {"cost_ms": p.cost_ms, "runs": p.runs, "rejected": p.rejected, "inflight": p.inflight}
                for n, p in self._pools.items()}

    def shutdown(self) -> None:
        for p in self._pools.values():
            p.shutdown()
        self.decode.shutdown(wait=False, cancel_futures=True)
