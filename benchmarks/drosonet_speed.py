"""RegionDrosoNet speed: single-query latency (one thread) against a straightforward per-net PyTorch
implementation of the same function (the default vote temperature) measured in the same run, batch
throughput (both cores), model size, the CPU and the kernel paths chosen for it.

    python benchmarks/drosonet_speed.py [--places 1000] [--repeats 300]

Frames are 640x480 grayscale, already decoded (the issue's setting); the map is N places. Weights come
from a short training run: speed does not depend on what was learned. Prints a table and writes
benchmarks/results/drosonet_speed.json. The machine is shared: medians, and ratios against the
baseline measured in the same run.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from service.vpr import _kernels
from service.vpr.images import mosaic
from service.vpr.techniques import make_technique
from cpu_record import cpu_line, cpu_record  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [cv2.resize(rng.integers(0, 256, (12, 16), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC)
            for _ in range(n)]


CPU_TIMES: dict[int, float] = {}


def median_ms(fn, repeats: int) -> float:
    """Median wall-clock ms of ``fn``; the median of this thread's CPU time is kept in CPU_TIMES
    (on a shared machine the wall clock includes time the thread was descheduled)."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.thread_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    CPU_TIMES[id(fn)] = float(np.median(cpu) * 1e3)
    return float(np.median(wall) * 1e3)


def timed(fn, repeats: int) -> dict:
    """{"wall_ms", "cpu_ms"} medians of one function."""
    wall = median_ms(fn, repeats)
    return {"wall_ms": wall, "cpu_ms": CPU_TIMES.pop(id(fn))}


