"""Serving with replicas: 64 robots x 5 Hz against one server, one server on Redis, two on Redis.

Real `vprloc serve` processes on free loopback ports, one models store holding the corridor map
(real data, ``../shared/data/corridor``; trained with ``--techniques``, default hog and sad, so the
frames are cheap and what the shared store adds stays visible), the jobs executor off. Four setups,
each for ``--seconds`` after a warm-up, in this order:

1. ``single``: one server, sessions in the process (the default);
2. ``single+redis``: one server, ``--session-store redis://...`` (every frame written through);
3. ``two+redis``: two servers on the same Redis and models store, robots split between them;
4. ``two+redis every 5``: the same, sessions written through every 5th frame
   (``VPRLOC_SESSION_WRITE_EVERY=5``: a killed replica's robots then lose up to 4 frames of history).

Robots run on one ``grpc.aio`` loop in this process, each streaming the corridor's query frames
(160x120 JPEG) in a loop at ``--rate`` Hz with one frame in flight (a frame is skipped, and
counted, when the previous answer is late). Reported per setup: client round trip and server-side
``latency_ms`` p50 / p99, frames sent / answered / skipped, achieved frames per second, and the
load average before and after. SQLite here (the database is not on the frame path).

    python benchmarks/serving_replicas.py
    python benchmarks/serving_replicas.py --robots 32 --seconds 20

Writes benchmarks/results/serving_replicas.json.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import grpc  # noqa: E402
import httpx  # noqa: E402

from service.rpc.gen.vprloc.v1 import localization_pb2 as pb  # noqa: E402
from service.rpc.gen.vprloc.v1 import localization_pb2_grpc as pb_grpc  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

CORRIDOR = REPO.parent / "shared" / "data" / "corridor"


def start_server(data_dir: Path, store: str | None, prefix: str, log: Path,
                 write_every: int = 1) -> tuple[subprocess.Popen, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "VPRLOC_JOBS_EMBEDDED": "0", "VPRLOC_SESSION_STORE_PREFIX": prefix,
           "VPRLOC_SESSION_WRITE_EVERY": str(write_every),
           "VPRLOC_MAX_STREAMS_PER_KEY": "1024"}  # --no-auth: every robot is the one local key
    args = [sys.executable, "-m", "service.cli", "serve", "--data-dir", str(data_dir), "--grpc-port", "0",
            "--http-port", "0", "--no-auth"]
    if store:
        args += ["--session-store", store]
    proc = subprocess.Popen(args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=open(log, "w"), text=True)
    line = proc.stdout.readline()
    if "vprloc serving" not in line:
        raise SystemExit(f"vprloc serve did not start; see {log}")
    http = re.search(r"HTTP (http://\S+:\d+)", line).group(1)
    deadline = time.monotonic() + 120
    while httpx.get(f"{http}/api/v1/health/ready", timeout=10).status_code != 200:  # the map loaded
        if time.monotonic() > deadline:
            raise SystemExit(f"vprloc serve never became ready; see {log}")
        time.sleep(0.1)
    return proc, re.search(r"gRPC (\S+:\d+)", line).group(1)


async def robot(name: str, target: str, frames: list[bytes], rate: float, until: float, warm_until: float,
                out: dict, techniques: list[str]):
    async with grpc.aio.insecure_channel(target) as channel:
        stub = pb_grpc.LocalizationStub(channel)
        queue: asyncio.Queue = asyncio.Queue()
        opened = pb.OpenSession(robot_id=name, map_id="corridor", reset=True,
                                options=pb.SessionOptions(techniques=techniques))
        await queue.put(pb.LocalizeRequest(open=opened))

        async def requests():
            while True:
                item = await queue.get()
                if item is None:
                    return
                yield item

        call = stub.Localize(requests())
        responses = call.__aiter__()
        await responses.__anext__()  # SessionInfo
        loop = asyncio.get_running_loop()
        period = 1.0 / rate
        next_at = loop.time() + (hash(name) % 1000) / 1000 * period
        seq = 0
        while loop.time() < until:
            await asyncio.sleep(max(0.0, next_at - loop.time()))
            measuring = loop.time() >= warm_until
            if loop.time() - next_at > period:  # the previous answer was late: this slot is skipped
                if measuring:
                    out["skipped"] += 1
                next_at += period
                continue
            seq += 1
            t0 = time.perf_counter()
            await queue.put(pb.LocalizeRequest(frame=pb.Frame(seq=seq, encoded=frames[seq % len(frames)])))
            response = await responses.__anext__()
            if measuring:
                out["sent"] += 1
                if response.WhichOneof("msg") == "match":
                    out["answered"] += 1
                    out["rtt"].append((time.perf_counter() - t0) * 1e3)
                    out["server"].append(response.match.latency_ms)
            next_at += period
        await queue.put(None)
        call.cancel()


async def load(targets: list[str], robots: int, rate: float, seconds: float, frames, techniques) -> dict:
    out = {"sent": 0, "answered": 0, "skipped": 0, "rtt": [], "server": []}
    loop = asyncio.get_running_loop()
    warm_until = loop.time() + 3.0
    until = warm_until + seconds
    await asyncio.gather(*(robot(f"robot-{i:03d}-{uuid.uuid4().hex[:4]}", targets[i % len(targets)], frames, rate,
                                 until, warm_until, out, techniques) for i in range(robots)))
    rtt, server = np.array(out["rtt"]), np.array(out["server"])
    return {"sent": out["sent"], "answered": out["answered"], "skipped": out["skipped"],
            "fps": round(out["answered"] / seconds, 1),
            "rtt_p50_ms": round(float(np.percentile(rtt, 50)), 2),
            "rtt_p99_ms": round(float(np.percentile(rtt, 99)), 2),
            "server_p50_ms": round(float(np.percentile(server, 50)), 2),
            "server_p99_ms": round(float(np.percentile(server, 99)), 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=64)
    ap.add_argument("--rate", type=float, default=5.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--techniques", default="hog,sad")
    ap.add_argument("--redis", default="redis://127.0.0.1:6379/0")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "serving_replicas.json"))
    args = ap.parse_args()
    if not CORRIDOR.exists():
        raise SystemExit(f"needs the corridor data at {CORRIDOR}")
    from service.serving.redis_store import RedisSessionStore
    from service.store import ModelsStore

    techniques = [t for t in args.techniques.split(",") if t]
    frames = [p.read_bytes() for p in sorted((CORRIDOR / "query").iterdir())]
    results = {"robots": args.robots, "rate_hz": args.rate, "seconds": args.seconds, "techniques": techniques,
               "cpus": os.cpu_count(), "setups": {}}
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp) / "models"
        store = ModelsStore(data_dir)
        refs = sorted((CORRIDOR / "reference").iterdir())
        info = store.create_version("corridor", [(p.name, p.read_bytes()) for p in refs])
        store.train_version("corridor", info.version, techniques=tuple(techniques), seed=0)
        for setup, servers, shared, every in (("single", 1, False, 1), ("single+redis", 1, True, 1),
                                              ("two+redis", 2, True, 1), ("two+redis every 5", 2, True, 5)):
            prefix = f"vprloc-bench:{uuid.uuid4().hex[:10]}:"
            procs = []
            try:
                targets = []
                for i in range(servers):
                    proc, target = start_server(data_dir, args.redis if shared else None, prefix,
                                                Path(tmp) / f"{setup}-{i}.log".replace(" ", "_"), every)
                    procs.append(proc)
                    targets.append(target)
                load_before = os.getloadavg()[0]
                row = asyncio.run(load(targets, args.robots, args.rate, args.seconds, frames, techniques))
                row["load_1min_before"], row["load_1min_after"] = round(load_before, 2), round(os.getloadavg()[0], 2)
                results["setups"][setup] = row
                print(f"{setup:13s} {json.dumps(row)}", flush=True)
            finally:
                for proc in procs:
                    proc.terminate()
                for proc in procs:
                    proc.wait(60)
                if shared:
                    RedisSessionStore(args.redis, prefix=prefix).clear()
    Path(args.out).write_text(json.dumps(with_cpu(results), indent=1))
    results["note"] = "load average of the shared 2-core machine is in each row; compare setups of one run"
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
