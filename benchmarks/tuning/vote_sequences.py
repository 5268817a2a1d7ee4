"""RegionDrosoNet's vote grid (``vote.py``'s, every rule x K x temperature / offset) under the sequence
layer as it now is by default (clip=floor, predicted places, F = 80, W = 1, theta rule), on the Nordland
tuning block (places 0..999, winter vs summer, tolerance 1).

``vote.py`` chose the vote on single-frame R@1 and checked the best softmax and the best rank vote
under SIC and MuSIC at the sequence defaults of its time (no clip, no prediction). This script scores
the whole grid under SIC(RegionDrosoNet) and MuSIC(RegionDrosoNet, HOG, SAD) with today's defaults.

Rule, fixed before the run: the largest SIC(RegionDrosoNet) R@1 + MuSIC R@1; among the votes within
0.005 of it, the largest single-frame R@1 (``vote.py``'s criterion); then the thesis's K = 20.

    nice -n 10 python benchmarks/tuning/vote_sequences.py

Writes benchmarks/results/tuning/vote_sequences.json (the grid, the rule, the winner, and whether it
is the default in code).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import COUNT, RESULTS, TUNING, ground_truth, metrics, rdn_logits, write  # noqa: E402
from sequence import KEYS, TECHS, run  # noqa: E402
from vote import GRID, chosen_schedule, vote_matrix  # noqa: E402

from service.vpr.sequence import SIC, MuSIC  # noqa: E402


def main() -> None:
    from quality_cache import technique_run

    gt = ground_truth()
    lr, epochs = chosen_schedule()
    a, scale, _ = rdn_logits(TUNING, epochs, lr)
    others = {t: technique_run(t, TUNING, COUNT).similarity for t in TECHS if t != "region_drosonet"}
    grid = []
    for rule, k, kw in GRID:
        rdn = vote_matrix(a, scale, rule, k, **kw).astype(np.float32)
        sic = run(SIC("region_drosonet", COUNT), {"region_drosonet": rdn}, gt)
        mu = run(MuSIC(TECHS, COUNT), {"region_drosonet": rdn, **others}, gt)
        row = {"vote": rule, "top_k": k, **kw, "single": metrics(rdn, gt),
               "sic_region_drosonet": {key: sic[key] for key in KEYS},
               "music": {key: mu[key] for key in KEYS}}
        row["objective"] = round(sic["recall_at_1"] + mu["recall_at_1"], 4)
        grid.append(row)
        print(f"[{time.strftime('%H:%M:%S')}] {rule:10s} K={k:<3d} {kw}: single {row['single']['recall_at_1']:.3f} "
              f"SIC {sic['recall_at_1']:.3f} MuSIC {mu['recall_at_1']:.3f}", flush=True)
    best = max(r["objective"] for r in grid)
    near = [r for r in grid if r["objective"] >= best - 0.005]
    win = max(near, key=lambda r: (r["single"]["recall_at_1"], r["top_k"] == 20))
    winner = {k: win[k] for k in ("vote", "top_k", "temperature", "offset") if k in win}
    chosen = json.loads((RESULTS / "vote.json").read_text())["winner"]
    write("vote_sequences", {
        "block": "nordland 0..999 (tuning), winter vs summer, tolerance 1, seed 0",
        "schedule": {"lr": lr, "epochs": epochs},
        "command": "nice -n 10 python benchmarks/tuning/vote_sequences.py",
        "sequence": "SIC/MuSIC defaults in code (clip=floor, predict, F=80, W=1, theta rule and confidence)",
        "rule": "largest SIC(RegionDrosoNet) R@1 + MuSIC R@1; within 0.005 the largest single-frame R@1, then K = 20",
        "grid": grid, "winner": winner, "vote_json_winner": chosen, "same_as_vote_json": winner == chosen})
    print(f"winner: {winner} (vote.json: {chosen})")


if __name__ == "__main__":
    main()
