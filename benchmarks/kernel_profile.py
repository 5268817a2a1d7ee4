"""Where the time of RegionDrosoNet's kernels goes, stage by stage (the profile behind kernel_targets.py).

    python benchmarks/kernel_profile.py [--repeats 15]

The model of kernel_targets.py (Nordland tuning places 0..999, default schedule; trained there if
missing), winter frames of the same places at 640x480. One thread, CPU-time medians, each stage run
alone on the inputs the previous stage produced, so the stages add up to a little less than the fused
kernel (it also pays for the caches the stages evict from each other):

- single frame (one query, the 82 nets in turn): x H gathers, the top-50% codes, the sums of the active
  int8 rows (Wq O), the softmax and top-K vote;
- a batch of 16 (net by net, 16 queries per gather): the lane-major copy, x H, codes, Wq O, vote;
- pre-processing per frame (the 256x128 mosaic and the 41 region cells);
- training, per net and epoch at N = 1000: the two GEMMs, the in-place softmax gradient, Adam per net.

Writes benchmarks/results/kernel_profile.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from numba import njit

from service.vpr import _batch_kernels as B
from service.vpr import _kernels as K
from service.vpr.artifacts import load_technique
from service.vpr.images import mosaic
from cpu_record import cpu_line, with_cpu  # noqa: E402
from kernel_targets import MODEL, ensure_model, frames  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


@njit(nogil=True)
def _single(x, region, idx, center, n_active, wq, scale, k, out, acts, cnts, a, stage):
    """Stage ``stage`` of the single-frame kernel for every net (0 x H, 1 codes, 2 Wq O, 3 vote)."""
    n_nets, hidden = idx.shape[0], idx.shape[1]
    sums = np.empty((n_nets, hidden), np.int32)
    f = np.empty(hidden, np.float32)
    keys = np.empty(hidden, np.int32)
    logits, e, gmax, cand, vals = K.vote_scratch(wq.shape[2])
    for t in range(n_nets):
        if stage == 0:
            K._project_sums(x[region[t]], idx[t], sums[t])
        elif stage == 1:
            K._project_sums(x[region[t]], idx[t], sums[t])
            cnts[t] = K._active_units(sums[t], center[t], False, n_active, f, keys, acts[t])
        elif stage == 2:
            K._add_rows(wq[t], acts[t], cnts[t], a[t])
        else:
            K._vote_row(a[t], scale[t], k, logits, e, gmax, cand, vals, out)
    return out


@njit(nogil=True)
def _batch(xw, n_queries, region, idx, center, n_active, wq, scale, k, out, acts, cnts, a, stage):
    """Stage ``stage`` of the batch kernel (0 x H, 1 x H and codes, 2 Wq O, 3 vote), net by net."""
    n_nets, hidden = idx.shape[0], idx.shape[1]
    acc = np.empty((hidden, 4), np.uint64)
    sums = np.empty(hidden, np.int32)
    f = np.empty(hidden, np.float32)
    keys = np.empty(hidden, np.int32)
    logits, e, gmax, cand, vals = K.vote_scratch(wq.shape[2])
    for t in range(n_nets):
        for b in range(xw.shape[1]):
            if stage <= 1:
                B._project_block(xw[region[t], b], idx[t], acc)
            for lane in range(min(B.LANES, n_queries - b * B.LANES)):
                q = b * B.LANES + lane
                if stage == 1:
                    B._lane_sums(acc, lane, sums)
                    cnts[q, t] = K._active_units(sums, center[t], False, n_active, f, keys, acts[q, t])
                elif stage == 2:
                    K._add_rows(wq[t], acts[q, t], cnts[q, t], a[q, t])
                elif stage == 3:
                    K._vote_row(a[q, t], scale[t], k, logits, e, gmax, cand, vals, out[q])
    return out


def cpu_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        c0 = time.thread_time()
        fn()
        times.append(time.thread_time() - c0)
    return float(np.median(times) * 1e3)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args()
    ensure_model()
    torch.set_num_threads(1)
    tech = load_technique(MODEL)
    ens = tech.ensemble
    scale = ens._vote_scale(tech.vote_temperature)
    k, r, t_nets, h, n = tech.top_k, args.repeats, ens.n_nets, ens.hidden, ens.n_places
    queries = frames(64)
    enc = tech.encode_batch(queries)
    doc: dict = {"model": str(MODEL), "single_frame_ms": {}, "batch16_ms_per_query": {}, "pre_processing_ms": {},
                 "training_ms_per_net_epoch": {}}

    cycle = iter(range(10**9))
    acts, cnts = np.zeros((t_nets, h), np.int64), np.zeros(t_nets, np.int64)
    a, out = np.zeros((t_nets, n), np.int16), np.zeros(n)
    common = (ens.region_of_net, ens.idx, ens.center, ens.n_active, ens.wq, scale, k, out, acts, cnts, a)
    x0 = enc[0]
    for stage in (1, 2):
        _single(x0, *common, stage)
    single = doc["single_frame_ms"]
    single["fused match (region_votes)"] = cpu_ms(lambda: tech.match(enc[next(cycle) % 64]), 10 * r)
    for stage, name in enumerate(("x H gathers", "x H + codes", "Wq O (active int8 rows)", "softmax + top-K vote")):
        single[name] = cpu_ms(lambda: _single(x0, *common, stage), 10 * r)

    q = 16
    xw = B.lane_blocks(enc[:q])
    acts_b, cnts_b = np.zeros((q, t_nets, h), np.int64), np.zeros((q, t_nets), np.int64)
    a_b, out_b = np.zeros((q, t_nets, n), np.int16), np.zeros((q, n))
    common_b = (q, ens.region_of_net, ens.idx, ens.center, ens.n_active, ens.wq, scale, k, out_b, acts_b, cnts_b, a_b)
    for stage in (1, 2):
        _batch(xw, *common_b, stage)
    batch = doc["batch16_ms_per_query"]
    batch["fused (topk_votes_batch)"] = cpu_ms(lambda: ens.topk_votes_batch(enc[:q], k, tech.vote_temperature), r) / q
    batch["lane-major copy"] = cpu_ms(lambda: B.lane_blocks(enc[:q]), r) / q
    for stage, name in enumerate(("x H gathers (16 per load)", "x H + codes", "Wq O (active int8 rows)",
                                  "softmax + top-K vote")):
        batch[name] = cpu_ms(lambda: _batch(xw, *common_b, stage), r) / q

    pre = doc["pre_processing_ms"]
    frame = queries[1]
    m = mosaic(frame)
    grids = np.asarray(tech.layout.grids, dtype=np.int64)
    pre["encode (mosaic + 41 cells)"] = cpu_ms(lambda: tech.encode(frame), 10 * r)
    pre["  mosaic (640x480 -> 256x128)"] = cpu_ms(lambda: mosaic(frame), 10 * r)
    pre["  41 region cells"] = cpu_ms(lambda: K.region_cells(m, grids, 32, 64, np.empty((41, 2048), np.uint8)), 10 * r)

    train = doc["training_ms_per_net_epoch"]
    codes = torch.from_numpy(np.ascontiguousarray(ens.codes_batch(enc).numpy()[:, 0]).astype(np.float32))
    c = codes.repeat(-(-n // len(codes)), 1)[:n].contiguous()  # (N, h) binary codes
    w = torch.randn(h, n) * 0.05
    own = np.arange(n)
    grad = torch.zeros(h, n)
    e = np.empty(n, np.float32)
    rows = 262  # the chunk of DrosoEnsemble._train at N = 1000
    logits = torch.empty(rows, n)
    train["forward GEMM C W (N rows)"] = cpu_ms(
        lambda: [torch.mm(c[i:i + rows], w, out=logits[:len(c[i:i + rows])]) for i in range(0, n, rows)], r)
    train["softmax gradient (N rows)"] = cpu_ms(
        lambda: [B.softmax_grad(logits[:len(own[i:i + rows])].numpy(), own[i:i + rows], 1.0 / n, e)
                 for i in range(0, n, rows)], r)
    train["backward GEMM C^T G (N rows)"] = cpu_ms(
        lambda: [grad.addmm_(c[i:i + rows].T, logits[:len(c[i:i + rows])]) for i in range(0, n, rows)], r)
    wp = torch.zeros(t_nets, h, n, requires_grad=True)
    wp.grad = torch.zeros_like(wp)
    opt = torch.optim.Adam([wp], lr=1e-2, fused=True)
    train["Adam (fused), per net"] = cpu_ms(opt.step, max(3, r // 3)) / t_nets
    train["codes of N places, per net"] = cpu_ms(lambda: ens.codes_batch(enc), max(3, r // 3)) / 64 * n / t_nets

    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "kernel_profile.json").write_text(json.dumps(with_cpu(doc), indent=1))
    print(cpu_line())
    for group, rows_ in doc.items():
        if isinstance(rows_, dict) and group != "cpu":
            print(group)
            for name, value in rows_.items():
                print(f"  {name:40s} {value:8.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
