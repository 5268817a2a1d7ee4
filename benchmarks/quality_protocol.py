"""The quality protocol: every method on the Nordland tuning and validation blocks, default and thesis.

Tuning block: places 0..999 of ../shared/data/nordland, where every default was chosen
(``sequence_tuning.py``, ``region_drosonet_tuning.py``); validation block: places 1000..1999,
never used for a choice. Winter queries against the summer map, tolerance 1 (docs/design.md, "Evaluation protocol").

Rows: single frame (RegionDrosoNet, Voting, DrosoNet, HOG, SAD, CoHOG), SIC of each, MuSIC and
A-MuSIC over (region_drosonet, hog, sad), MPF over the same, SeqSLAM(sad). Two parameter sets:
``default`` (what a user gets with no preset, in every entry point) and ``thesis``
(``;preset=thesis`` and RegionDrosoNet with the thesis's parameters: layout of Eq. 4.5, Z = 2,
lr 1e-3 x 200 epochs, temperature 1). Columns: R@1, VPR-Bench AUC, standard AUC, ms per query
(technique time as measured when the matrix was made, plus the sequence layer's own overhead),
technique runs, the reliable flag's precision and coverage.

    python benchmarks/quality_protocol.py                 # everything (CoHOG takes ~20 min per block)
    python benchmarks/quality_protocol.py --no-cohog      # the core rows
    python benchmarks/quality_protocol.py --timing        # also time RegionDrosoNet against HOG

Similarity matrices are cached (``quality_cache.py``, ``VPRLOC_QUALITY_CACHE``, default
/tmp/vprloc_quality_cache). Writes benchmarks/results/quality_protocol.json.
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

from quality_cache import block, technique_run  # noqa: E402

from service.vpr.evaluation import evaluate_methods  # noqa: E402
from service.vpr.metrics import GroundTruth  # noqa: E402
from service.vpr.sequence import SingleFrame, from_matrices, replay  # noqa: E402
from service.vpr.techniques import make_technique  # noqa: E402
from service.vpr.techniques.droso import RegionDrosoNet  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

BLOCKS = {"tuning": 0, "validation": 1000}
COUNT = 1000
SEQ = ("region_drosonet", "hog", "sad")
COLUMNS = ("recall_at_1", "auc_vprbench", "auc", "ms_per_query", "technique_runs", "reliable_precision",
           "reliable_coverage")


def rdn_params(preset: str) -> dict:
    """RegionDrosoNet's parameters (seed and checksum aside) for a parameter set."""
    if preset == "thesis":
        return dict(RegionDrosoNet.THESIS_PARAMS)
    p = make_technique("region_drosonet").params()
    return {k: v for k, v in p.items() if k in RegionDrosoNet.THESIS_PARAMS}


def methods_for(preset: str, singles: list[str]) -> list[str]:
    opt = ";preset=thesis" if preset == "thesis" else ""
    ts = ",".join(SEQ)
    return (list(singles) + [f"sic({t}{opt})" for t in singles]
            + [f"music({ts}{opt})", f"a_music({ts}{opt})"]
            + ([f"mpf({ts})", "seqslam(sad)"] if preset == "default" else []))


def single_reliability(sim: np.ndarray, gt: GroundTruth) -> tuple[float | None, float]:
    """The single-frame method's agreement flag (``base.SequenceAgreement``): precision, coverage."""
    n = sim.shape[1]
    r = replay(SingleFrame("t", n), from_matrices({"t": sim}), sim.shape[0])
    ok = gt.correct_mask(r.matches[:, None])[:, 0]
    return (float(ok[r.reliable].mean()) if r.reliable.any() else None), float(r.reliable.mean())


def run_block(name: str, start: int, singles: list[str], say) -> dict:
    out = {}
    gt = GroundTruth.from_tolerance(COUNT, COUNT, 1)
    for preset in ("default", "thesis"):
        runs = {t: technique_run(t, start, COUNT, rdn_params(preset) if t == "region_drosonet" else {}, say=say)
                for t in singles}
        methods = methods_for(preset, singles)
        res = evaluate_methods(methods, runs, gt)
        rows = {}
        for m, r in res.items():
            d = r.to_dict(per_query=False)
            if m in runs:
                d["reliable_precision"], d["reliable_coverage"] = single_reliability(runs[m].similarity, gt)
            else:
                d["reliable_coverage"] = d.pop("reliable_fraction", None)
            rows[m] = {c: d.get(c) for c in COLUMNS} | {"reselections": d.get("reselections")}
        out[preset] = rows
        say(f"{name} {preset}: {len(rows)} rows")
    return out


