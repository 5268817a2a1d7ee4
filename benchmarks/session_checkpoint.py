"""What checkpointing live sessions costs: time and bytes per session, and the event loop's lag.

Builds ``S`` A-MuSIC sessions (three techniques, the service's tuned preset) on a map of ``N``
places, steps each through 40 frames of synthetic route-like similarity vectors (history full),
then times :meth:`SessionRegistry.checkpoint` writing all of them to a
:class:`FileSessionStore` (encode, write, fsync, rename; one directory fsync), on the disk of
``--dir``. Then the event-loop lag: a 5 ms ticker on an asyncio loop, measured alone and while the
server's checkpoint task runs back to back in a thread (every session dirty every time, the worst
case), as the server runs it (``asyncio.to_thread``). Medians over ``--repeats``.

    python benchmarks/session_checkpoint.py
    python benchmarks/session_checkpoint.py --places 1000 --sessions 16 256 --repeats 3

Writes benchmarks/results/session_checkpoint.json.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.auth import Principal, Scope  # noqa: E402
from service.serving.session_store import FileSessionStore  # noqa: E402
from service.serving.sessions import SessionOptions, SessionRegistry  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

TECHS = ("t1", "t2", "t3")
KEY = Principal(key_id=1, prefix="BENCHKEY", scope=Scope.ROBOT, name="bench")


def build(folder: Path, sessions: int, places: int, seed: int = 0) -> SessionRegistry:
    reg = SessionRegistry(ttl_s=3600, max_sessions=sessions, store=FileSessionStore(folder))
    rng = np.random.default_rng(seed)
    grid = np.arange(places, dtype=np.float32)
    for s in range(sessions):
        session, _ = reg.open(f"robot-{s:04d}", "map", 1, places, TECHS, SessionOptions(), caller=KEY)
        for f in range(40):
            where = (s * 13 + f) % places
            bump = np.exp(-0.5 * ((grid - where) / 2.0) ** 2) * 3.0
            vectors = {t: (rng.standard_normal(places).astype(np.float32) + bump) for t in TECHS}
            session.method.step({t: vectors[t] for t in session.method.wanted()})
            session.changes += 1
    return reg


def dirty_all(reg: SessionRegistry) -> None:
    for session in reg.list():
        session.changes += 1


async def lag_ms(seconds: float, background=None) -> list[float]:
    """Lateness of a 5 ms ticker for ``seconds``, with ``background()`` run in a thread meanwhile."""
    loop = asyncio.get_running_loop()
    stop = time.monotonic() + seconds
    lags: list[float] = []

    async def worker():
        while time.monotonic() < stop:
            await asyncio.to_thread(background)

    task = asyncio.create_task(worker()) if background else None
    while time.monotonic() < stop:
        t0 = loop.time()
        await asyncio.sleep(0.005)
        lags.append((loop.time() - t0 - 0.005) * 1e3)
    if task:
        await task
    return lags


def summary(values: list[float]) -> dict:
    v = np.asarray(values)
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def run(args) -> dict:
    rows = []
    for places in args.places:
        for sessions in args.sessions:
            times, lag_alone, lag_busy, writes = [], [], [], []
            for r in range(args.repeats):
                with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
                    folder = Path(tmp)
                    reg = build(folder, sessions, places, seed=r)
                    t0 = time.perf_counter()
                    written = reg.checkpoint()
                    times.append(time.perf_counter() - t0)
                    assert written == sessions
                    size = statistics.median(p.stat().st_size for p in folder.glob("*.session"))
                    lag_alone += asyncio.run(lag_ms(args.lag_seconds))
                    count = [0]

                    def checkpoint_all():
                        dirty_all(reg)
                        count[0] += reg.checkpoint()

                    lag_busy += asyncio.run(lag_ms(args.lag_seconds, checkpoint_all))
                    writes.append(count[0] / args.lag_seconds)
            row = {"places": places, "sessions": sessions, "checkpoint_s": statistics.median(times),
                   "ms_per_session": statistics.median(times) / sessions * 1e3, "bytes_per_session": int(size),
                   "sessions_written_per_s_back_to_back": statistics.median(writes),
                   "loop_lag_ms_alone": summary(lag_alone), "loop_lag_ms_during_checkpoints": summary(lag_busy)}
            rows.append(row)
            print(f"N={places:6d} S={sessions:4d}: checkpoint {row['checkpoint_s']:.3f} s "
                  f"({row['ms_per_session']:.2f} ms, {row['bytes_per_session'] / 1024:.0f} KiB per session); "
                  f"loop lag median/p99/max alone {row['loop_lag_ms_alone']['median']:.2f}/"
                  f"{row['loop_lag_ms_alone']['p99']:.2f}/{row['loop_lag_ms_alone']['max']:.2f} ms, during "
                  f"{row['loop_lag_ms_during_checkpoints']['median']:.2f}/"
                  f"{row['loop_lag_ms_during_checkpoints']['p99']:.2f}/"
                  f"{row['loop_lag_ms_during_checkpoints']['max']:.2f} ms", flush=True)
    return {"host": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
            "dir": str(args.dir), "repeats": args.repeats, "rows": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--places", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--sessions", type=int, nargs="+", default=[16, 256])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--lag-seconds", type=float, default=2.0)
    parser.add_argument("--dir", type=Path, default=REPO / "benchmarks" / "results",
                        help="where the temporary session folders go (the disk being measured)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "session_checkpoint.json")
    args = parser.parse_args()
    doc = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(with_cpu(doc), indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
