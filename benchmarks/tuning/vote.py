"""RegionDrosoNet's vote rule, K and weights, chosen on the Nordland tuning block (places 0..999).

Reads the per-net integer logits of the schedule ``schedule.py`` chose (``common.rdn_logits``, no
re-fitting) and scores every vote of the grid (``service/vpr/votes.py``): the softmax at several
temperatures (T = 1 is the thesis), Borda, and reciprocal rank fusion at several offsets, each at
K in 10, 20, 50. Then the best softmax and the best rank vote are checked under SIC and MuSIC
(with HOG and SAD, the sequence defaults in code at the time of the run): reported, not used.

Rule, fixed before the run: the largest single-frame R@1; among the votes within 0.005 of it, the
largest standard AUC; then the thesis's K = 20.

    nice -n 10 python benchmarks/tuning/vote.py

Writes benchmarks/results/tuning/vote.json.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from common import RESULTS, TUNING, ground_truth, metrics, rdn_logits, write  # noqa: E402

from service.vpr import votes  # noqa: E402

GRID = ([("softmax", k, {"temperature": t}) for k in (10, 20, 50) for t in (1.0, 0.5, 0.25)]
        + [("borda", k, {}) for k in (10, 20, 50)]
        + [("reciprocal", k, {"offset": o}) for k in (10, 20, 50) for o in (0.0, 5.0, 20.0)])


def vote_matrix(a, scale, rule: str, k: int, temperature: float = 1.0, offset: float = 0.0):
    """(Q, N) votes of (Q, T, N) logits, 50 queries at a time (the float64 temporaries stay small)."""
    out = []
    for i in range(0, a.shape[0], 50):
        if rule == "softmax":
            out.append(votes.softmax_vote(a[i:i + 50], scale, k, temperature))
        else:
            out.append(votes.rank_vote(a[i:i + 50], rule, k, offset))
    return np.concatenate(out)


def chosen_schedule() -> tuple[float, int]:
    doc = json.loads((RESULTS / "schedule.json").read_text())
    return float(doc["winner"]["lr"]), int(doc["winner"]["epochs"])


def main() -> None:
    gt = ground_truth()
    lr, epochs = chosen_schedule()
    a, scale, _ = rdn_logits(TUNING, epochs, lr)
    grid = []
    for rule, k, kw in GRID:
        m = metrics(vote_matrix(a, scale, rule, k, **kw), gt)
        grid.append({"vote": rule, "top_k": k, **kw, **m})
        print(f"[{time.strftime('%H:%M:%S')}] {rule:10s} K={k:<3d} {kw}: R@1 {m['recall_at_1']:.3f} "
              f"aucVB {m['auc_vprbench']:.3f} auc {m['auc']:.3f}", flush=True)
    best = max(r["recall_at_1"] for r in grid)
    near = [r for r in grid if r["recall_at_1"] >= best - 0.005]
    win = max(near, key=lambda r: (r["auc"], r["top_k"] == 20))
    # the check under SIC and MuSIC (reported only)
    from quality_cache import technique_run
    from sequence_corridor import run

    from service.vpr.sequence import SIC, MuSIC

    hog = technique_run("hog", TUNING, 1000).similarity
    sad = technique_run("sad", TUNING, 1000).similarity
    check = {}
    soft = max((r for r in grid if r["vote"] == "softmax"), key=lambda r: r["recall_at_1"])
    rank = max((r for r in grid if r["vote"] != "softmax"), key=lambda r: r["recall_at_1"])
    for label, r in (("best softmax", soft), ("best rank vote", rank)):
        kw = {k: r[k] for k in ("temperature", "offset") if k in r}
        mats = {"region_drosonet": vote_matrix(a, scale, r["vote"], r["top_k"], **kw).astype(np.float32),
                "hog": hog, "sad": sad}
        s = run(SIC("region_drosonet", 1000), {"region_drosonet": mats["region_drosonet"]}, gt)
        mu = run(MuSIC(list(mats), 1000), mats, gt)
        check[label] = {"vote": {k: r[k] for k in ("vote", "top_k", "temperature", "offset") if k in r},
                        "sic_region_drosonet": {k: s[k] for k in ("recall_at_1", "auc_vprbench", "auc")},
                        "music": {k: mu[k] for k in ("recall_at_1", "auc_vprbench", "auc")}}
        print(f"{label}: {check[label]}", flush=True)
    write("vote", {
        "block": "nordland 0..999 (tuning), winter vs summer, tolerance 1, seed 0",
        "schedule": {"lr": lr, "epochs": epochs},
        "command": "nice -n 10 python benchmarks/tuning/vote.py",
        "rule": "largest R@1; within 0.005 of it the largest standard AUC, then K = 20",
        "grid": grid, "winner": {k: win[k] for k in ("vote", "top_k", "temperature", "offset") if k in win},
        "check_under_sequences": check})
    print(f"winner: {win}")


if __name__ == "__main__":
    main()
