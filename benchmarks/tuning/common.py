"""Shared plumbing of the tuning scripts (``benchmarks/tuning/``): the Nordland blocks, cached
per-net RegionDrosoNet logits, cached similarity matrices and the metrics.

Every script here reads the tuning block (places 0..999, winter queries against the summer map,
tolerance 1) unless told ``--start 1000``, which only ``report.py`` does, once, after every choice.
RegionDrosoNet's per-net integer logits ``Wq O`` (Q, T, N) int16 and their scales are cached per
training schedule, so a vote rule is measured without re-fitting or re-scoring.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from quality_cache import CACHE, block  # noqa: E402

from service.vpr.metrics import GroundTruth, evaluate_similarity  # noqa: E402

RESULTS = REPO / "benchmarks" / "results" / "tuning"
TUNING, VALIDATION = 0, 1000
COUNT = 1000


def check_block(start: int, allow_validation: bool = False) -> None:
    if start != TUNING and not allow_validation:
        raise SystemExit("a tuning script reads the tuning block only (places 0..999)")


def ground_truth(n: int = COUNT) -> GroundTruth:
    return GroundTruth.from_tolerance(n, n, 1)


def metrics(sim: np.ndarray, gt: GroundTruth) -> dict[str, float]:
    m = evaluate_similarity(sim, gt)
    return {"recall_at_1": round(float(m["recall_at_1"]), 4), "auc_vprbench": round(float(m["auc_vprbench"]), 4),
            "auc": round(float(m["auc"]), 4)}


def rdn_logits(start: int, epochs: int, lr: float, seed: int = 0, extra: dict | None = None,
               say=print) -> tuple[np.ndarray, np.ndarray, float]:
    """(int logits (Q, T, N) int16, per-net scales (T,), fit seconds) of RegionDrosoNet trained with
    ``epochs`` x ``lr`` (full batch) on block ``start``'s summer frames, scoring its winter frames."""
    params: dict[str, Any] = {"epochs": int(epochs), "lr": float(lr), **(extra or {})}
    text = json.dumps({"p": params, "s": start, "c": COUNT, "seed": seed}, sort_keys=True)
    key = hashlib.sha1(text.encode()).hexdigest()[:10]
    path = CACHE / f"rdn_logits_{start}_{key}.npz"
    if path.exists():
        z = np.load(path)
        return z["a"], z["scale"], float(z["fit_seconds"])
    import torch

    from service.vpr.evaluation import images_for
    from service.vpr.techniques import make_technique

    torch.set_num_threads(1)
    refs, queries = block(start, COUNT)
    tech = make_technique("region_drosonet", seed=seed, **params)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    tech.fit(images_for(refs, tech.input_spec()))
    fit = time.perf_counter() - t0
    enc = tech.encode_batch(images_for(queries, tech.input_spec()))
    a = np.concatenate([tech.ensemble.int_logits_batch(enc[i:i + 100]).numpy() for i in range(0, len(enc), 100)])
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez(path, a=a, scale=tech.ensemble.scale, fit_seconds=fit)
    say(f"[{time.strftime('%H:%M:%S')}] region_drosonet {params} block {start}: fit {fit:.0f} s (load {load:.1f})")
    return a, tech.ensemble.scale, fit


def write(name: str, doc: dict) -> Path:
    from cpu_record import with_cpu

    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    doc.setdefault("load_avg", [round(v, 2) for v in os.getloadavg()])
    path.write_text(json.dumps(with_cpu(doc), indent=1))
    print(f"wrote {path.relative_to(REPO)}")
    return path