def timing(start: int, say, n_queries: int = 60) -> dict:
    """Median single-query time of RegionDrosoNet (default) and HOG, measured interleaved in one run
    on the same queries, with their ratio (ch. 4.3.2: pre-processing included)."""
    refs, queries = block(start, COUNT)
    techs = {"region_drosonet": make_technique("region_drosonet", seed=0), "hog": make_technique("hog")}
    fit = {}
    for t, tech in techs.items():
        t0 = time.perf_counter()
        tech.fit(refs)
        fit[t] = time.perf_counter() - t0
    for tech in techs.values():
        tech.score(queries[0])
    times = {t: [] for t in techs}
    for q in queries[:n_queries]:
        for t, tech in techs.items():
            t0 = time.perf_counter()
            tech.score(q)
            times[t].append(time.perf_counter() - t0)
    ms = {t: float(np.median(v) * 1e3) for t, v in times.items()}
    say(f"timing: {ms}, ratio {ms['region_drosonet'] / ms['hog']:.3f}")
    return {"ms_per_query": ms, "ratio_rdn_over_hog": ms["region_drosonet"] / ms["hog"], "fit_seconds": fit,
            "queries": n_queries, "load_avg_1m": os.getloadavg()[0]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-cohog", action="store_true")
    ap.add_argument("--timing", action="store_true")
    ap.add_argument("--blocks", default="tuning,validation")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    say = lambda s: print(f"[{time.strftime('%H:%M:%S')}] {s}", file=sys.stderr, flush=True)  # noqa: E731
    singles = ["region_drosonet", "voting", "drosonet", "hog", "sad"] + ([] if args.no_cohog else ["cohog"])
    doc = {"data": "nordland winter (query) vs summer (map), tolerance 1",
           "blocks": {k: f"{v}..{v + COUNT - 1}" for k, v in BLOCKS.items()},
           "command": "python benchmarks/quality_protocol.py " + " ".join(sys.argv[1:]),
           "load_avg_1m_start": os.getloadavg()[0],
           "region_drosonet": {"default": rdn_params("default"), "thesis": rdn_params("thesis")},
           "sequence_techniques": list(SEQ), "results": {}}
    for name in args.blocks.split(","):
        doc["results"][name] = run_block(name, BLOCKS[name], singles, say)
    if args.timing:
        doc["timing_validation"] = timing(BLOCKS["validation"], say)
    doc["load_avg_1m_end"] = os.getloadavg()[0]
    out = REPO / "benchmarks" / "results" / "quality_protocol.json"
    out.write_text(json.dumps(with_cpu(doc), indent=1))
    blocks = list(doc["results"])
    head = f"{'method':44s} {'set':8s}" + "".join(
        f" | {b[:5]:>5s} R@1 aucVB   auc     ms  runs prec  cov" for b in blocks)
    print(head)
    for preset in ("default", "thesis"):
        for m in doc["results"][blocks[0]][preset]:
            cells = []
            for b in blocks:
                r = doc["results"][b][preset].get(m, {})
                f = lambda k, w=5, p=3: "-".rjust(w) if r.get(k) is None else f"{r[k]:{w}.{p}f}"  # noqa: E731
                cells.append(f" | {f('recall_at_1', 9)} {f('auc_vprbench')} {f('auc')} {f('ms_per_query', 6, 1)} "
                             f"{r.get('technique_runs') or 0:5d} {f('reliable_precision', 4, 2)} "
                             f"{f('reliable_coverage', 4, 2)}")
            print(f"{m:44s} {preset:8s}" + "".join(cells))
    if "timing_validation" in doc:
        t = doc["timing_validation"]
        print(f"timing (validation block, interleaved): RegionDrosoNet {t['ms_per_query']['region_drosonet']:.2f} ms, "
              f"HOG {t['ms_per_query']['hog']:.2f} ms, ratio {t['ratio_rdn_over_hog']:.3f}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
