"""What the shared session store adds to each frame: 64 robots x 5 Hz writing through to Redis.

Builds ``--robots`` A-MuSIC sessions (three techniques, the service's tuned preset) on a map of
``N`` places (``--places``, several values) in a :class:`SessionRegistry` on a
:class:`RedisSessionStore` (the real Redis at ``--redis``, a key prefix of this run's own, deleted
at the end), each holding its lease as a streaming robot does. Then every robot steps its session
at ``--rate`` Hz for ``--seconds`` on one asyncio loop, exactly as the server's frame path does it:
``method.step`` under the session's lock, then ``write_through`` (the ring rows the frame wrote,
read from the live buffers and signed, with the metadata: one ``EVALSHA`` carrying them: fence
check, lease renewal, ``HSET``) on the registry's write threads (``SessionRegistry.writes``)
awaited from the loop. The **added latency** of a frame is the time from the end of its step to
the write's completion (what a robot waits longer for its answer); the same loop without a store
is the baseline, run in the same process, and its figure is the loop's own scheduling noise. p50 / p99 over every frame
(with ``--write-every`` k, the frames that write and those that do not), plus the whole
snapshot's bytes, the median bytes of one frame's write (``delta_bytes_median``; ``full_every``
0: whole snapshots only on a new lease or a reset) and the frames that missed their slot (the
loop fell behind the schedule). ``single_session``: the store's own cost, one session written
through frame by frame on one thread (wall and CPU per write), apart from any loop backlog.

    python benchmarks/session_store_cost.py     # 64 robots x 5 Hz; 111 and 1000 places; every 1 and 5 frames
    python benchmarks/session_store_cost.py --robots 128 --rate 10 --seconds 20

Writes benchmarks/results/session_store_cost.json.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import time
import uuid
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.auth import Principal, Scope  # noqa: E402
from service.serving.redis_store import RedisSessionStore  # noqa: E402
from service.serving.session_store import encode  # noqa: E402
from service.serving.sessions import SessionOptions, SessionRegistry  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

TECHS = ("t1", "t2", "t3")
KEY = Principal(key_id=1, prefix="BENCHKEY", scope=Scope.ROBOT, name="bench")


def vectors_for(rng, places: int, where: int) -> dict:
    grid = np.arange(places, dtype=np.float32)
    bump = np.exp(-0.5 * ((grid - where) / 2.0) ** 2) * 3.0
    return {t: rng.standard_normal(places).astype(np.float32) + bump for t in TECHS}


async def run(reg: SessionRegistry, sessions, places: int, rate: float, seconds: float, shared: bool, seed: int):
    """Every robot at ``rate`` Hz for ``seconds``; returns (added ms per frame, late frames)."""
    loop = asyncio.get_running_loop()
    period = 1.0 / rate
    added: list[float] = []
    late = [0]
    written.clear()
    rng = np.random.default_rng(seed)
    pool = [vectors_for(rng, places, w) for w in range(0, places, max(1, places // 50))]
    t_start = loop.time() + 0.5

    async def robot(i, session):
        next_at = t_start + (i / len(sessions)) * period  # robots spread over the period
        frame = 0
        while next_at < t_start + seconds:
            await asyncio.sleep(max(0.0, next_at - loop.time()))
            if loop.time() - next_at > period:
                late[0] += 1
            vectors = pool[(i * 7 + frame) % len(pool)]
            with session.lock:
                session.method.step({t: vectors[t] for t in session.method.wanted()})
            session.frames += 1
            session.changes += 1
            t0 = time.perf_counter()
            if shared:
                await loop.run_in_executor(reg.writes, reg.write_through, session)
                written.append(reg.store.last_write[1])  # type: ignore[union-attr]
            else:
                await asyncio.sleep(0)  # the baseline: one trip through the loop, no store
            added.append((time.perf_counter() - t0) * 1e3)
            frame += 1
            next_at += period

    await asyncio.gather(*(robot(i, s) for i, s in enumerate(sessions)))
    return added, late[0]


written: list[int] = []  # bytes of each write (the store's last one, read right after it)


def single_session(url: str, places: int, frames: int = 300) -> dict:
    """The store's own cost per frame, apart from any loop backlog: one A-MuSIC session (three
    techniques) with a full history, ``frames`` frames stepped and written through one at a time on
    this thread; wall time and this process's CPU time of each ``write_through``."""
    store = RedisSessionStore(url, prefix=f"vprloc-bench:{uuid.uuid4().hex[:10]}:", ttl_s=600, secret=os.urandom(32))
    try:
        reg = SessionRegistry(store=store)
        session, _ = reg.open("robot", "map", 1, places, TECHS, SessionOptions(), caller=KEY, hold=True)
        rng = np.random.default_rng(0)
        pool = [vectors_for(rng, places, w) for w in range(0, places, max(1, places // 50))]
        for f in range(100):
            session.method.step({t: pool[f % len(pool)][t] for t in session.method.wanted()})
        reg.write_through(session, force=True)
        walls, cpus = [], []
        for f in range(frames):
            with session.lock:
                session.method.step({t: pool[f % len(pool)][t] for t in session.method.wanted()})
            session.frames += 1
            session.changes += 1
            w0, c0 = time.perf_counter(), time.process_time()
            reg.write_through(session)
            walls.append((time.perf_counter() - w0) * 1e3)
            cpus.append((time.process_time() - c0) * 1e3)
        reg.release(session)
        row = {"places": places, "frames": frames, "active": len(session.active()),
               "wall_p50_ms": round(pct(walls, 50), 3), "wall_p99_ms": round(pct(walls, 99), 3),
               "cpu_mean_ms": round(float(np.mean(cpus)), 3), "bytes_last_write": store.last_write[1]}
        print(f"{places:5d} places  one session  write_through wall p50 {row['wall_p50_ms']} ms  p99 "
              f"{row['wall_p99_ms']} ms  CPU {row['cpu_mean_ms']} ms  {row['bytes_last_write']} bytes", flush=True)
        return row
    finally:
        store.clear()
        store.close()


def pct(values, q):
    return float(np.percentile(values, q)) if values else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=64)
    ap.add_argument("--rate", type=float, default=5.0, help="frames per second per robot")
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--places", type=int, nargs="+", default=[111, 1000])
    ap.add_argument("--write-every", type=int, nargs="+", default=[1, 5],
                    help="write-through every this many frames (each value a run)")
    ap.add_argument("--redis", default="redis://127.0.0.1:6379/0")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "session_store_cost.json"))
    args = ap.parse_args()

    results = {"robots": args.robots, "rate_hz": args.rate, "seconds": args.seconds, "redis": args.redis,
               "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                           "load_1min_before": os.getloadavg()[0]}, "runs": []}
    for places, write_every in [(p, w) for p in args.places for w in args.write_every]:
        store = RedisSessionStore(args.redis, prefix=f"vprloc-bench:{uuid.uuid4().hex[:10]}:", ttl_s=600,
                                  secret=os.urandom(32))
        try:
            row = {"places": places, "write_every": write_every, "full_every": store.full_every}
            for shared in (False, True):
                reg = SessionRegistry(ttl_s=3600, max_sessions=args.robots, store=store if shared else None,
                                      write_every=write_every)
                sessions = []
                for i in range(args.robots):
                    session, _ = reg.open(f"robot-{i:04d}", "map", 1, places, TECHS, SessionOptions(), caller=KEY,
                                          hold=True)
                    sessions.append(session)
                # a full history before measuring, as on a robot that has been driving for a while
                rng = np.random.default_rng(1)
                for session in sessions:
                    for f in range(40):
                        v = vectors_for(rng, places, f % places)
                        session.method.step({t: v[t] for t in session.method.wanted()})
                added, late = asyncio.run(run(reg, sessions, places, args.rate, args.seconds, shared, seed=2))
                label = "redis" if shared else "baseline"
                row[label] = {"frames": len(added), "late_frames": late, "p50_ms": round(pct(added, 50), 3),
                              "p90_ms": round(pct(added, 90), 3), "p99_ms": round(pct(added, 99), 3),
                              "max_ms": round(max(added), 3)}
                if shared:
                    row["snapshot_bytes"] = len(encode(sessions[0].snapshot()[0]))
                    row["delta_bytes_median"] = int(np.median(written)) if written else None
                    row["added_p50_ms"] = round(row["redis"]["p50_ms"] - row["baseline"]["p50_ms"], 3)
                    row["added_p99_ms"] = round(row["redis"]["p99_ms"] - row["baseline"]["p99_ms"], 3)
                    for session in sessions:
                        reg.release(session)
                    reg.io.shutdown()
                    reg.writes.shutdown()
                print(f"{places:5d} places  every {write_every}  {label:8s}  frames {len(added):6d}  late {late:4d}  "
                      f"p50 {pct(added, 50):7.3f} ms  p99 {pct(added, 99):7.3f} ms", flush=True)
            print(f"{places:5d} places  every {write_every}  snapshot {row['snapshot_bytes']} bytes  "
                  f"added p50 {row['added_p50_ms']} ms  "
                  f"p99 {row['added_p99_ms']} ms", flush=True)
            results["runs"].append(row)
        finally:
            store.clear()
            store.close()
    results["single_session"] = [single_session(args.redis, places) for places in args.places]
    results["machine"]["load_1min_after"] = os.getloadavg()[0]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(with_cpu(results), indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
