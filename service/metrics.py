"""Prometheus metrics of one server instance (its own registry, so tests can run several servers)."""
from __future__ import annotations

import asyncio
import gc
import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
#: pauses of the whole process (a blocked event loop, a garbage collection): a few ms is normal
PAUSE_BUCKETS = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
#: how often :meth:`Metrics.watch_loop` asks the event loop to run a tick
LOOP_TICK_S = 0.05


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.frames = Counter("vprloc_frames_total",
                              "Frames by map and outcome: answered, rejected, stale (waited past max_frame_age_ms)",
                              ["map", "outcome"], registry=r)
        self.latency = Histogram("vprloc_frame_latency_seconds", "Server-side latency per answered frame",
                                 ["map"], buckets=LATENCY_BUCKETS, registry=r)
        self.dropped = Counter("vprloc_dropped_frames_total",
                               "Frames dropped under overload (a newer one replaced them; newest wins)",
                               ["map"], registry=r)
        self.technique_seconds = Histogram("vprloc_technique_seconds", "Technique scoring time per frame",
                                           ["technique"], buckets=LATENCY_BUCKETS, registry=r)
        self.technique_failures = Counter("vprloc_technique_failures_total", "Technique failures on a frame",
                                          ["technique"], registry=r)
        self.active_sessions = Gauge("vprloc_active_sessions", "Live robot sessions", registry=r)
        self.open_streams = Gauge("vprloc_open_streams", "Open Localize streams", registry=r)
        self.models_loaded = Gauge("vprloc_models_loaded", "Map versions loaded in memory", registry=r)
        # what stalls every robot at once (a frame's latency includes them): issue 22's soak reads these
        self.loop_lag = Histogram("vprloc_event_loop_lag_seconds",
                                  f"How late the serving event loop ran a tick due every {LOOP_TICK_S * 1e3:.0f} ms "
                                  "(how long something held it)", buckets=PAUSE_BUCKETS, registry=r)
        self.gc_pause = Histogram("vprloc_gc_pause_seconds",
                                  "Python garbage collections by generation (every thread waits for them)",
                                  ["generation"], buckets=PAUSE_BUCKETS, registry=r)
        self.checkpoint_seconds = Histogram("vprloc_session_checkpoint_seconds",
                                            "One checkpoint of the changed sessions (in a thread of its own)",
                                            buckets=PAUSE_BUCKETS, registry=r)
        self.gc_frozen = Gauge("vprloc_gc_frozen_objects",
                               "Objects kept out of full garbage collections since start-up (service.heap)",
                               registry=r)
        self._gc_started = 0.0

    async def watch_loop(self) -> None:
        """Observe the running loop's lag until cancelled: a tick asked for every ``LOOP_TICK_S`` runs
        that much late when a callback (or a thread holding the GIL) kept the loop from it."""
        loop = asyncio.get_running_loop()
        while True:
            due = loop.time() + LOOP_TICK_S
            await asyncio.sleep(LOOP_TICK_S)
            self.loop_lag.observe(max(0.0, loop.time() - due))

    def watch_gc(self) -> None:
        """Time every garbage collection of this process (until :meth:`unwatch_gc`)."""
        if self._on_gc not in gc.callbacks:
            gc.callbacks.append(self._on_gc)

    def unwatch_gc(self) -> None:
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._gc_started = time.perf_counter()
        elif self._gc_started:
            self.gc_pause.labels(str(info.get("generation", "?"))).observe(time.perf_counter() - self._gc_started)
            self._gc_started = 0.0

    def render(self) -> bytes:
        self.gc_frozen.set(gc.get_freeze_count())
        return generate_latest(self.registry)