class PerNetTorch:
    """The straightforward implementation: a Python loop over the 82 nets, each a dense H matmul, a
    top-50% threshold and a dynamically quantised int8 ``nn.Linear`` (the thesis's PyTorch setup),
    then softmax of the logits over the technique's vote temperature, top-K and the sum."""

    def __init__(self, tech):
        ens = tech.ensemble
        self.layout, self.k, self.temperature = tech.layout, tech.top_k, tech.vote_temperature
        self.nets = []
        for t in range(ens.n_nets):
            h = torch.zeros(2048, ens.hidden)
            h[torch.from_numpy(ens.idx[t].astype(np.int64)).reshape(-1),
              torch.arange(ens.hidden).repeat_interleave(ens.fan_in)] = 1.0
            lin = torch.nn.Linear(ens.hidden, ens.n_places, bias=False)
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(ens.wq[t].astype(np.float32).T * ens.scale[t]))
            qlin = torch.ao.quantization.quantize_dynamic(torch.nn.Sequential(lin), {torch.nn.Linear}, dtype=torch.qint8)
            self.nets.append((int(ens.region_of_net[t]), h, torch.from_numpy(ens.center[t]), qlin))
        self.n_active = ens.n_active
        self.n_places = ens.n_places

    @torch.no_grad()
    def score(self, image: np.ndarray) -> np.ndarray:
        regions = torch.from_numpy(self.layout.regions(image).astype(np.float32))
        votes = torch.zeros(self.n_places)
        for region, h, center, qlin in self.nets:
            f = regions[region] @ h - center
            thr = torch.topk(f, self.n_active).values[-1]
            o = (f >= thr).float()
            s = torch.softmax(qlin(o[None])[0] / self.temperature, dim=0)
            top = torch.topk(s, self.k)
            votes.index_add_(0, top.indices, top.values)
        return votes.numpy()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--places", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=300)
    ap.add_argument("--batch", type=int, default=2000, help="queries for the throughput run")
    args = ap.parse_args()

    refs = frames(args.places)
    tech = make_technique("region_drosonet", epochs=2, lr=1e-2).fit(refs)
    queries = frames(64, seed=1)
    q = queries[0]
    ens = tech.ensemble

    # -- one thread ----------------------------------------------------------------------------------
    torch.set_num_threads(1)
    import numba

    numba.set_num_threads(1)
    x = tech.encode(q)
    x16 = tech.encode_batch(queries[:16])
    x64 = tech.encode_batch(queries)
    f = np.empty((ens.n_nets, ens.hidden), np.float32)
    o = np.empty((ens.n_nets, ens.hidden), np.uint8)
    lg = np.empty((ens.n_nets, args.places), np.float32)
    r = args.repeats
    m = mosaic(q)
    grids = np.asarray(tech.layout.grids, dtype=np.int64)
    _kernels.project(x, ens.region_of_net, ens.idx, ens.center, f)
    _kernels.binarize(f, ens.n_active, o)
    acc = ens.int_logits_batch(x[None]).numpy()
    # The stages alone, on one query (warm caches; the fused match streams them per net)
    parts = {
        "pre-processing (41 regions)": timed(lambda: tech.encode(q), r),
        "  of which mosaic shrink": timed(lambda: mosaic(q), r),
        "  of which 41 cells": timed(lambda: _kernels.region_cells(m, grids, 32, 64, np.empty((41, 2048), np.uint8)), r),
        "H projection (82 nets)": timed(lambda: _kernels.project(x, ens.region_of_net, ens.idx, ens.center, f), r),
        "top-50% codes": timed(lambda: _kernels.binarize(f, ens.n_active, o), r),
        "int8 W O": timed(lambda: _kernels.int8_logits(o, ens.wq, ens.scale, lg), r),
        "softmax + top-K vote": timed(
            lambda: _kernels.int_topk_vote_batch(acc, ens.scale, tech.top_k, np.empty((1, args.places))), r),
        "match (fused nets + vote)": timed(lambda: tech.match(x), r),
    }
    # The batch paths, one thread, per query (service/vpr/cpu.py chooses the kernels)
    batch_parts = {
        "match, batch of 16": timed(lambda: ens.topk_votes_batch(x16, tech.top_k, tech.vote_temperature), max(5, r // 10)),
        "int8 logits, batch of 64": timed(lambda: ens.int_logits_batch(x64), max(5, r // 20)),
        "codes (x H, top 50%), batch of 64": timed(lambda: ens.codes_batch(x64), max(5, r // 20)),
    }
    for name, size in (("match, batch of 16", 16), ("int8 logits, batch of 64", 64), ("codes (x H, top 50%), batch of 64", 64)):
        batch_parts[name] = {k: v / size for k, v in batch_parts[name].items()}
    # frame -> voted match, a different query frame each call (as a robot's stream is)
    cycle = iter(range(10**9))
    ours_t = timed(lambda: tech.score(queries[next(cycle) % len(queries)]), r)
    baseline = PerNetTorch(tech)
    base_t = timed(lambda: baseline.score(queries[next(cycle) % len(queries)]), max(20, r // 10))
    ours, base_ms = ours_t["wall_ms"], base_t["wall_ms"]
    agree = np.mean([np.argmax(baseline.score(im)) == np.argmax(tech.score(im)) for im in queries[:20]])

    # -- both cores ----------------------------------------------------------------------------------
    # both cores: one thread per chunk of queries (parallel_map, VPRLOC_THREADS = cores); torch stays at
    # one intra-op thread, as the CLI and the server set it, so the two levels do not oversubscribe
    batch = [queries[i % len(queries)] for i in range(args.batch)]
    tech.score_batch(batch[:64])
    t0 = time.perf_counter()
    tech.score_batch(batch)
    throughput = args.batch / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    enc = tech.encode_batch(batch)
    enc_qps = args.batch / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    tech.match_batch(enc)
    match_qps = args.batch / (time.perf_counter() - t0)

    cpu = cpu_record()
    result = {
        "machine": {"cpu": cpu["model"] or platform.processor() or platform.machine(), "flags": cpu["flags"],
                    "torch_capability": cpu["torch_capability"], "kernels": cpu["kernels"], "cores": os.cpu_count(),
                    "load_avg_1m": os.getloadavg()[0]},
        "places": args.places,
        "single_query_ms": {"region_drosonet": ours_t, "per_net_pytorch_baseline": base_t,
                            "speedup_wall": base_ms / ours, "speedup_cpu": base_t["cpu_ms"] / ours_t["cpu_ms"],
                            "argmax_agreement": float(agree), "parts": parts,
                            "batch_one_thread_per_query": batch_parts},
        "batch_queries_per_s": {"end_to_end": throughput, "pre_processing_only": enc_qps, "match_only": match_qps},
        "model_bytes_int8": tech.nbytes(),
        "thesis": {"region_drosonet_ms": 9.0, "voting32_ms": 3.0, "drosonet_ms": 1.0, "cpu": "Intel 12900K"},
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "drosonet_speed.json").write_text(json.dumps(result, indent=1))
    print(cpu_line())
    print(f"RegionDrosoNet, N={args.places}, 640x480 grayscale frame, one thread (load avg {result['machine']['load_avg_1m']:.1f})")
    print(f"{'stage':32s} {'wall ms':>9s} {'cpu ms':>9s}   (medians)")
    for name, t in parts.items():
        print(f"{name:32s} {t['wall_ms']:9.3f} {t['cpu_ms']:9.3f}")
    for name, t in batch_parts.items():
        print(f"{name + ' /query':32s} {t['wall_ms']:9.3f} {t['cpu_ms']:9.3f}")
    print(f"{'score (frame -> voted match)':32s} {ours:9.3f} {ours_t['cpu_ms']:9.3f}")
    print(f"{'per-net PyTorch baseline':32s} {base_ms:9.3f} {base_t['cpu_ms']:9.3f}   speed-up x{base_ms / ours:.1f} "
          f"(cpu x{base_t['cpu_ms'] / ours_t['cpu_ms']:.1f}), argmax agreement {agree:.2f} (same function)")
    print("thesis (12900K): 9 ms per match")
    print(f"batch, both cores: {throughput:.0f} queries/s end to end "
          f"(pre-processing alone {enc_qps:.0f}/s, nets+vote alone {match_qps:.0f}/s)")
    print(f"model size (int8): {tech.nbytes() / 1e6:.2f} MB ({tech.nbytes() / 2**20:.2f} MiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
