"""The sequence layer on the Nordland dev block (HOG and SAD): where the defaults were chosen.

Data: ../shared/data/nordland (read in place), summer = map, winter = queries, dev block = places
1000..1999 (docs/design.md, "Evaluation protocol"), ground truth +- 1. The HOG and SAD similarity matrices are computed here
with the service's own techniques (``service.vpr.techniques``; about a minute) and kept in memory
only. Then every method replays the 1000 queries one at a time through its online object.

Sections as in ``sequence_corridor.py``: single frame; SIC (thesis, Table 5.2's F=25 W=3 with and
without refinement, tuned); MuSIC(hog, sad) with every choice rule and both confidences (the
thesis-rule failure docs/design.md describes, "SIC and MuSIC"); A-MuSIC presets and a small grid; MPF;
SeqSLAM; the reliability flag's precision.

    python benchmarks/sequence_nordland.py
    python benchmarks/sequence_nordland.py --places 300

Writes benchmarks/results/sequence_nordland.json.
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from sequence_corridor import KEYS, line, run  # noqa: E402

from service.vpr.images import read_image  # noqa: E402
from service.vpr.metrics import GroundTruth, evaluate_similarity  # noqa: E402
from service.vpr.sequence import MPF, SIC, AMuSIC, MuSIC, SeqSLAM  # noqa: E402
from service.vpr.sequence.a_music import PRESETS as A_PRESETS  # noqa: E402
from service.vpr.techniques import make_technique  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

DEFAULT_DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", REPO.parent / "shared" / "data")) / "nordland"


def matrices(data: Path, start: int, places: int) -> dict[str, np.ndarray]:
    names = sorted(p.name for p in (data / "summer").glob("images-*.png"))[start:start + places]
    refs = [read_image(str(data / "summer" / n)) for n in names]
    queries = [read_image(str(data / "winter" / n)) for n in names]
    out = {}
    for t in ("hog", "sad"):
        tech = make_technique(t).fit(refs)
        out[t] = np.asarray(tech.score_batch(queries), dtype=np.float32)
        print(f"scored {t}: {out[t].shape}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--start", type=int, default=1000)
    ap.add_argument("--places", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "sequence_nordland.json")
    args = ap.parse_args()
    if not (args.data / "summer").is_dir():
        raise SystemExit(f"nordland data not found at {args.data} (reads ../shared/data in place)")
    mats = matrices(args.data, args.start, args.places)
    n = args.places
    gt = GroundTruth.from_tolerance(n, n, 1)
    techs = tuple(mats)
    res: dict = {"data": str(args.data), "start": args.start, "places": n, "tolerance": 1}
    print(f"{'method':48s} " + " ".join(f"{k.replace('recall_at_', 'R@')[:6]:>6s}" for k in KEYS))
    res["single"] = {}
    for t in techs:
        m = {k: round(float(v), 4) for k, v in evaluate_similarity(mats[t], gt).items() if v is not None}
        res["single"][t] = m
        print(line(f"single {t}", m))
    res["sic"] = {}
    for cfg, kw in {"thesis K200 F20 W1 conf=theta": dict(k=200, f=20, w=1, confidence="theta"),
                    "table5.2 K200 F25 W3 conf=theta": dict(k=200, f=25, w=3, confidence="theta"),
                    "table5.2 K200 F25 W3 refine conf=theta": dict(k=200, f=25, w=3, refine=True, confidence="theta"),
                    "tuned K200 F25 W1 conf=score": dict(k=200, f=25, w=1),
                    "K200 F20 W1 refine conf=theta": dict(k=200, f=20, w=1, refine=True, confidence="theta")}.items():
        for t in techs:
            m = run(SIC(t, n, **kw), mats, gt)
            res["sic"][f"{t} {cfg}"] = m
            print(line(f"SIC {t} {cfg}", m))
    res["music"] = {}
    for (f, w), rule, conf in itertools.product([(20, 1), (25, 1), (25, 3)],
                                                ["theta", "standing", "margin", "zmargin"],
                                                ["theta", "score"]):
        m = run(MuSIC(techs, n, k=200, f=f, w=w, rule=rule, confidence=conf), mats, gt)
        name = f"F{f} W{w} rule={rule} conf={conf}"
        res["music"][name] = m
        print(line(f"MuSIC {name}", m, f"chosen={m['chosen']}"))
    music_runs = 2 * n
    res["a_music"] = {}
    for name, kw in {"preset thesis": A_PRESETS["thesis"], "constructor defaults": {},
                     "preset tuned (deprecated alias of the defaults)": A_PRESETS["tuned"]}.items():
        m = run(AMuSIC(techs, n, **kw), mats, gt)
        m["runs_vs_music"] = round(m["technique_runs"] / music_runs, 4)
        res["a_music"][name] = m
        print(line(f"A-MuSIC {name}", m, f"runs {m['runs_vs_music']:.0%} of MuSIC, resel={m['reselections']}"))
    res["a_music_grid"] = []
    for f, e, w, err in itertools.product([20, 25], [0.5, 0.7], [1, 3], ["theta", "current"]):
        m = run(AMuSIC(techs, n, k=200, f=f, e=e, w=w, error=err), mats, gt)
        m.update(f=f, e=e, w=w, error=err, runs_vs_music=round(m["technique_runs"] / music_runs, 4))
        res["a_music_grid"].append(m)
        print(line(f"  A-MuSIC F{f} E{e} W{w} error={err}", m,
                   f"runs {m['runs_vs_music']:.0%} resel={m['reselections']}"))
    res["mpf"] = run(MPF(techs, n), mats, gt)
    print(line("MPF (seq_len 20, jumps 0..5)", res["mpf"]))
    res["seqslam"] = {t: run(SeqSLAM(t, n), mats, gt) for t in techs}
    for t, m in res["seqslam"].items():
        print(line(f"SeqSLAM {t}", m))
    print("reliability flag (agree, 5 frames, +-2): precision of flagged matches vs R@1, coverage")
    for group in ("sic", "music", "a_music"):
        for name, m in res[group].items():
            if m.get("reliable_precision") is not None and ("tuned" in name or "F25 W1 rule=zmargin conf=theta" in name):
                print(f"  {group} {name}: precision {m['reliable_precision']:.3f} vs R@1 "
                      f"{m['recall_at_1']:.3f}, coverage {m['reliable_coverage']:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(with_cpu(res), indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
