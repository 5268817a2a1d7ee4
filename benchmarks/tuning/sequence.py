"""The sequence layer's defaults, one choice at a time, on the Nordland tuning block (places 0..999).

    nice -n 10 python benchmarks/tuning/sequence.py clip predict fw rule candidates amusic reliable

Each choice is a small grid with the earlier choices' winners fixed (read from their JSON), and
writes benchmarks/results/tuning/<choice>.json: the whole grid, the winner, and the rule below,
fixed before the run. Techniques: RegionDrosoNet as ``schedule.py`` and ``vote.py`` chose it (its
vote computed from the cached per-net logits), HOG and SAD (``quality_cache.py``). Score of a
SIC/MuSIC setting, ``objective``: MuSIC's R@1 plus the mean R@1 of SIC over the three techniques.

- ``clip`` (sic.CLIPS, whole vectors, M = 200): the larger objective; a tie (within 0.005) goes to
  ``floor`` (then whole vectors and candidate sets are one method).
- ``predict`` (False / True): the larger objective; a tie (within 0.005) to False (the thesis).
- ``fw`` (F in 20, 40, 60, 80, 100 x W in 1, 2): the smallest F within 0.01 of the best objective
  (state is F+1 vectors per technique), then the larger objective.
- ``rule`` (choice rule x confidence): the larger MuSIC R@1, then MuSIC's standard AUC.
- ``candidates`` (M in 50, 100, 200, 400; with clip=floor it is also the whole vectors' clip): the
  smallest M within 0.005 of the best objective.
- ``amusic`` (E in 0.5, 0.7, 0.9 x error x selection frames in 10, 20, F x P in 0.01, 0.05 x
  selection history full / equal; MuSIC's F, W, rule): the largest R@1 among settings running at
  most half of MuSIC's technique runs; within 0.005 of it, the fewest runs, then Table 5.2's E and P,
  then the thesis's full history.
- ``reliable`` (agreeing frames 3..20 x tolerance 1, 2): the largest mean coverage over MuSIC and
  the three SICs among the settings whose precision is >= 0.99 for each of them.
"""
from __future__ import annotations

import itertools
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import COUNT, RESULTS, TUNING, ground_truth, rdn_logits, write  # noqa: E402
from vote import vote_matrix  # noqa: E402

from service.vpr.sequence import SIC, AMuSIC, MuSIC  # noqa: E402

TECHS = ("region_drosonet", "hog", "sad")
ORDER = ("clip", "predict", "fw", "rule", "candidates", "amusic", "reliable")
KEYS = ("recall_at_1", "auc_vprbench", "auc")


def winner(name: str) -> dict:
    path = RESULTS / f"{name}.json"
    return json.loads(path.read_text())["winner"] if path.exists() else {}


def matrices() -> dict:
    from quality_cache import technique_run

    sch, vote = winner("schedule"), winner("vote")
    a, scale, _ = rdn_logits(TUNING, sch["epochs"], sch["lr"])
    kw = {k: vote[k] for k in ("temperature", "offset") if k in vote}
    rdn = vote_matrix(a, scale, vote["vote"], vote["top_k"], **kw).astype("float32")
    return {"region_drosonet": rdn, **{t: technique_run(t, TUNING, COUNT).similarity for t in ("hog", "sad")}}


def fixed(upto: str) -> dict:
    """The SIC/MuSIC keywords the choices before ``upto`` fixed."""
    out: dict = {}
    for name in ORDER[:ORDER.index(upto)]:
        if name not in ("amusic", "reliable"):
            out.update(winner(name))
    return out


def run(method, mats, gt, evidence=None) -> dict:
    from sequence_corridor import run as replay_run

    r = replay_run(method, mats, gt, evidence)
    return {k: r[k] for k in (*KEYS, "technique_runs", "reselections", "reliable_coverage", "reliable_precision")
            if k in r}


def score(kw: dict, mats, gt) -> dict:
    row = {"params": kw, "music": run(MuSIC(TECHS, COUNT, **kw), mats, gt),
           "sic": {t: run(SIC(t, COUNT, **kw), {t: mats[t]}, gt) for t in TECHS}}
    row["sic_mean_r1"] = round(sum(r["recall_at_1"] for r in row["sic"].values()) / len(TECHS), 4)
    row["objective"] = round(row["music"]["recall_at_1"] + row["sic_mean_r1"], 4)
    print(f"[{time.strftime('%H:%M:%S')}] {kw}: MuSIC {row['music']['recall_at_1']:.3f} SIC "
          + " ".join(f"{t} {r['recall_at_1']:.3f}" for t, r in row["sic"].items()), flush=True)
    return row


