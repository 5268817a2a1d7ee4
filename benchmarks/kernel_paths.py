"""Every kernel path of every DrosoNet operation on this CPU, side by side (service/vpr/cpu.py's rules).

    python benchmarks/kernel_paths.py [--places 1000] [--repeats 5]

RegionDrosoNet's layout (82 nets, h = 192) over N places with random int8 weights (speed does not
depend on what was learned); 64 random queries. Per path, forced with ``cpu.forced``: the batch codes
(projection), the batch integer logits (logits, with the gather projection), the batch vote, and one
training epoch of 8 nets (train). Also the raw products the rules cite: torch._int_mm against an fp32
GEMM of the same 64 x 192 x 1000 product, and an fp32 against a bf16 (82, N, 192) x (82, 192, N) bmm.
CPU medians, one thread (the training epoch: every core, nets in threads). Writes
benchmarks/results/kernel_paths.json.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from service.vpr import cpu
from service.vpr.drosonet import DrosoEnsemble, TrainSchedule
from cpu_record import cpu_line, with_cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def cpu_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        c0 = time.thread_time()
        fn()
        times.append(time.thread_time() - c0)
    return float(np.median(times) * 1e3)


def wall_s(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--places", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    n, r = args.places, args.repeats
    ens = DrosoEnsemble(np.repeat(np.arange(41), 2), 41)
    ens.set_weights(rng.normal(0, 0.05, (82, 192, n)).astype(np.float32))
    x = rng.integers(0, 256, (64, 41, 2048), dtype=np.uint8)
    doc: dict = {"places": n, "queries": 64, "ms_per_query": {}, "train_epoch_8_nets_s": {}, "raw": {}}
    for path in cpu.PATHS["projection"]:
        with cpu.forced(projection=path):
            doc["ms_per_query"][f"codes, projection={path}"] = cpu_ms(lambda: ens.codes_batch(x), r) / 64
    for path in cpu.PATHS["logits"]:
        with cpu.forced(projection="gather", logits=path):
            doc["ms_per_query"][f"int8 logits, logits={path}"] = cpu_ms(lambda: ens.int_logits_batch(x), r) / 64
            doc["ms_per_query"][f"vote, logits={path}"] = cpu_ms(lambda: ens.topk_votes_batch(x, 20, 0.5), r) / 64
    doc["ms_per_query"]["vote, one query at a time"] = cpu_ms(lambda: [ens.topk_votes(q, 20, 0.5) for q in x], r) / 64
    small = DrosoEnsemble(np.repeat(np.arange(4), 2), 4)
    xs = rng.integers(0, 256, (n, 4, 2048), dtype=np.uint8)
    for path in cpu.PATHS["train"]:
        with cpu.forced(train=path):
            doc["train_epoch_8_nets_s"][path] = wall_s(lambda: small.train_weights(xs, TrainSchedule(epochs=1)), 1)
    o = torch.from_numpy(rng.integers(0, 2, (64, 192), dtype=np.int8))
    w = torch.from_numpy(rng.integers(-127, 128, (192, 1000), dtype=np.int8))
    of, wf = o.float(), w.float()
    doc["raw"]["int_mm 64x192x1000 ms"] = cpu_ms(lambda: torch._int_mm(o, w), r)
    doc["raw"]["fp32 mm 64x192x1000 ms"] = cpu_ms(lambda: torch.mm(of, wf), r)
    a, b = torch.rand(82, n, 192), torch.rand(82, 192, n)
    torch.set_num_threads(os.cpu_count() or 1)
    doc["raw"]["bmm fp32 (82,N,192)x(82,192,N) s"] = wall_s(lambda: torch.bmm(a, b), 1)
    doc["raw"]["bmm bf16 (82,N,192)x(82,192,N) s"] = wall_s(lambda: torch.bmm(a.bfloat16(), b.bfloat16()), 1)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "kernel_paths.json").write_text(json.dumps(with_cpu(doc), indent=1))
    print(cpu_line())
    for group in ("ms_per_query", "train_epoch_8_nets_s", "raw"):
        for name, value in doc[group].items():
            print(f"{group:22s} {name:42s} {value:10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
