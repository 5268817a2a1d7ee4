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


def main(conn, data_dir: str, max_frame_bytes: int, max_frame_pixels: int) -> None:
    """The worker process: ``(id, op, args)`` requests in, ``(id, ok, value)`` answers out, in order;
    an exception (a bad frame's :class:`FrameRejected` included) is the answer's value."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server decides when its workers stop (Ctrl-C drains)
    init(data_dir, max_frame_bytes, max_frame_pixels)
    ops: dict[str, Callable[..., Any]] = {"score": score, "warm": warm, "ready": ready}
    while True:
        try:
            req_id, op, args = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            return  # the server closed the connection or exited
        try:
            reply = (req_id, True, ops[op](*args))
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the frame that caused it
            reply = (req_id, False, exc)
        try:
            data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # a value or exception that does not pickle goes back as its text
            data = pickle.dumps((req_id, False, RuntimeError(f"{type(reply[2]).__name__}: {reply[2]}")))
        try:
            conn.send_bytes(data)
        except OSError:
            return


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
    t0 = time.perf_counter()
    tech.score(blank)
    return (time.perf_counter() - t0) * 1e3
