"""Frames without evidence (``service/vpr/sequence/evidence.py``): the still and blank thresholds, chosen
on the Nordland tuning block (places 0..999, winter queries against the summer map, tolerance 1).

For each setting the winter frames are judged (``frame_evidence``: blank, or still against the
previous frame), the summer frames give the void places (blank) and the map's repeats (still against
the previous map frame), and MuSIC, SIC of each technique and A-MuSIC (over RegionDrosoNet, HOG, SAD;
every other parameter at its default) replay the block with them. ``off`` is the methods without
evidence (as before).

Rule, fixed before the run: the largest objective (MuSIC R@1 + the mean SIC R@1, as ``sequence.py``);
among the settings within 0.005 of it, the largest mean reliable coverage (MuSIC and the three SICs)
among those whose flagged precision is >= 0.99 for each; then ``hold`` False (the match as SIC
computes it), then the smaller ``still_gray``. ``winner_with_evidence`` is the same rule without the
``off`` row: the thresholds for a caller who passes evidence.

    nice -n 10 python benchmarks/tuning/evidence.py

Writes benchmarks/results/tuning/evidence.json (the grid, the masks' sizes, the rule, the winner).
"""
from __future__ import annotations

import itertools
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import COUNT, TUNING, ground_truth, write  # noqa: E402
from sequence import TECHS, matrices, run  # noqa: E402

from service.vpr.sequence import SIC, AMuSIC, MuSIC  # noqa: E402
from service.vpr.sequence import evidence as ev  # noqa: E402

STILL = (1.0, 2.0, 3.0)
BLANK = (6.0,)
HOLD = (False, True)


def runs_of(mats, gt, evidence=None, void=None, repeats=None, hold=False) -> dict:
    kw = {"void": void, "repeats": repeats, "hold": hold}
    row = {"music": run(MuSIC(TECHS, COUNT, **kw), mats, gt, evidence),
           "sic": {t: run(SIC(t, COUNT, **kw), {t: mats[t]}, gt, evidence) for t in TECHS},
           "a_music": run(AMuSIC(TECHS, COUNT, **kw), mats, gt, evidence)}
    row["a_music"]["runs_vs_music"] = round(row["a_music"]["technique_runs"] / row["music"]["technique_runs"], 4)
    row["sic_mean_r1"] = round(sum(r["recall_at_1"] for r in row["sic"].values()) / len(TECHS), 4)
    row["objective"] = round(row["music"]["recall_at_1"] + row["sic_mean_r1"], 4)
    flagged = [row["music"], *row["sic"].values()]
    row["min_precision"] = min((r["reliable_precision"] or 0.0) for r in flagged)
    row["mean_coverage"] = round(sum(r["reliable_coverage"] for r in flagged) / len(flagged), 4)
    return row


def main() -> None:
    from quality_cache import block

    gt = ground_truth()
    mats = matrices()
    refs, queries = block(TUNING, COUNT)
    grid = []
    off = runs_of(mats, gt)
    off["params"] = "off"
    grid.append(off)
    print(f"[{time.strftime('%H:%M:%S')}] off: objective {off['objective']} coverage {off['mean_coverage']} "
          f"A-MuSIC {off['a_music']['recall_at_1']} ({off['a_music']['runs_vs_music']:.0%})", flush=True)
    seen: dict[bytes, dict] = {}
    for still, blank, hold in itertools.product(STILL, BLANK, HOLD):
        evidence = ev.frame_evidence(queries, still, blank)
        void, repeats = ev.void_places(refs, blank), ev.map_repeats(refs, still)
        key = evidence.tobytes() + void.tobytes() + repeats.tobytes() + bytes([hold])
        if key not in seen:
            seen[key] = runs_of(mats, gt, evidence, void, repeats, hold)
        row = {**seen[key], "params": {"still_gray": still, "blank_std": blank, "hold": hold},
               "frames_without_evidence": int((~evidence).sum()), "void_places": int(void.sum()),
               "map_repeats": int(repeats.sum())}
        grid.append(row)
        print(f"[{time.strftime('%H:%M:%S')}] still {still} blank {blank} hold {hold}: "
              f"no evidence {row['frames_without_evidence']}, "
              f"void {row['void_places']}, repeats {row['map_repeats']}; objective {row['objective']} MuSIC "
              f"{row['music']['recall_at_1']} SIC " + " ".join(f"{t} {r['recall_at_1']}" for t, r in row['sic'].items())
              + f"; coverage {row['mean_coverage']} precision >= {row['min_precision']}; A-MuSIC "
              f"{row['a_music']['recall_at_1']} ({row['a_music']['runs_vs_music']:.0%})", flush=True)
    def pick(rows):
        best = max(r["objective"] for r in rows)
        near = [r for r in rows if r["objective"] >= best - 0.005]
        precise = [r for r in near if r["min_precision"] >= 0.99] or near
        return max(precise, key=lambda r: (r["mean_coverage"], r["params"] == "off" or not r["params"]["hold"],
                                           -(r["params"]["still_gray"] if r["params"] != "off" else 0.0)))

    win = pick(grid)
    with_evidence = pick([r for r in grid if r["params"] != "off"])  # the thresholds for a caller who turns it on
    changes = np.array([0.0] + [ev.change(ev.thumbnail(queries[i - 1]), ev.thumbnail(queries[i]))
                                for i in range(1, COUNT)])
    stds = np.array([float(np.std(ev.thumbnail(im))) for im in refs])
    write("evidence", {
        "block": "nordland 0..999 (tuning), winter vs summer, tolerance 1",
        "command": "nice -n 10 python benchmarks/tuning/evidence.py",
        "techniques": list(TECHS),
        "rule": ("largest objective (MuSIC R@1 + mean SIC R@1); within 0.005 the largest mean reliable coverage "
                 "among settings with flagged precision >= 0.99 for MuSIC and every SIC; then hold False, then the "
                 "smaller still_gray"),
        "data": {"query_change_percentiles_gray": {p: round(float(np.percentile(changes[1:], p)), 2)
                                                   for p in (5, 10, 25, 50)},
                 "map_std_below_10": int((stds < 10).sum()),
                 "map_std_min_above_10": round(float(stds[stds >= 10].min()), 1)},
        "grid": grid, "winner": win["params"], "winner_with_evidence": with_evidence["params"]})
    print(f"evidence winner: {win['params']}")


if __name__ == "__main__":
    main()
