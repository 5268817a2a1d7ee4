"""The per-frame localization pipeline, independent of the transport (gRPC today).

One frame: ask the robot's A-MuSIC session which techniques it wants, decode the frame once (size- and
pixel-checked before decoding; shared by the wanted techniques of this process, or inside the job of
the only one, or in each worker process), score it with exactly those techniques on their pools, feed
the vectors to the session (thesis ch. 5.1.3), answer with the match. Only the wanted techniques run,
so A-MuSIC's saving is real here, not only in evaluation. Measured technique costs feed the sessions'
latency budgets. A streamed frame carries a deadline (``max_frame_age_ms`` after it arrived): a
technique that only gets to it later does not score it (:class:`FrameStale`), and a frame that no
technique scored in time gets a ``STALE`` error answer and is not stepped: under overload the frames
that are answered stay fresh instead of every frame queueing behind the others (measured:
``benchmarks/serving_load.py``).
"""
from __future__ import annotations

import asyncio
import functools
import logging
import time

import numpy as np

from ..decoding import DecoderBusy, DecoderPool
from ..metrics import Metrics
from ..store.errors import MapNotFound
from ..vpr.images import ImageError, ImageTooLarge
from .frames import GRAY, FrameInput, FrameRejected, FrameStale, check_deadline, decode_frame, decode_frame_for
from .pools import WorkerPools
from .sessions import Session, SessionOptions, SessionRegistry
from .technique_process import batch_crossover

log = logging.getLogger("vprloc.serving")


