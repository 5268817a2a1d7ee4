"""The inside of a technique worker *process*: decode a frame and score it with one technique of one
map version, loaded from the models store on first use and kept (a few versions, LRU).

Used by :class:`service.serving.pools.ProcessTechniquePool` when a technique is listed in
``VPRLOC_PROCESS_TECHNIQUES``: the frame's bytes cross the process boundary, the decode and the
technique run outside the server's GIL, and only the (N,) score vector (or, for a method keeping
candidate sets, its best places) comes back. :func:`main` is the
process: it answers the requests on its connection one at a time and exits when the server closes it
(or dies). Map versions are
immutable (:mod:`service.store.models_store`), so a worker's copy can never be stale: a new version is
a new key.
"""
from __future__ import annotations

import os
import pickle
import signal
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np

from ..heap import freeze_startup_heap
from ..vpr.candidates import Candidates
from .frames import FrameInput, check_deadline, decode_frame

_STATE: dict = {}
_CACHE: "OrderedDict[tuple[str, int, str], object]" = OrderedDict()
CACHE_VERSIONS = 4


def init(data_dir: str, max_frame_bytes: int, max_frame_pixels: int) -> None:
    """Process initialiser: one intra-op thread (this process is one of the pool's parallel workers)."""
    import cv2
    import torch

    from .. import store  # noqa: F401  (import the engine now, not at the first frame)

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    _STATE.update(data_dir=data_dir, max_frame_bytes=max_frame_bytes, max_frame_pixels=max_frame_pixels)


