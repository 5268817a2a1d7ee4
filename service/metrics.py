"""Prometheus metrics of one server instance (its own registry, so tests can run several servers)."""
from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)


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

    def render(self) -> bytes:
        return generate_latest(self.registry)
