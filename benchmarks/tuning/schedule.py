"""RegionDrosoNet's training schedule, chosen on the Nordland tuning block (places 0..999).

Grid: Adam, full batch, (lr, epochs) in SCHEDULES (the thesis's 1e-3 x 200 among them), seed 0,
the thesis layout (41 regions, Z = 2, top-K 20). Each schedule is fitted once; its per-net integer
logits are cached (``common.rdn_logits``) and scored under three votes: the thesis's softmax
(T = 1), the softmax at T = 0.5 (the previous default) and Borda over the top 20 (``votes.py``).

Rule, fixed before the run: the schedule with the largest mean R@1 over the three votes; among the
schedules within 0.005 of it, the fewest epochs (training time), then the smaller lr.

    nice -n 10 python benchmarks/tuning/schedule.py

Writes benchmarks/results/tuning/schedule.json (grid, winner, fit seconds, CPU and load).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import TUNING, ground_truth, metrics, rdn_logits, write  # noqa: E402


SCHEDULES = [(1e-3, 200), (1e-2, 60), (1e-2, 120)]  # a small grid: each fit is 2-4 CPU-minutes here
VOTES = {"softmax T1 K20": ("softmax", 20, 1.0), "softmax T0.5 K20": ("softmax", 20, 0.5),
         "borda K20": ("borda", 20, 1.0)}


def vote(a, scale, rule: str, k: int, temperature: float):
    from vote import vote_matrix

    return vote_matrix(a, scale, rule, k, temperature=temperature)


def main() -> None:
    gt = ground_truth()
    grid = []
    for lr, epochs in SCHEDULES:
        a, scale, fit = rdn_logits(TUNING, epochs, lr)
        row = {"lr": lr, "epochs": epochs, "fit_seconds": round(fit, 1), "votes": {}}
        for name, (rule, k, temp) in VOTES.items():
            row["votes"][name] = metrics(vote(a, scale, rule, k, temp), gt)
        row["mean_recall_at_1"] = round(sum(v["recall_at_1"] for v in row["votes"].values()) / len(VOTES), 4)
        grid.append(row)
        print(f"[{time.strftime('%H:%M:%S')}] lr {lr:g} x {epochs:3d}: "
              + "  ".join(f"{n} {v['recall_at_1']:.3f}/{v['auc_vprbench']:.3f}/{v['auc']:.3f}"
                          for n, v in row["votes"].items()) + f"  fit {fit:.0f} s", flush=True)
    best = max(r["mean_recall_at_1"] for r in grid)
    near = [r for r in grid if r["mean_recall_at_1"] >= best - 0.005]
    win = min(near, key=lambda r: (r["epochs"], r["lr"]))
    write("schedule", {
        "block": "nordland 0..999 (tuning), winter vs summer, tolerance 1, seed 0",
        "command": "nice -n 10 python benchmarks/tuning/schedule.py",
        "rule": "largest mean R@1 over the three votes; within 0.005 of it the fewest epochs, then the smaller lr",
        "grid": grid, "winner": {"lr": win["lr"], "epochs": win["epochs"]}})
    print(f"winner: lr {win['lr']:g} x {win['epochs']} epochs")


if __name__ == "__main__":
    main()
