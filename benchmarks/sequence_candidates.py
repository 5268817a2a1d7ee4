"""SIC, MuSIC and A-MuSIC keeping candidate sets against keeping whole vectors, on real Nordland data.

A method with ``candidates=M`` stores each frame as its M best places with the vector's mean, std
and floor (``service/vpr/candidates.py``); a window with no kept place is filled (``--fill``: the
expected maximum of places not kept, capped at the floor, or the floor itself) instead of its true
maximum. This measures what that changes: for each method and M, R@1, both AUCs, and the
fraction of frames whose match equals the whole-vector method's match, plus how often the true
place (tolerance 1) is among a frame's M best (what the fill of the other windows depends on).

Protocol (docs/design.md, "Evaluation protocol"): M is chosen on the tuning block (places 0..999) and reported on the
validation block (1000..1999); winter queries against summer references, tolerance 1. The
techniques' similarity matrices come from ``quality_cache.py`` (computed once, cached).

Below M = 200 the method also searches only M candidates (K = min(200, M)); the rows "whole vectors
with K = M" separate that from the fill. At N = 1000 an M of 50 keeps 5% of the map; the large-map
default (M = 200 of more than 20 000 places) keeps 1% or less, so the small M here stand in for the
kept fraction of a large map (``sequence_candidates_large.py`` measures 100 000 places). The default
M is the smallest within 0.01 R@1 of whole vectors for every method on the tuning block.

    python benchmarks/sequence_candidates.py                 # both blocks
    python benchmarks/sequence_candidates.py --blocks tuning
    python benchmarks/sequence_candidates.py --fill floor    # windows with no kept place read the floor

Writes benchmarks/results/sequence_candidates.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from quality_cache import technique_run  # noqa: E402
from quality_protocol import rdn_params  # noqa: E402

from service.vpr.evaluation import evaluate_methods  # noqa: E402
from service.vpr.metrics import GroundTruth  # noqa: E402
from service.vpr.sequence import bank, sic  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

BLOCKS = {"tuning": 0, "validation": 1000}
COUNT = 1000
TECHNIQUES = ("region_drosonet", "hog", "sad")
METHODS = ("sic(region_drosonet)", "sic(hog)", "music(region_drosonet,hog,sad)",
           "a_music(region_drosonet,hog,sad)")
KEPT = (0, 25, 50, 100, 200, 500)


def with_candidates(method: str, m: int) -> str:
    return method[:-1] + f";candidates={m})"


def true_in_top(sim: np.ndarray, m: int, tol: int = 1) -> float:
    """Fraction of queries whose true place (within ``tol``) is among the frame's ``m`` best."""
    n = sim.shape[1]
    top = np.argpartition(-sim, m - 1, axis=1)[:, :m] if m < n else np.tile(np.arange(n), (len(sim), 1))
    truth = np.arange(len(sim))[:, None]
    return float(np.mean((np.abs(top - truth) <= tol).any(axis=1)))


def run_block(name: str, start: int, say, fill: str) -> dict:
    runs = {t: technique_run(t, start, COUNT, rdn_params("default") if t == "region_drosonet" else {}, say=say)
            for t in TECHNIQUES}  # the quality protocol's cache entries
    gt = GroundTruth.from_tolerance(COUNT, COUNT, 1)
    out: dict = {"true_place_in_top_m": {t: {m: true_in_top(runs[t].similarity, m) for m in KEPT if m}
                                         for t in TECHNIQUES}, "methods": {}}
    for method in METHODS:
        names = [with_candidates(method, m) if m else method.replace(")", ";candidates=0)") for m in KEPT]
        res = evaluate_methods(names, runs, gt)
        whole = res[names[0]]
        rows = {}
        for m, nm in zip(KEPT, names):
            r = res[nm]
            d = r.to_dict(per_query=False)
            rows[m] = {"recall_at_1": d["recall_at_1"], "auc": d["auc"], "auc_vprbench": d["auc_vprbench"],
                       "same_match_as_whole": float(np.mean(r.matches == whole.matches))}
            say(f"{name} {method} M={m or 'whole'}: {rows[m]}")
        # below K = 200 a method also searches only M candidates: the whole-vector method with K = M
        # separates that from the floor
        names_k = {m: method[:-1] + f";k={m};candidates=0)" for m in KEPT if 0 < m < 200}
        res_k = evaluate_methods(list(names_k.values()), runs, gt)
        for m, nm in names_k.items():
            d = res_k[nm].to_dict(per_query=False)
            rows[m]["whole_with_k_equal_m"] = {"recall_at_1": d["recall_at_1"], "auc_vprbench": d["auc_vprbench"]}
        out["methods"][method] = rows
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blocks", nargs="+", default=list(BLOCKS), choices=list(BLOCKS))
    ap.add_argument("--fill", choices=sic.FILLS, default=sic.FILL,
                    help="how a window with no kept place is read (service/vpr/sequence/sic.py FILL)")
    ap.add_argument("--out", type=Path, default=None,
                    help="default: benchmarks/results/sequence_candidates.json (_floor.json with --fill floor)")
    args = ap.parse_args()
    if args.out is None:
        tail = "" if args.fill == "expected" else f"_{args.fill}"
        args.out = REPO / "benchmarks" / "results" / f"sequence_candidates{tail}.json"
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    def say(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    res = {"protocol": "winter vs summer, tolerance 1; M chosen on tuning, reported on validation",
           "load_avg_1m_start": os.getloadavg()[0], "blocks": {}}
    bank.FILL = args.fill  # SICBank reads it
    res["fill"] = args.fill
    for b in args.blocks:
        res["blocks"][b] = run_block(b, BLOCKS[b], say, args.fill)
    for b, block in res["blocks"].items():
        print(f"\n{b} block: R@1 / AUC (VPR-Bench) / same match as whole, by kept places M")
        print(f"{'method':36s} " + " ".join(f"{'M=' + str(m) if m else 'whole':>20s}" for m in KEPT))
        for method, rows in block["methods"].items():
            cells = " ".join(f"{r['recall_at_1']:.3f}/{r['auc_vprbench']:.3f}/{r['same_match_as_whole']:.2f}"
                             .rjust(20) for r in rows.values())
            print(f"{method:36s} {cells}")
            cells = " ".join((f"{r['whole_with_k_equal_m']['recall_at_1']:.3f}/"
                              f"{r['whole_with_k_equal_m']['auc_vprbench']:.3f}" if "whole_with_k_equal_m" in r
                              else "").rjust(20) for r in rows.values())
            print(f"{'  whole vectors with K = M':36s} {cells}")
        print("true place (±1) among the M best: " + "; ".join(
            f"{t} " + " ".join(f"{m}:{v:.2f}" for m, v in d.items()) for t, d in block["true_place_in_top_m"].items()))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(with_cpu(res), indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
