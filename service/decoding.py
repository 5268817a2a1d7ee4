"""Decodes of untrusted images that can be stopped: a small pool of decoder processes, each decode
under a CPU deadline, with a bound on the processes one API key holds.

The header pass (:func:`service.vpr.images.read_header` / :func:`~service.vpr.images.check_header`)
bounds what a decode may allocate and how many passes a JPEG's entropy decoder makes, before any
pixel exists. What it cannot bound exactly is the CPU a decoder spends on a legal file, so every
decode whose declared work (pixels x scans x the format's weight, :func:`declared_work`) is above
``inline_work`` runs here instead of in the server's threads:

- a :class:`DecoderPool` keeps ``processes`` spawned processes (they import only the algorithm
  library); a decode is sent to one with the bytes, the needs and the pixel limit, and answered
  with the arrays (or the decoder's one-line refusal);
- while it runs, its driver thread reads the process's CPU time (``/proc/<pid>/stat``) every 10 ms:
  past ``cpu_seconds`` the process is killed (SIGKILL) and replaced, and the caller gets
  :class:`DecodeTimeout`; a wall-clock bound of 10 x that (at least 10 s) stands behind it for a
  machine so loaded that the decoder gets no CPU, and ``RLIMIT_CPU`` behind both;
- each process runs under ``RLIMIT_DATA`` of its size after start plus the decode budget
  (:data:`service.vpr.images.DECODE_BYTES_PER_PIXEL` x the largest pixel limit) and 64 MB, so a
  decoder that allocates past what the header pass allowed fails its allocation (refused) instead of
  growing;
- a key runs at most ``per_key`` decodes at once; its further decodes wait in its own queue
  (at most ``queued_per_key``; past that :class:`DecoderBusy` at once) and the next free process
  takes, among the keys below their bound, the waiting decode of the key served longest ago (its
  oldest). A key sending stuck decodes thus waits for its own deadlines, and another key's decode
  goes ahead of that key's next one: it gets a process within one deadline (and a replacement's start).

Callers in threads use :meth:`DecoderPool.decode_for`, callers on an event loop
:meth:`DecoderPool.decode_for_async` (no thread is held while a decode waits). Decodes at or below
``inline_work`` (a VGA frame, 1080p once) run where the caller is: the header pass bounds their CPU
by inline_work x the costliest format's CPU per unit of work, measured (benchmarks/inline_decode_bound.py,
AMD EPYC, 2 cores, load ~20) at 0.45-0.6 s for the default 8 M (a 16-bit BGRA LZW TIFF; a PNG ~0.3 s; a 1080p
JPEG of noise at q100 ~80 ms, a VGA one ~12 ms). A smaller ``decode_inline_work`` tightens that bound linearly.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import multiprocessing
import os
import pickle
import resource
import signal
import threading
import time
from collections import deque
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .heap import freeze_startup_heap
from .vpr import images
from .vpr.images import ImageError, ImageInput, ImageTooLarge

log = logging.getLogger(__name__)

_TICKS = os.sysconf("SC_CLK_TCK")
_POLL_S = 0.01


class DecodeTimeout(ImageTooLarge):
    """The decode used more CPU than the deadline allows: its process was killed and replaced."""


class DecoderBusy(ImageError):
    """The key already has as many decodes waiting as it may queue (or one waited past its time)."""


#: CPU per declared pixel of a format's decoder relative to a JPEG scan's, where it is well above it
#: (benchmarks/inline_decode_bound.py: noise at 8 M pixels, full decode, thread CPU on an AMD EPYC
#: at load ~20, two runs: lossy WebP 1112-1145 ms against 312-378 ms for a 4:4:4 q100 JPEG; every other
#: format and depth at most ~1.3x the JPEG: 16-bit BGRA PNG 300-334 ms, 16-bit BGRA LZW TIFF 382-443 ms,
#: lossless WebP 214-221 ms).
#: WebP is weighted as a whole (lossy or not), which only sends a lossless one to the pool sooner.
DECODE_WEIGHT: dict[str, int] = {"WEBP": 4}


def declared_work(header: images.Header) -> int:
    """What a decode costs as its header declares it, in JPEG-scan pixels: pixels x scans x the format's
    weight (:data:`DECODE_WEIGHT`). At most ``inline_work`` of it runs in the caller's thread, so an
    inline decode's CPU is bounded by inline_work x the costliest format's CPU per unit (measured
    above: ~55-75 ns here, 0.45-0.6 s at the default 8 M)."""
    return header.pixels * header.scans * DECODE_WEIGHT.get(header.fmt, 1)


def is_heavy(data: bytes, inline_work: int) -> bool:
    """Does decoding ``data`` declare more work (:func:`declared_work`) than ``inline_work``? False
    for bytes whose header cannot be read (the caller's own decode refuses them in one line)."""
    try:
        header = images.read_header(data)
    except ImageError:
        return False
    return declared_work(header) > inline_work


# ----------------------------------------------------------------------------- the decoder process

def _child(conn, memory_bytes: int) -> None:
    """A decoder process: decode requests until EOF, each answered ("ok", arrays) or ("err", kind,
    message)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server's Ctrl-C is the server's
    if memory_bytes > 0:
        _limit_data(memory_bytes)
    freeze_startup_heap()  # full collections walk only what decoding makes (service.heap)
    conn.send_bytes(b"ready")  # imported: decodes from here on are timed from their own start
    while True:
        try:
            request = conn.recv_bytes()
        except (EOFError, OSError):
            return
        data, needs, what, max_pixels = pickle.loads(request)
        try:
            out = images.decode_for(data, needs, what, max_pixels)
            arrays: list = []  # distinct arrays (techniques sharing a scale share one), sent raw after the answer
            index = {key: _index_of(arrays, image) for key, image in out.items()}
            answer: tuple = ("ok", index, [(a.shape, a.dtype.str) for a in arrays])
        except ImageTooLarge as exc:
            answer = ("err", "too_large", str(exc))
        except ImageError as exc:
            answer = ("err", "invalid", str(exc))
        except MemoryError:
            answer = ("err", "too_large", f"{what}: decoding needs more memory than a decode may take")
        conn.send_bytes(pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL))
        if answer[0] == "ok":
            for array in arrays:  # the pixels straight from the array: no pickled copy on either side
                _write_all(conn.fileno(), array.data.cast("B"))


def _index_of(arrays: list, image) -> int:
    for i, a in enumerate(arrays):
        if a is image:
            return i
    arrays.append(np.ascontiguousarray(image))
    return len(arrays) - 1


def _write_all(fd: int, view: memoryview) -> None:
    while view:
        view = view[os.write(fd, view):]


def _read_into(fd: int, view: memoryview) -> None:
    while view:
        n = os.readv(fd, [view])
        if n == 0:
            raise EOFError("decoder process closed its end")
        view = view[n:]


def _limit_data(memory_bytes: int) -> None:
    """RLIMIT_DATA at this process's data segment now plus ``memory_bytes``."""
    try:
        with open("/proc/self/status") as fh:
            vm_data = next(int(line.split()[1]) << 10 for line in fh if line.startswith("VmData:"))
        limit = vm_data + memory_bytes
        resource.setrlimit(resource.RLIMIT_DATA, (limit, limit))
    except (OSError, ValueError, StopIteration):  # pragma: no cover - not Linux
        pass


def _cpu_seconds(pid: int) -> float:
    """User + system CPU of a process, from /proc/<pid>/stat (fields 14 and 15)."""
    with open(f"/proc/{pid}/stat", "rb") as fh:
        fields = fh.read().rsplit(b")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS


# ----------------------------------------------------------------------------- the pool

@dataclass(eq=False)
class _Job:
    key: Hashable
    payload: bytes
    what: str
    future: concurrent.futures.Future = field(default_factory=concurrent.futures.Future)


class _Slot:
    """One decoder process and the thread that drives it."""

    def __init__(self) -> None:
        self.proc: Any = None
        self.conn: Any = None
        self.starting: Any = None  # a process spawned but not ready yet (close() ends it)


class DecoderPool:
    """See the module docstring. ``memory_bytes``: what a decode may allocate in its process (0: no
    limit)."""

    def __init__(self, processes: int = 2, cpu_seconds: float = 2.0, per_key: int = 1, queued_per_key: int = 4,
                 memory_bytes: int = 0, inline_work: int = 8_000_000):
        if processes < 1 or per_key < 1 or queued_per_key < 0 or cpu_seconds <= 0:
            raise ValueError("decoder pool: processes and per_key at least 1, cpu_seconds above 0")
        self.processes = processes
        self.cpu_seconds = float(cpu_seconds)
        self.per_key = per_key
        self.queued_per_key = queued_per_key
        self.memory_bytes = int(memory_bytes)
        self.inline_work = int(inline_work)
        self._ctx = multiprocessing.get_context("spawn")
        self._cond = threading.Condition()
        self._queue: deque[_Job] = deque()
        self._running: dict[Hashable, int] = {}
        self._queued: dict[Hashable, int] = {}
        self._last_served: dict[Hashable, int] = {}  # key -> when its last decode was dispatched
        self._dispatched = 0
        self._closed = False
        self._slots = [_Slot() for _ in range(processes)]
        self._threads: list[threading.Thread] = []
        # what the pool did (tests, metrics): decodes run, killed at the deadline, most held by one key
        self.decodes = 0
        self.killed = 0
        self.peak_per_key = 0

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> "DecoderPool":
        """Start the driver threads; each spawns its process (the engine's import, ~1 s) at once."""
        with self._cond:
            if self._threads:
                return self
            self._threads = [threading.Thread(target=self._drive, args=(slot,), daemon=True,
                                              name=f"decoder-{i}") for i, slot in enumerate(self._slots)]
        for thread in self._threads:
            thread.start()
        return self

    def close(self) -> None:
        with self._cond:
            self._closed = True
            for job in self._queue:
                job.future.cancel()
            self._queue.clear()
            self._cond.notify_all()
        for slot in self._slots:
            starting = slot.starting
            if starting is not None and starting.is_alive():
                starting.kill()  # still importing: its driver stops waiting for "ready" (not 10 s per thread)
            self._stop(slot, kill=False)
        for thread in self._threads:
            thread.join(10)

    def pids(self) -> list[int]:
        return [slot.proc.pid for slot in self._slots if slot.proc is not None and slot.proc.is_alive()]

    # -- decoding ------------------------------------------------------------------------------
    def heavy(self, data: bytes) -> bool:
        """Is this decode one for the pool (declared work above ``inline_work``, the pool started and
        not closed)? A pool that is not running leaves every decode to its caller's thread."""
        return bool(self._threads) and not self._closed and is_heavy(data, self.inline_work)

    def submit(self, data: bytes, needs: Mapping[Any, ImageInput | None], what: str, max_pixels: int,
               key: Hashable) -> concurrent.futures.Future:
        """Queue a decode for ``key``; the future holds the arrays (:func:`service.vpr.images.decode_for`)
        or raises its :class:`~service.vpr.images.ImageError`."""
        job = _Job(key, pickle.dumps((data, dict(needs), what, max_pixels), protocol=pickle.HIGHEST_PROTOCOL), what)
        with self._cond:
            if self._closed:
                raise DecoderBusy(f"{what}: the decoders are shut down")
            if not self._threads:
                raise RuntimeError("decoder pool not started")
            if self._queued.get(key, 0) >= self.queued_per_key + self.per_key:
                raise DecoderBusy(f"{what}: this key already has {self._queued[key]} images decoding or waiting "
                                  f"(at most {self.queued_per_key + self.per_key}); not decoded")
            self._queued[key] = self._queued.get(key, 0) + 1
            self._queue.append(job)
            self._cond.notify_all()
        return job.future

    def decode_for(self, data: bytes, needs: Mapping[Any, ImageInput | None], what: str, max_pixels: int,
                   key: Hashable, wait_s: float | None = None) -> dict:
        """The arrays of :func:`service.vpr.images.decode_for`, decoded in a decoder process; a decode
        still waiting for a process after ``wait_s`` is withdrawn (:class:`DecoderBusy`)."""
        future = self.submit(data, needs, what, max_pixels, key)
        try:
            return future.result(wait_s)
        except concurrent.futures.TimeoutError:
            if future.cancel():
                raise DecoderBusy(f"{what}: waited {wait_s:.1f} s for a decoder; not decoded") from None
            return future.result()

    async def decode_for_async(self, data: bytes, needs: Mapping[Any, ImageInput | None], what: str,
                               max_pixels: int, key: Hashable, wait_s: float | None = None) -> dict:
        """:meth:`decode_for` for a caller on an event loop: no thread waits for it."""
        future = self.submit(data, needs, what, max_pixels, key)
        wrapped = asyncio.wrap_future(future)
        try:
            return await asyncio.wait_for(asyncio.shield(wrapped), wait_s)
        except asyncio.TimeoutError:
            if future.cancel():
                raise DecoderBusy(f"{what}: waited {wait_s:.1f} s for a decoder; not decoded") from None
            return await wrapped

    # -- the driver threads --------------------------------------------------------------------
    def _next(self) -> _Job | None:
        """The next decode to run: among the waiting decodes of keys below their bound, the key
        served longest ago first, then the oldest of its decodes (so a key whose decodes keep
        hitting the deadline does not go ahead of another key's waiting decode)."""
        with self._cond:
            while not self._closed:
                self._drop_cancelled()
                runnable = [j for j in self._queue if self._running.get(j.key, 0) < self.per_key]
                if not runnable:
                    self._cond.wait()
                    continue
                job = min(runnable, key=lambda j: self._last_served.get(j.key, -1))  # first of equals: oldest
                self._queue.remove(job)
                if not job.future.set_running_or_notify_cancel():  # cancelled since
                    self._forget(job.key)
                    continue
                running = self._running.get(job.key, 0) + 1
                self._running[job.key] = running
                self.peak_per_key = max(self.peak_per_key, running)
                self._dispatched += 1
                self._last_served[job.key] = self._dispatched
                if len(self._last_served) > 4096:  # forget keys with nothing waiting or running
                    self._last_served = {k: v for k, v in self._last_served.items()
                                         if k in self._queued or k in self._running}
                return job
            return None

    def _drop_cancelled(self) -> None:
        for job in [j for j in self._queue if j.future.cancelled()]:
            self._queue.remove(job)
            self._forget(job.key)

    def _forget(self, key: Hashable) -> None:
        left = self._queued.get(key, 0) - 1
        if left > 0:
            self._queued[key] = left
        else:
            self._queued.pop(key, None)

    def _done(self, job: _Job) -> None:
        with self._cond:
            left = self._running.get(job.key, 0) - 1
            if left > 0:
                self._running[job.key] = left
            else:
                self._running.pop(job.key, None)
            self._forget(job.key)
            self.decodes += 1
            self._cond.notify_all()

    def _drive(self, slot: _Slot) -> None:
        while True:
            if slot.proc is None or not slot.proc.is_alive():
                if self._closed:
                    return
                try:
                    self._spawn(slot)
                except Exception:  # pragma: no cover - the machine cannot start a process
                    if self._closed:
                        return
                    log.exception("decoder process could not start")
                    time.sleep(1.0)
                    continue
            job = self._next()
            if job is None:
                return
            try:
                result = self._run(slot, job)
            except BaseException as exc:  # noqa: BLE001 - every outcome goes to the caller
                job.future.set_exception(exc)
            else:
                job.future.set_result(result)
            finally:
                self._done(job)

    def _spawn(self, slot: _Slot) -> None:
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(target=_child, args=(child, self.memory_bytes), daemon=True, name="vprloc-decoder")
        proc.start()
        child.close()
        slot.starting = proc
        try:
            ready = not self._closed and parent.poll(120) and parent.recv_bytes() == b"ready"
        except (EOFError, OSError):
            ready = False
        finally:
            slot.starting = None
        if not ready:
            proc.kill()
            proc.join(5)
            raise RuntimeError("decoder process did not start")
        slot.proc, slot.conn = proc, parent

    def _stop(self, slot: _Slot, kill: bool) -> None:
        proc, conn = slot.proc, slot.conn
        slot.proc = slot.conn = None
        if conn is not None:
            conn.close()
        if proc is not None:
            if kill and proc.is_alive():
                os.kill(proc.pid, signal.SIGKILL)
            proc.join(5)
            if proc.is_alive():
                proc.kill()
                proc.join(5)

    def _run(self, slot: _Slot, job: _Job) -> dict:
        proc, conn = slot.proc, slot.conn
        pid = proc.pid
        try:
            start_cpu = _cpu_seconds(pid)
            # the kernel's own bound behind the driver's: SIGXCPU (which ends the process) at the soft
            # limit, in whole seconds; the hard limit is left alone (raising it back needs privilege)
            hard = resource.prlimit(pid, resource.RLIMIT_CPU)[1]
            limit = int(start_cpu + self.cpu_seconds) + 2
            resource.prlimit(pid, resource.RLIMIT_CPU, (limit if hard == resource.RLIM_INFINITY else min(limit, hard),
                                                         hard))
            conn.send_bytes(job.payload)
        except (OSError, ValueError):
            self._stop(slot, kill=True)
            raise ImageError(f"{job.what}: the decoder process was lost; not decoded") from None
        started = time.monotonic()
        wall_limit = max(10.0, 10 * self.cpu_seconds)
        while True:
            if conn.poll(_POLL_S):
                try:
                    answer = pickle.loads(conn.recv_bytes())
                except (EOFError, OSError):
                    self._stop(slot, kill=True)  # it died mid-decode (a memory limit or a crash)
                    raise ImageTooLarge(f"{job.what}: the decoder gave up (out of its memory limit); "
                                        "not decoded") from None
                break
            try:
                used = _cpu_seconds(pid) - start_cpu
            except OSError:
                used = 0.0
            if used > self.cpu_seconds or time.monotonic() - started > wall_limit:
                self._stop(slot, kill=True)
                with self._cond:
                    self.killed += 1
                log.warning("decode of %s stopped at its deadline (%.1f s CPU)", job.what, used)
                raise DecodeTimeout(f"{job.what}: decoding takes more than {self.cpu_seconds:g} s of CPU; "
                                    "not decoded")
        if answer[0] == "ok":
            try:
                arrays = []
                for shape, dtype in answer[2]:  # read straight into the arrays the caller gets
                    array = np.empty(shape, dtype=np.dtype(dtype))
                    _read_into(conn.fileno(), array.data.cast("B"))
                    arrays.append(array)
            except (EOFError, OSError):
                self._stop(slot, kill=True)
                raise ImageError(f"{job.what}: the decoder process was lost; not decoded") from None
            return {key: arrays[i] for key, i in answer[1].items()}
        kind, message = answer[1], answer[2]
        raise (ImageTooLarge if kind == "too_large" else ImageError)(message)