def main(conn, data_dir: str, max_frame_bytes: int, max_frame_pixels: int, max_batch: int = 1) -> None:
    """The worker process: ``(id, op, args)`` requests in, ``(id, ok, value)`` answers out; an
    exception (a bad frame's :class:`FrameRejected` included) is the answer's value. The ``score``
    requests already waiting on the connection (up to ``max_batch``) for one technique of one map
    version whose ``batch_exact`` holds are scored together (:func:`score_many`): the same answers
    as one by one, at the batch kernels' cost per frame."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server decides when its workers stop (Ctrl-C drains)
    init(data_dir, max_frame_bytes, max_frame_pixels)
    _STATE["max_batch"] = max(1, int(max_batch))
    freeze_startup_heap()  # imported: full collections walk only what scoring makes (service.heap)
    ops: dict[str, Callable[..., Any]] = {"score": score, "warm": warm, "ready": ready}
    while True:
        try:
            requests = [pickle.loads(conn.recv_bytes())]
            while len(requests) < max_batch and conn.poll(0):
                requests.append(pickle.loads(conn.recv_bytes()))
        except (EOFError, OSError):
            return  # the server closed the connection or exited
        replies: list[tuple] = []
        scores = [r for r in requests if r[1] == "score"]
        if len(scores) > 1:
            replies += score_many(scores)
        for req_id, op, args in requests:
            if op == "score" and len(scores) > 1:
                continue
            try:
                replies.append((req_id, True, ops[op](*args)))
            except Exception as exc:  # noqa: BLE001 - every failure goes back to the frame that caused it
                replies.append((req_id, False, exc))
        for reply in replies:
            try:
                data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception:  # a value or exception that does not pickle goes back as its text
                data = pickle.dumps((reply[0], False, RuntimeError(f"{type(reply[2]).__name__}: {reply[2]}")))
            try:
                conn.send_bytes(data)
            except OSError:
                return


def score_many(requests: list[tuple]) -> list[tuple]:
    """Answers ``(id, ok, value)`` to several ``score`` requests: those of one (map, version,
    technique) with ``batch_exact`` decoded one by one (a stale or refused frame answers alone) and
    scored in one ``score_batch``; any other scored alone."""
    replies: list[tuple] = []
    groups: dict[tuple, list[tuple]] = {}
    for req in requests:
        groups.setdefault(tuple(req[2][:3]), []).append(req)
    for (map_id, version, name), group in groups.items():
        try:
            tech = _technique(map_id, version, name)
        except Exception as exc:  # noqa: BLE001
            replies += [(req_id, False, exc) for req_id, _, _ in group]
            continue
        smallest = _STATE.get("min_batch", {}).get((map_id, version, name), 8)  # measured by warm()
        if len(group) < max(2, smallest) or not getattr(tech, "batch_exact", False):
            for req_id, _, args in group:
                try:
                    replies.append((req_id, True, score(*args)))
                except Exception as exc:  # noqa: BLE001
                    replies.append((req_id, False, exc))
            continue
        live, images = [], []
        for req_id, _, args in group:
            seq, encoded, raw, deadline = args[3:7]
            try:
                check_deadline(name, deadline)
                images.append(decode_frame(FrameInput(seq, encoded=encoded, raw=raw), _STATE["max_frame_bytes"],
                                           _STATE["max_frame_pixels"], tech.input_spec()))
                live.append((req_id, args[7] if len(args) > 7 else 0))
            except Exception as exc:  # noqa: BLE001 - this frame's answer alone
                replies.append((req_id, False, exc))
        if not live:
            continue
        t0 = time.perf_counter()
        try:
            rows = tech.score_batch(images) if len(images) > 1 else [tech.score(images[0])]
        except Exception as exc:  # noqa: BLE001
            replies += [(req_id, False, exc) for req_id, _ in live]
            continue
        ms = (time.perf_counter() - t0) * 1e3 / len(live)
        for (req_id, keep), row in zip(live, rows):
            out = Candidates.from_vector(row, keep) if keep > 0 else np.ascontiguousarray(row)
            replies.append((req_id, True, (out, ms)))
    return replies


def batch_crossover(tech, max_batch: int, repeats: int = 3, timer: Callable[[], float] = time.perf_counter) -> int:
    """The smallest batch from which ``tech.score_batch`` costs less per frame than ``tech.score``
    one frame at a time, measured here on blank VGA frames (best of ``repeats``); ``max_batch`` + 1
    when no batch up to ``max_batch`` does. The batch kernels pay for whole groups of queries
    (RegionDrosoNet's projection gathers 16 queries per lane group), so a batch of 2 can cost more
    per frame than a single frame: smaller batches are scored one frame at a time."""
    if max_batch <= 1 or not getattr(tech, "batch_exact", False):
        return max_batch + 1
    blank = np.full((480, 640), 128, dtype=np.uint8)

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = timer()
            fn()
            times.append(timer() - t0)
        return min(times)

    tech.score_batch([blank, blank])  # compiled and warm before timing
    single = best(lambda: tech.score(blank))
    k = 2
    while k <= max_batch:
        if best(lambda: tech.score_batch([blank] * k)) / k < single:
            return k
        k *= 2
    return max_batch + 1


def ready() -> int:
    """A no-op request: its answer means this worker process has started and imported the engine."""
    return os.getpid()


def _technique(map_id: str, version: int, name: str):
    key = (map_id, version, name)
    tech = _CACHE.get(key)
    if tech is None:
        from ..store import ModelsStore

        tech = ModelsStore(_STATE["data_dir"]).load_artifact(map_id, version, name)
        _CACHE[key] = tech
        while len(_CACHE) > CACHE_VERSIONS:
            _CACHE.popitem(last=False)
    _CACHE.move_to_end(key)
    return tech


def score(map_id: str, version: int, name: str, seq: int, encoded: bytes | None,
          raw: tuple[int, int, bytes] | None, deadline: float | None = None,
          candidates: int = 0) -> tuple[np.ndarray | Candidates, float]:
    """(scores, ms of this technique's work) of one frame -- with ``candidates`` > 0 that many of its
    best places (:class:`Candidates`, a few KB back instead of N floats); raises FrameRejected for a
    bad frame and FrameStale, before any work, when the worker reaches the frame after its deadline."""
    check_deadline(name, deadline)

    tech = _technique(map_id, version, name)
    image = decode_frame(FrameInput(seq, encoded=encoded, raw=raw), _STATE["max_frame_bytes"],
                         _STATE["max_frame_pixels"], tech.input_spec())
    t0 = time.perf_counter()
    out = tech.score_candidates(image, candidates) if candidates > 0 else tech.score(image)
    return out, (time.perf_counter() - t0) * 1e3


def warm(map_id: str, version: int, name: str) -> float:
    """Load the technique and score a blank VGA frame twice; returns the second call's ms."""
    tech = _technique(map_id, version, name)
    blank = np.full((480, 640), 128, dtype=np.uint8)
    tech.score(blank)
    if _STATE.get("max_batch", 1) > 1 and getattr(tech, "batch_exact", False):  # the batch kernels compile too
        _STATE.setdefault("min_batch", {})[(map_id, version, name)] = batch_crossover(tech, _STATE["max_batch"])
    t0 = time.perf_counter()
    tech.score(blank)
    return (time.perf_counter() - t0) * 1e3
