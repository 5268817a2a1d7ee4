"""Can RegionDrosoNet grow without a full retrain? Warm-started output columns, on the tuning block.

A map of summer places ``start .. start+499`` is extended by ``start+500 .. start+999``; winter
``start .. start+999`` are the queries (tolerance 1). Against the map trained on all 1000 places at
once (the default schedule, Adam lr 1e-2 x 60 full-batch epochs). Two ways to train only what the
new places need, each a grid:

- ``columns``: the 500 old output columns of every net frozen, the new ones trained on the full
  loss (every place's cross-entropy over all 1000 places; the old columns' share of each softmax
  is computed once, so an epoch costs N x 500 instead of N x N). The new columns start where a
  full training would start them (``DrosoEnsemble.initial_weights``).
- ``columns+joint``: that for E1 epochs, then all columns fine-tuned together for E2 epochs at a
  lower learning rate (a warm start of the full training).

Times are the training alone, in the same process as the full build's, on one machine: their
ratio is the figure. R@1 is split into old-place and new-place queries: where the extension fails,
it is the old places' queries that the new columns claim.

This is an experiment, not a feature: no configuration reached the full build's R@1 within 0.02
in less than its time (results JSON), so ``vprloc map extend`` retrains RegionDrosoNet on all
places (``ModelsStore._extension_fit``) and appends only the descriptor techniques.

    python benchmarks/region_drosonet_extend.py [--start 0]

Writes benchmarks/results/region_drosonet_extend.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from quality_cache import block  # noqa: E402

from service.vpr.drosonet import DrosoEnsemble  # noqa: E402
from service.vpr.evaluation import images_for  # noqa: E402
from service.vpr.metrics import GroundTruth, evaluate_similarity  # noqa: E402
from service.vpr.techniques import make_technique  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

COLUMNS = ((0.01, 10), (0.01, 20), (0.01, 30), (0.01, 60), (0.02, 20), (0.02, 60))
JOINT = ((20, 10, 0.002), (20, 20, 0.002), (10, 10, 0.001), (0, 20, 0.003))


def float_weights(ens: DrosoEnsemble) -> np.ndarray:
    """The installed W as float32 (T, h, N), dequantised."""
    return ens.wq.astype(np.float32) * ens.scale[:, None, None] if ens.quantize else np.array(ens.w)


def codes_of(ens: DrosoEnsemble, x: np.ndarray) -> torch.Tensor:
    nets = np.arange(ens.n_nets)
    codes = torch.cat([ens.codes_batch(x[i:i + 1024], nets=nets) for i in range(0, len(x), 1024)])
    return codes.permute(1, 0, 2).to(torch.bfloat16).contiguous()  # (T, N, h)


def train_columns(ens: DrosoEnsemble, codes: torch.Tensor, w_old: np.ndarray, epochs: int, lr: float) -> np.ndarray:
    """W (T, h, N) with the old columns frozen and the new ones trained on the full loss."""
    n, n0 = codes.shape[1], w_old.shape[2]
    old = torch.from_numpy(w_old).to(torch.bfloat16)
    lse_old = torch.logsumexp(torch.bmm(codes, old).to(torch.float32), dim=2)  # (T, N), once
    w = torch.stack([ens.initial_weights(t, n)[:, n0:] for t in range(ens.n_nets)]).contiguous()
    w.grad = torch.zeros_like(w)
    opt = torch.optim.Adam([w], lr=lr, fused=True)
    own_rows, own_cols = torch.arange(n0, n), torch.arange(n - n0)
    for _ in range(epochs):
        logits = torch.bmm(codes, w.detach().to(torch.bfloat16)).to(torch.float32)  # (T, N, m)
        lse = torch.logaddexp(lse_old, torch.logsumexp(logits, dim=2))
        grad = torch.exp(logits - lse[:, :, None])
        grad[:, own_rows, own_cols] -= 1.0
        w.grad.copy_(torch.bmm(codes.transpose(1, 2), grad.to(torch.bfloat16).mul_(1.0 / n)).to(torch.float32))
        opt.step()
    return np.concatenate([w_old, w.detach().numpy()], axis=2)


def train_joint(ens: DrosoEnsemble, codes: torch.Tensor, w: np.ndarray, epochs: int, lr: float) -> np.ndarray:
    """All columns from ``w``, the full training's loss and update (Adam, full batch)."""
    n = codes.shape[1]
    w_t = torch.from_numpy(np.array(w, dtype=np.float32))
    w_t.grad = torch.zeros_like(w_t)
    opt = torch.optim.Adam([w_t], lr=lr, fused=True)
    own = torch.arange(n)
    for _ in range(epochs):
        grad = torch.softmax(torch.bmm(codes, w_t.detach().to(torch.bfloat16)), dim=2, dtype=torch.float32)
        grad[:, own, own] -= 1.0
        w_t.grad.copy_(torch.bmm(codes.transpose(1, 2), grad.to(torch.bfloat16).mul_(1.0 / n)).to(torch.float32))
        opt.step()
    return w_t.detach().numpy()