class Localizer:
    def __init__(self, registry, sessions: SessionRegistry, pools: WorkerPools, metrics: Metrics,
                 max_frame_bytes: int, max_frame_pixels: int, decoders: DecoderPool | None = None):
        self.registry = registry
        self.decoders = decoders  # frames declaring more work than decoders.inline_work are decoded there
        self.sessions = sessions
        self.pools = pools
        self.metrics = metrics
        self.max_frame_bytes = max_frame_bytes
        self.max_frame_pixels = max_frame_pixels
        self._warmed: set[int] = set()
        self._children: dict[tuple, object] = {}  # labelled metric children by (metric, labels)

    def _child(self, metric, *labels: str):
        """``metric.labels(*labels)``, looked up once (the per-frame counters and histograms)."""
        key = (id(metric), labels)
        child = self._children.get(key)
        if child is None:
            child = self._children[key] = metric.labels(*labels)
        return child

    # -- sessions ------------------------------------------------------------------------------
    async def open(self, robot_id: str, map_id: str, version: int | None, options: SessionOptions,
                   reset: bool = False, *, caller, hold: bool = False):
        """Load the map version (lazily, off the event loop) and open or resume the robot's session
        for ``caller`` (the verified key; see :meth:`SessionRegistry.open` for ``hold``)."""
        loop = asyncio.get_running_loop()
        loaded = await loop.run_in_executor(None, self.registry.get, map_id, version or None)
        if id(loaded) not in self._warmed:
            await loop.run_in_executor(None, self._warm_up, loaded)
            for name in loaded.techniques:
                if self.pools.remote(name):  # its worker processes load the version and warm up
                    await self.pools.process_pool(name).warm(loaded.map, loaded.version)
        costs = {t: c for t, c in self.pools.costs().items() if t in loaded.techniques}
        opening = functools.partial(
            self.sessions.open, robot_id, map_id, loaded.version, len(loaded.place_names),
            tuple(loaded.techniques), options, reset=reset, costs=costs, caller=caller, hold=hold)
        # off the loop: a shared store's lease (maybe waiting out a dead replica's) and read are round trips
        session, resumed = await loop.run_in_executor(self.sessions.io, opening)
        self.metrics.active_sessions.set(len(self.sessions))
        return session, loaded, resumed

    async def preload(self, map_id: str) -> None:
        """Load the map's current version and warm it up as a first robot would (readiness)."""
        loop = asyncio.get_running_loop()
        loaded = await loop.run_in_executor(None, self.registry.get, map_id, None)
        if id(loaded) not in self._warmed:
            await loop.run_in_executor(None, self._warm_up, loaded)
            for name in loaded.techniques:
                if self.pools.remote(name):
                    await self.pools.process_pool(name).warm(loaded.map, loaded.version)

    def _warm_up(self, loaded) -> None:
        """Score one blank VGA frame with each technique of a newly loaded map version: compiled
        kernels (the batch kernels too, where frames are batched) and caches are ready before the
        first robot frame, and the pools get a first cost
        for the latency budgets. (The very first call in a process costs ~0.6 s.)"""
        blank = np.full((480, 640), 128, dtype=np.uint8)
        for name, technique in loaded.techniques.items():
            if self.pools.remote(name):
                continue  # warmed in its worker processes (open)
            technique.score(blank)
            if self.pools.max_batch > 1 and technique.batch_exact:  # compiles the batch kernels too (~1 s)
                smallest = batch_crossover(technique, self.pools.max_batch)
                self.pools.thread_pool(name).min_batch[technique] = smallest
                log.info("%s on %s v%d: frames batched from %s at a time", name, loaded.map, loaded.version,
                         smallest if smallest <= self.pools.max_batch else "never (one by one is cheaper)")
            t0 = time.perf_counter()
            technique.score(blank)
            self.pools.seed_cost(name, (time.perf_counter() - t0) * 1e3)
        self._warmed.add(id(loaded))

    # -- frames --------------------------------------------------------------------------------
    async def process(self, session: Session, loaded, frame: FrameInput, dropped_before: int = 0) -> dict:
        """Localize one frame; raises FrameRejected for a frame that cannot be used or (code ``STALE``)
        that no technique could start on before its deadline."""
        gone = self.registry.gone(session.map_id)
        if gone is not None:  # deleted behind this server's back: the stream ends NOT_FOUND
            raise MapNotFound(gone)
        loop = asyncio.get_running_loop()
        received = frame.received or time.perf_counter()
        map_label = session.map_id

        def stale() -> FrameRejected:
            self.metrics.frames.labels(map_label, "stale").inc()
            waited = (time.perf_counter() - received) * 1e3
            return FrameRejected("STALE", f"frame {frame.seq} waited {waited:.0f} ms for the technique workers "
                                          "(server overloaded); not localized")

        try:
            check_deadline("frame", frame.deadline)
        except FrameStale:
            raise stale() from None
        async with session.busy:  # a session's frames go through its sequence state one at a time
            last = session.last
            if frame.sent_at and last.get("seq") == frame.seq and last.get("sent_at") == frame.sent_at:
                # the client re-sent the frame whose answer it lost (a replica died after stepping it)
                return {**last["answer"], "dropped_before": int(dropped_before)}
            wanted = list(session.method.wanted())
            # Two or more techniques in this process share one header check and one decode per
            # libjpeg scale they need; a single one decodes in its own job (one hop, and a frame that
            # went stale in its queue is never decoded); worker processes decode for themselves.
            # Each technique gets the frame at its own declared input (Technique.input_spec).
            images: dict[str, np.ndarray] = {}
            local = [name for name in wanted if not self.pools.remote(name)]
            if self.decoders is not None and frame.encoded and self.decoders.heavy(frame.encoded):
                # a frame whose header declares more work than a few ms: decoded in a decoder process
                # under its CPU deadline and its key's bound, no server thread held while it waits
                images = await self._decode_apart(session, loaded, frame, wanted)
            elif len(local) >= 2:
                needs = {name: loaded.techniques[name].input_spec() for name in local}
                try:
                    check_deadline("frame", frame.deadline)
                    images = await loop.run_in_executor(self.pools.decode, decode_frame_for, frame,
                                                        self.max_frame_bytes, self.max_frame_pixels, needs)
                except FrameStale:
                    raise stale() from None
                except FrameRejected:
                    self.metrics.frames.labels(map_label, "rejected").inc()
                    raise
            # a method keeping candidate sets (large maps) takes each technique's best places, not N floats
            keep = int(getattr(session.method, "candidates", 0) or 0)
            if len(wanted) == 1:  # the common case: awaited here, no task to schedule around it
                try:
                    outputs = [await self._score(wanted[0], loaded, images.get(wanted[0]), frame, keep)]
                except Exception as exc:  # noqa: BLE001 - as gather's return_exceptions
                    outputs = [exc]
            else:
                outputs = await asyncio.gather(*(self._score(name, loaded, images.get(name), frame, keep)
                                                 for name in wanted), return_exceptions=True)
            if wanted and all(isinstance(o, FrameStale) for o in outputs):  # too late for every technique
                raise stale()
            rejected = next((o for o in outputs if isinstance(o, FrameRejected)), None)
            if rejected is not None:  # the technique's own decode found the frame unusable: nothing is stepped
                self.metrics.frames.labels(map_label, "rejected").inc()
                raise rejected
            vectors = dict(zip(wanted, outputs, strict=True))
            if hasattr(session.method, "update_cost") and getattr(session.method, "budget_ms", None):
                for name in wanted:
                    cost = self.pools.pool(name).cost_ms
                    if cost is not None:
                        session.method.update_cost(name, cost)
            with session.lock:
                result = session.method.step(vectors)
            latency_ms = (time.perf_counter() - received) * 1e3
            names = loaded.place_names
            answer = {
                "seq": frame.seq, "place_index": int(result.match),
                "place_name": names[result.match] if 0 <= result.match < len(names) else "",
                "confidence": float(result.confidence) if np.isfinite(result.confidence) else float("-inf"),
                "technique": result.technique, "active": list(result.active), "reselected": bool(result.reselected),
                "reliable": bool(result.reliable), "latency_ms": latency_ms, "failed": list(result.failed),
                "dropped_before": int(dropped_before), "pose": loaded.pose(int(result.match)),
            }
            session.last = {"seq": frame.seq, "sent_at": frame.sent_at, "answer": answer}
            session.record(answer)
            if session.lease_token:  # written before it is answered; LeaseLost if another replica took it
                await loop.run_in_executor(self.sessions.writes, self.sessions.write_through, session)
        self._child(self.metrics.frames, map_label, "answered").inc()
        self._child(self.metrics.latency, map_label).observe(latency_ms / 1e3)
        return answer

    async def _decode_apart(self, session: Session, loaded, frame: FrameInput, wanted: list[str]) -> dict:
        """Every wanted technique's image of a heavy frame, from the decoder pool (keyed by the
        session's owner), or :class:`FrameRejected`: ``TOO_LARGE`` past the CPU deadline or the header
        pass's bounds, ``INVALID_IMAGE`` for an unreadable frame, ``STALE`` when the key's earlier
        frames keep its decoders busy past this frame's deadline."""
        assert self.decoders is not None and frame.encoded
        data = frame.encoded
        if len(data) > self.max_frame_bytes:
            raise FrameRejected("TOO_LARGE", f"frame {frame.seq} is {len(data)} bytes (limit {self.max_frame_bytes})")
        needs = {name: loaded.techniques[name].input_spec() or GRAY for name in wanted}
        wait = None if frame.deadline is None else max(0.0, frame.deadline - time.perf_counter())
        label = session.map_id
        try:
            return await self.decoders.decode_for_async(data, needs, f"frame {frame.seq}", self.max_frame_pixels,
                                                        session.owner_key_id, wait)
        except ImageTooLarge as exc:
            self.metrics.frames.labels(label, "rejected").inc()
            raise FrameRejected("TOO_LARGE", str(exc)) from None
        except DecoderBusy as exc:
            self.metrics.frames.labels(label, "stale").inc()
            raise FrameRejected("STALE", str(exc)) from None
        except ImageError as exc:
            self.metrics.frames.labels(label, "rejected").inc()
            raise FrameRejected("INVALID_IMAGE", str(exc)) from None

    async def _score(self, name: str, loaded, image: np.ndarray | None, frame: FrameInput, keep: int = 0):
        """One technique's output for the frame: its (N,) vector, or with ``keep`` > 0 its ``keep`` best
        places (``Technique.score_candidates``)."""
        t0 = time.perf_counter()
        try:
            if self.pools.remote(name):
                if image is not None and image.ndim == 2:  # decoded apart: its grey pixels, not the file
                    frame = FrameInput(frame.seq, raw=(image.shape[1], image.shape[0], image.tobytes()),
                                       received=frame.received, deadline=frame.deadline)
                return await self.pools.process_pool(name).run_frame(loaded.map, loaded.version, frame, keep)
            pool = self.pools.thread_pool(name)
            technique = loaded.techniques[name]
            if image is None:  # this technique decodes the frame itself, untimed (its cost is the scoring)
                return await pool.score(technique, prepare=lambda: decode_frame(
                    frame, self.max_frame_bytes, self.max_frame_pixels, technique.input_spec()),
                    deadline=frame.deadline, keep=keep)
            # batched with other robots' frames for the same technique and map version where exact
            return await pool.score(technique, image, deadline=frame.deadline, keep=keep)
        except (FrameRejected, FrameStale):
            raise  # the frame's fault (found when decoding it) or its age, not the technique's
        except Exception:
            self.metrics.technique_failures.labels(name).inc()
            raise
        finally:
            self._child(self.metrics.technique_seconds, name).observe(time.perf_counter() - t0)
