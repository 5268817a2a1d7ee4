"""The validation block, reported once, after every choice: tuning and validation side by side.

Old default (the code before issue 25: RegionDrosoNet lr 1e-2 x 60, softmax vote T = 0.5, K = 20;
SIC/MuSIC K 200, F 80, W 1, zmargin, score confidence, no clip, no prediction; A-MuSIC E 0.7,
P 0.01, error ``current``, 20 selection frames) against the new default (the winners of
``schedule.py``, ``vote.py`` and ``sequence.py``, which ``tests/vpr/test_defaults.py`` checks are the
defaults in code). Rows: RegionDrosoNet, HOG, SIC of each, MuSIC and A-MuSIC over (RegionDrosoNet,
HOG, SAD): R@1, VPR-Bench AUC, standard AUC, technique runs. Also: candidate sets (200 kept) against
whole vectors on the tuning block (R@1, share of frames with the same match), and the frames MuSIC
still gets wrong on the tuning block, each with what the data shows there.

    nice -n 10 python benchmarks/tuning/report.py
    nice -n 10 python benchmarks/tuning/report.py --failing-only   # every sequence method's wrong frames

Writes benchmarks/results/tuning/report.json.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import COUNT, TUNING, VALIDATION, ground_truth, metrics, rdn_logits, write  # noqa: E402
from sequence import KEYS, TECHS, fixed, run, winner  # noqa: E402
from vote import vote_matrix  # noqa: E402

from service.vpr.sequence import SIC, AMuSIC, MuSIC  # noqa: E402

OLD_RDN = {"lr": 1e-2, "epochs": 60, "vote": "softmax", "top_k": 20, "temperature": 0.5}
OLD_SEQ = {"k": 200, "f": 80, "w": 1, "rule": "zmargin", "confidence": "score", "clip": "none", "predict": False}
OLD_AMUSIC = {"e": 0.7, "p": 0.01, "error": "current", "select_frames": 20}


def new_settings() -> tuple[dict, dict, dict]:
    rdn = {**winner("schedule"), **winner("vote")}
    seq = {"k": 200, **fixed("amusic"), **winner("reliable")}
    seq.pop("candidates", None)  # whole vectors on these 1000-place maps (clip at M, as in code)
    return rdn, seq, winner("amusic")


def rdn_matrix(start: int, s: dict) -> np.ndarray:
    a, scale, _ = rdn_logits(start, s["epochs"], s["lr"])
    kw = {k: s[k] for k in ("temperature", "offset") if k in s}
    return vote_matrix(a, scale, s["vote"], s["top_k"], **kw).astype(np.float32)


def block_rows(start: int, rdn: dict, seq: dict, amusic: dict, gt) -> tuple[dict, dict]:
    from quality_cache import technique_run

    mats = {"region_drosonet": rdn_matrix(start, rdn),
            **{t: technique_run(t, start, COUNT).similarity for t in ("hog", "sad")}}
    rows = {"RegionDrosoNet": metrics(mats["region_drosonet"], gt), "HOG": metrics(mats["hog"], gt)}
    for t, label in (("region_drosonet", "SIC(RegionDrosoNet)"), ("hog", "SIC(HOG)")):
        rows[label] = run(SIC(t, COUNT, **seq), {t: mats[t]}, gt)
    rows["MuSIC"] = run(MuSIC(TECHS, COUNT, **seq), mats, gt)
    am = {**seq, **amusic}
    rows["A-MuSIC"] = run(AMuSIC(TECHS, COUNT, **am), mats, gt)
    rows["A-MuSIC"]["runs_vs_music"] = round(rows["A-MuSIC"]["technique_runs"] / rows["MuSIC"]["technique_runs"], 4)
    return rows, mats


def candidates_vs_whole(mats: dict, seq: dict, gt) -> dict:
    from service.vpr.sequence import from_matrices, replay

    out = {}
    methods = {"SIC(RegionDrosoNet)": (lambda **kw: SIC("region_drosonet", COUNT, **kw), ["region_drosonet"]),
               "SIC(HOG)": (lambda **kw: SIC("hog", COUNT, **kw), ["hog"]),
               "MuSIC": (lambda **kw: MuSIC(TECHS, COUNT, **kw), list(TECHS))}
    from service.vpr.sequence.sic import DEFAULT_CANDIDATES

    ok = lambda r: gt.correct_mask(r.matches[:, None])[:, 0]  # noqa: E731
    for clip in ("none", "floor"):
        for label, (method, names) in methods.items():
            kw = {**seq, "clip": clip}
            used = {t: mats[t] for t in names}
            # whole vectors (clipped at DEFAULT_CANDIDATES places with clip=floor) against candidate sets
            whole = replay(method(**kw, candidates=0), from_matrices(used), COUNT)
            row = {"whole_recall_at_1": round(float(ok(whole).mean()), 4)}
            for m in sorted({DEFAULT_CANDIDATES, 200}):
                kept = replay(method(**kw, candidates=m), from_matrices(used), COUNT)
                row[f"kept{m}_recall_at_1"] = round(float(ok(kept).mean()), 4)
                row[f"kept{m}_same_match"] = round(float(np.mean(whole.matches == kept.matches)), 4)
            out[f"{label} clip={clip}"] = row
            print(f"candidates vs whole, {label} clip={clip}: {row}", flush=True)
    return out


def failing_frames(mats: dict, seq: dict, gt, method=None) -> list[dict]:
    """The wrong frames of ``method`` (default MuSIC) on the tuning block, in runs, with what the data shows."""
    from quality_cache import block

    from service.vpr.sequence import from_matrices, replay

    method = method or MuSIC(TECHS, COUNT, **seq)
    used = {t: mats[t] for t in method.techniques}
    r = replay(method, from_matrices(used), COUNT)
    ok = gt.correct_mask(r.matches[:, None])[:, 0]
    refs, queries = block(TUNING, COUNT)
    gray = lambda im: im.mean(axis=2) if im.ndim == 3 else im  # noqa: E731
    ref_mean = np.array([gray(im).mean() for im in refs])
    still_ref = np.array([0.0] + [np.abs(gray(refs[i]).astype(float) - gray(refs[i - 1])).mean()
                                  for i in range(1, COUNT)])
    still_q = np.array([0.0] + [np.abs(gray(queries[i]).astype(float) - gray(queries[i - 1])).mean()
                                for i in range(1, COUNT)])
    rank_of_true = {}
    for t, m in mats.items():
        rank_of_true[t] = np.array([int((m[q] > m[q, q]).sum()) for q in range(COUNT)])
    wrong = np.flatnonzero(~ok)
    runs: list[list[int]] = []
    for q in wrong:
        if runs and q == runs[-1][-1] + 1:
            runs[-1].append(int(q))
        else:
            runs.append([int(q)])
    out = []
    for fr in runs:
        idx = np.array(fr)
        why = []
        if (ref_mean[idx] < 15).mean() > 0.5:
            why.append(f"black map frames (mean gray {ref_mean[idx].mean():.1f})")
        if (still_ref[idx] < 2.0).mean() > 0.5 or (still_q[idx] < 2.0).mean() > 0.5:
            why.append(f"a train standing still (frame-to-frame change: map {still_ref[idx].mean():.1f}, "
                       f"query {still_q[idx].mean():.1f} gray levels)")
        outside = {t: round(float((rank_of_true[t][idx] >= 200).mean()), 2) for t in TECHS}
        if all(v > 0.5 for v in outside.values()):
            why.append("the true place outside every technique's current top 200 on most frames")
        out.append({"frames": f"{fr[0]}..{fr[-1]}", "count": len(fr), "matched": [int(r.matches[q]) for q in fr][:12],
                    "true_place_outside_top200": outside,
                    "mean_gray_map": round(float(ref_mean[idx].mean()), 1),
                    "why": "; ".join(why) or "appearance change (snow, fog, light): no data defect found"})
    return out


def main() -> None:
    gt = ground_truth()
    if sys.argv[1:] == ["--failing-only"]:  # the wrong frames of every sequence method (tuning block only)
        import json

        from common import RESULTS

        path = RESULTS / "report.json"
        doc = json.loads(path.read_text())
        _, seq_new, am_new = new_settings()
        mats = block_rows(TUNING, {**winner("schedule"), **winner("vote")}, seq_new, am_new, gt)[1]
        methods = {"SIC(RegionDrosoNet)": SIC("region_drosonet", COUNT, **seq_new),
                   "SIC(HOG)": SIC("hog", COUNT, **seq_new),
                   "MuSIC": MuSIC(TECHS, COUNT, **seq_new), "A-MuSIC": AMuSIC(TECHS, COUNT, **{**seq_new, **am_new})}
        doc["failing_frames_tuning_new"] = {k: failing_frames(mats, seq_new, gt, m) for k, m in methods.items()}
        doc["failing_command"] = "nice -n 10 python benchmarks/tuning/report.py --failing-only"
        path.write_text(json.dumps(doc, indent=1))
        for k, runs in doc["failing_frames_tuning_new"].items():
            print(k, sum(r["count"] for r in runs), [(r["frames"], r["why"]) for r in runs])
        return
    if sys.argv[1:] == ["--candidates-only"]:  # re-measure only the comparison (no validation figure)
        import json

        from common import RESULTS

        path = RESULTS / "report.json"
        doc = json.loads(path.read_text())
        _, seq_new, _ = new_settings()
        mats = block_rows(TUNING, {**winner("schedule"), **winner("vote")}, seq_new, winner("amusic"), gt)[1]
        doc["candidates_vs_whole_tuning"] = candidates_vs_whole(mats, seq_new, gt)
        doc["candidates_command"] = "nice -n 10 python benchmarks/tuning/report.py --candidates-only"
        path.write_text(json.dumps(doc, indent=1))
        return
    rdn_new, seq_new, am_new = new_settings()
    doc: dict = {"command": "nice -n 10 python benchmarks/tuning/report.py",
                 "blocks": {"tuning": "nordland 0..999",
                            "validation": "nordland 1000..1999 (run once, after the choices)"},
                 "old": {"region_drosonet": OLD_RDN, "sequence": OLD_SEQ, "a_music": OLD_AMUSIC},
                 "new": {"region_drosonet": rdn_new, "sequence": seq_new, "a_music": am_new}, "table": {}}
    mats_tuning = None
    for block_name, start in (("tuning", TUNING), ("validation", VALIDATION)):
        for which, (rdn, seq, am) in (("old", (OLD_RDN, OLD_SEQ, OLD_AMUSIC)), ("new", (rdn_new, seq_new, am_new))):
            rows, mats = block_rows(start, rdn, seq, am, gt)
            doc["table"][f"{block_name} {which}"] = rows
            if block_name == "tuning" and which == "new":
                mats_tuning = mats
            print(f"[{time.strftime('%H:%M:%S')}] {block_name} {which}: "
                  + "; ".join(f"{k} {v['recall_at_1']:.3f}" for k, v in rows.items()), flush=True)
        if block_name == "tuning":
            doc["candidates_vs_whole_tuning"] = candidates_vs_whole(mats_tuning, seq_new, gt)
            doc["failing_frames_tuning_music_new"] = failing_frames(mats_tuning, seq_new, gt)
    write("report", doc)
    print(f"\n{'method':22s} " + " ".join(f"{c:>34s}" for c in ("tuning old", "tuning new", "validation old",
                                                                   "validation new")))
    for row in doc["table"]["tuning old"]:
        cells = []
        for col in ("tuning old", "tuning new", "validation old", "validation new"):
            m = doc["table"][col][row]
            runs = f" {m['technique_runs']}" if "technique_runs" in m else ""
            cells.append(" / ".join(f"{m[k]:.3f}" for k in KEYS) + runs)
        print(f"{row:22s} " + " ".join(f"{c:>34s}" for c in cells))


if __name__ == "__main__":
    main()
