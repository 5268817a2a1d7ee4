"""Technique worker processes: the server-side CPU that handing a frame to a worker costs.

With ``VPRLOC_PROCESS_TECHNIQUES`` a frame's JPEG bytes go to a worker
process, which decodes and scores it; what the server's own process spends per frame on that hand-off
competes with gRPC and the sessions for its one GIL. This benchmark measures it for two transports in
the same run, on the same map and frames:

- ``ProcessPoolExecutor`` (the standard library: a feeder thread pickles each call into a pipe, a
  manager thread reads results and wakes the event loop; the baseline);
- :class:`service.serving.pools.ProcessTechniquePool` (the event loop writes and reads each worker's
  socket itself).

Both run the same function in the worker (``technique_process.score``: decode a 640x480 colour JPEG and
score it with RegionDrosoNet on a map of ``--places`` places), ``--concurrency`` frames in flight on 2
workers. Reported: the server process's CPU per frame (``getrusage(RUSAGE_SELF)``: the event loop and
its threads, not the workers), frames per second, and the ratio. Results go to
``benchmarks/results/worker_ipc.json``.

    python benchmarks/worker_ipc.py
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import resource
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from cpu_record import with_cpu  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

RESULTS = REPO / "benchmarks" / "results"
TECH = "region_drosonet"


def build_store(data_dir: Path, places: int) -> None:
    from service.store import ModelsStore

    rng = np.random.default_rng(0)
    refs = [cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC)
            for _ in range(places)]
    store = ModelsStore(data_dir)
    info = store.create_version("ipc", [(f"p{i:05d}.png", cv2.imencode(".png", im)[1].tobytes())
                                        for i, im in enumerate(refs)])
    store.train_version("ipc", info.version, techniques=(TECH,), params={TECH: {"epochs": 2, "lr": 1e-2}})


def frames(n: int) -> list[bytes]:
    rng = np.random.default_rng(1)
    out = []
    for _ in range(n):
        im = cv2.resize(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC)
        im = cv2.add(im, rng.integers(0, 12, im.shape, dtype=np.uint8))
        out.append(cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
    return out


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


async def drive(submit, jpegs: list[bytes], n: int, concurrency: int) -> dict:
    sem = asyncio.Semaphore(concurrency)

    async def one(i: int):
        async with sem:
            await submit(i, jpegs[i % len(jpegs)])

    await asyncio.gather(*(one(i) for i in range(2 * concurrency)))  # warm
    c0, t0 = cpu_s(), time.perf_counter()
    await asyncio.gather(*(one(i) for i in range(n)))
    wall, cpu = time.perf_counter() - t0, cpu_s() - c0
    return {"frames": n, "frames_per_s": n / wall, "server_cpu_ms_per_frame": cpu / n * 1e3}


async def run_ppe(data_dir: str, jpegs, n, concurrency, workers) -> dict:
    from service.serving import technique_process

    ex = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             initializer=technique_process.init, initargs=(data_dir, 10 << 20, 40_000_000))
    loop = asyncio.get_running_loop()

    async def submit(i, data):
        await loop.run_in_executor(ex, technique_process.score, "ipc", 1, TECH, i, data, None)

    try:
        return await drive(submit, jpegs, n, concurrency)
    finally:
        ex.shutdown()


async def run_pool(data_dir: str, jpegs, n, concurrency, workers) -> dict:
    from service.serving.frames import FrameInput
    from service.serving.pools import ProcessTechniquePool

    pool = ProcessTechniquePool(TECH, workers, 10 * concurrency, data_dir, 10 << 20, 40_000_000)
    await pool.start()
    await pool.warm("ipc", 1)

    async def submit(i, data):
        await pool.run_frame("ipc", 1, FrameInput(i, encoded=data))

    try:
        return await drive(submit, jpegs, n, concurrency)
    finally:
        pool.shutdown()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--places", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--concurrency", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of each transport")
    ap.add_argument("--json", default=str(RESULTS / "worker_ipc.json"))
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="vprloc-ipc-") as tmp:
        t0 = time.perf_counter()
        build_store(Path(tmp), args.places)
        print(f"map of {args.places} places trained in {time.perf_counter() - t0:.1f} s")
        jpegs = frames(20)
        rounds = {"ProcessPoolExecutor": [], "ProcessTechniquePool": []}
        for _ in range(args.rounds):
            rounds["ProcessPoolExecutor"].append(asyncio.run(run_ppe(tmp, jpegs, args.frames, args.concurrency,
                                                                     args.workers)))
            rounds["ProcessTechniquePool"].append(asyncio.run(run_pool(tmp, jpegs, args.frames, args.concurrency,
                                                                       args.workers)))
    med = {k: {m: float(np.median([r[m] for r in v])) for m in ("frames_per_s", "server_cpu_ms_per_frame")}
           for k, v in rounds.items()}
    ratio = med["ProcessPoolExecutor"]["server_cpu_ms_per_frame"] / med["ProcessTechniquePool"]["server_cpu_ms_per_frame"]
    print(f"\n{args.frames} frames per round, {args.rounds} rounds each, {args.concurrency} in flight, "
          f"{args.workers} workers, load avg {os.getloadavg()[0]:.1f}")
    print(f"{'transport':24s} {'server CPU ms/frame':>20s} {'frames/s':>10s}   (medians)")
    for k, v in med.items():
        print(f"{k:24s} {v['server_cpu_ms_per_frame']:20.3f} {v['frames_per_s']:10.0f}")
    print(f"server CPU per frame: ProcessPoolExecutor / ProcessTechniquePool = x{ratio:.2f}")
    result = {"config": vars(args), "rounds": rounds, "median": med, "cpu_ratio": ratio,
              "loadavg_after": os.getloadavg(), "cpu_count": os.cpu_count()}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(with_cpu(result), indent=2))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
