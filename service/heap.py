"""Garbage-collector pauses kept off the serving path (issue 22's soak).

CPython's full (generation 2) collection walks every object the collector tracks, and every thread
waits while it runs. A server that has imported torch, grpc, FastAPI and SQLAlchemy holds about
290 000 of them (~140 ms for ``gc.collect()`` on an idle Zen 5 core); at 64 robots x 2.5 Hz a full
collection came twice a minute and took ~270 ms on the loaded 2-core machine
(``benchmarks/soak.py``'s ``gc2`` column), so every frame in flight waited for it: that, not the
robots' load, was the soak's p99.

What is alive once a process is ready (its modules, the maps it serves) lives until it exits, so it
is moved out of the collector's sight with :func:`gc.freeze`; later collections walk only what the
process made since. Objects frozen are still freed by reference counting; only a reference cycle
among them would never be collected, so the garbage start-up made is collected first.
"""
from __future__ import annotations

import gc


def freeze_startup_heap() -> int:
    """Collect start-up's garbage, then freeze what is left; returns how many objects are frozen.
    Call once, when the process is ready and before it serves (a long-lived process only: a test
    process starting many servers would keep their cycles)."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