def quality(w: np.ndarray, queries, gt) -> dict:
    tech = make_technique("region_drosonet")
    tech.ensemble.set_weights(w)
    tech._n_places = w.shape[2]
    sim = np.concatenate([tech.score_batch(queries[i:i + 256]) for i in range(0, len(queries), 256)])
    r = evaluate_similarity(sim, gt)
    ok = np.abs(sim.argmax(axis=1) - np.arange(len(sim))) <= 1
    half = len(sim) // 2
    return {"recall_at_1": r["recall_at_1"], "auc_vprbench": r["auc_vprbench"], "auc": r["auc"],
            "recall_at_1_old_places": float(ok[:half].mean()), "recall_at_1_new_places": float(ok[half:].mean())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "region_drosonet_extend.json")
    args = ap.parse_args()
    refs, queries = block(args.start, 1000)
    spec = make_technique("region_drosonet").input_spec()
    refs, queries = images_for(refs, spec), images_for(queries, spec)
    gt = GroundTruth.from_tolerance(1000, 1000, 1)
    res: dict = {"start": args.start, "load_avg_1m_start": os.getloadavg()[0], "columns": {}, "columns+joint": {}}

    t0 = time.perf_counter()
    full = make_technique("region_drosonet").fit(refs)
    full_s = time.perf_counter() - t0
    res["full"] = {"train_seconds": full_s, **quality(float_weights(full.ensemble), queries, gt)}
    print(f"full: {res['full']}", flush=True)
    base = make_technique("region_drosonet").fit(refs[:500])
    w_old = float_weights(base.ensemble)
    ens = base.ensemble
    with torch.no_grad():
        t0 = time.perf_counter()
        codes = codes_of(ens, base._inputs(refs))
        res["codes_seconds"] = time.perf_counter() - t0
        for lr, epochs in COLUMNS:
            t0 = time.perf_counter()
            w = train_columns(ens, codes, w_old, epochs, lr)
            s = time.perf_counter() - t0 + res["codes_seconds"]
            row = {"seconds": s, "over_full": s / full_s, **quality(w, queries, gt)}
            res["columns"][f"lr={lr:g} epochs={epochs}"] = row
            print(f"columns lr={lr:g} epochs={epochs}: {row}", flush=True)
        for e1, e2, lr2 in JOINT:
            t0 = time.perf_counter()
            w = train_columns(ens, codes, w_old, e1, 0.01) if e1 else train_columns(ens, codes, w_old, 0, 0.01)
            w = train_joint(ens, codes, w, e2, lr2)
            s = time.perf_counter() - t0 + res["codes_seconds"]
            row = {"seconds": s, "over_full": s / full_s, **quality(w, queries, gt)}
            res["columns+joint"][f"columns {e1} epochs, then joint {e2} at lr={lr2:g}"] = row
            print(f"columns {e1} + joint {e2} lr={lr2:g}: {row}", flush=True)
    res["load_avg_1m_end"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(with_cpu(res), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