def choose(name: str, mats, gt) -> None:
    base = fixed(name)
    doc: dict = {"block": "nordland 0..999 (tuning), winter vs summer, tolerance 1",
                 "command": f"nice -n 10 python benchmarks/tuning/sequence.py {name}",
                 "techniques": list(TECHS), "fixed": base, "region_drosonet": {**winner("schedule"), **winner("vote")}}
    if name == "clip":
        grid = [score({**base, "clip": c, "candidates": 0}, mats, gt) for c in ("none", "floor")]
        best = max(r["objective"] for r in grid)
        win = max(grid, key=lambda r: (r["objective"] >= best - 0.005 and r["params"]["clip"] == "floor",
                                       r["objective"]))
        doc["rule"] = "larger objective; within 0.005 floor"
        doc["winner"] = {"clip": win["params"]["clip"]}
    elif name == "predict":
        grid = [score({**base, "predict": p}, mats, gt) for p in (False, True)]
        best = max(r["objective"] for r in grid)
        win = max(grid, key=lambda r: (r["objective"] >= best - 0.005 and not r["params"]["predict"],
                                       r["objective"]))
        win = max(grid, key=lambda r: r["objective"]) if win["objective"] < best - 0.005 else win
        doc["rule"] = "larger objective; within 0.005 False"
        doc["winner"] = {"predict": win["params"]["predict"]}
    elif name == "fw":
        grid = [score({**base, "f": f, "w": w}, mats, gt) for f, w in itertools.product((20, 40, 60, 80, 100), (1, 2))]
        best = max(r["objective"] for r in grid)
        near = [r for r in grid if r["objective"] >= best - 0.01]
        f_min = min(r["params"]["f"] for r in near)
        win = max((r for r in near if r["params"]["f"] == f_min), key=lambda r: r["objective"])
        doc["rule"] = "smallest F within 0.01 of the best objective, then the larger objective"
        doc["winner"] = {"f": win["params"]["f"], "w": win["params"]["w"]}
    elif name == "rule":
        grid = []
        for rule, conf in itertools.product(("theta", "standing", "margin", "zmargin"), ("theta", "score")):
            kw = {**base, "rule": rule, "confidence": conf}
            grid.append({"params": kw, "music": run(MuSIC(TECHS, COUNT, **kw), mats, gt)})
            print(f"{rule}/{conf}: {grid[-1]['music']}", flush=True)
        win = max(grid, key=lambda r: (r["music"]["recall_at_1"], r["music"]["auc"]))
        doc["rule"] = "larger MuSIC R@1, then MuSIC's standard AUC"
        doc["winner"] = {"rule": win["params"]["rule"], "confidence": win["params"]["confidence"]}
    elif name == "candidates":
        grid = []
        for m in (50, 100, 200, 400):
            row = score({**base, "candidates": m}, mats, gt)
            row["same_match_as_whole_unclipped"] = None
            grid.append(row)
        best = max(r["objective"] for r in grid)
        win = min((r for r in grid if r["objective"] >= best - 0.005), key=lambda r: r["params"]["candidates"])
        doc["rule"] = "smallest M within 0.005 of the best objective"
        doc["winner"] = {"candidates": win["params"]["candidates"]}
    elif name == "amusic":
        runs_music = len(TECHS) * COUNT
        grid = []
        f = base.get("f", 80)
        for e, err, sel, p, hist in itertools.product((0.5, 0.7, 0.9), ("theta", "current"), (10, 20, f),
                                                      (0.01, 0.05), ("full", "equal")):
            kw = {**base, "e": e, "error": err, "select_frames": sel, "p": p, "select_history": hist}
            m = run(AMuSIC(TECHS, COUNT, **kw), mats, gt)
            m["params"] = kw
            m["runs_vs_music"] = round(m["technique_runs"] / runs_music, 4)
            grid.append(m)
            print(f"A-MuSIC {kw}: R@1 {m['recall_at_1']:.3f} runs {m['runs_vs_music']:.0%}", flush=True)
        ok = [m for m in grid if m["runs_vs_music"] <= 0.5] or grid
        top = max(m["recall_at_1"] for m in ok)
        near = [m for m in ok if m["recall_at_1"] >= top - 0.005]
        win = max(near, key=lambda m: (-m["runs_vs_music"], m["params"]["e"] == 0.7, m["params"]["p"] == 0.01,
                                       m["params"]["select_history"] == "full"))
        doc["rule"] = ("largest R@1 among settings with <= 50% of MuSIC's runs; within 0.005 the fewest runs, "
                       "then E = 0.7, P = 0.01")
        doc["winner"] = {k: win["params"][k] for k in ("e", "error", "select_frames", "p", "select_history")}
    elif name == "reliable":
        grid = []
        for frames, tol in itertools.product((3, 5, 8, 12, 16, 20), (1, 2)):
            kw = {**base, "reliable_rule": "agree", "reliable_frames": frames, "reliable_tol": tol}
            row = score(kw, mats, gt)
            precs = [row["music"]["reliable_precision"]] + [r["reliable_precision"] for r in row["sic"].values()]
            covs = [row["music"]["reliable_coverage"]] + [r["reliable_coverage"] for r in row["sic"].values()]
            row["min_precision"] = min(p if p is not None else 0.0 for p in precs)
            row["mean_coverage"] = round(sum(covs) / len(covs), 4)
            grid.append(row)
        ok = [r for r in grid if r["min_precision"] >= 0.99] or grid
        win = max(ok, key=lambda r: (r["mean_coverage"], r["min_precision"]))
        doc["rule"] = "largest mean coverage among settings with precision >= 0.99 for MuSIC and every SIC"
        doc["winner"] = {k: win["params"][k] for k in ("reliable_frames", "reliable_tol")}
    else:
        raise SystemExit(f"unknown choice {name!r}; choose from {ORDER}")
    doc["grid"] = grid
    write(name, doc)
    print(f"{name} winner: {doc['winner']}", flush=True)


def main() -> None:
    names = sys.argv[1:] or list(ORDER)
    mats, gt = matrices(), ground_truth()
    for name in names:
        choose(name, mats, gt)


if __name__ == "__main__":
    main()
