"""The sequence defaults re-checked on the Nordland tuning block with RegionDrosoNet's final default.

``sequence_tuning.py`` chose the sequence layer's defaults with RegionDrosoNet at vote temperature 1;
its default is now 0.5 (``service/vpr/techniques/droso.py``). This re-runs the neighbourhood of the
choice (F, rule; A-MuSIC's selection length) on the tuning block only, with the matrices of ``quality_cache.py``.

    python benchmarks/sequence_confirm.py

Writes benchmarks/results/sequence_confirm.json.
"""
from __future__ import annotations

import itertools
import json
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from quality_cache import technique_run  # noqa: E402
from quality_protocol import rdn_params  # noqa: E402
from sequence_corridor import run  # noqa: E402

from service.vpr.metrics import GroundTruth  # noqa: E402
from service.vpr.sequence import SIC, AMuSIC, MuSIC  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

TECHS = ("region_drosonet", "hog", "sad")


def main() -> None:
    mats = {t: technique_run(t, 0, 1000, rdn_params("default") if t == "region_drosonet" else {}).similarity
            for t in TECHS}
    gt = GroundTruth.from_tolerance(1000, 1000, 1)
    res = {"block": "nordland 0..999, winter vs summer, tol 1", "load_avg_1m": os.getloadavg()[0],
           "region_drosonet_params": rdn_params("default"), "music": [], "a_music": []}
    keys = ("recall_at_1", "auc_vprbench", "auc", "technique_runs", "reliable_precision", "reliable_coverage")
    for f, (rule, conf) in itertools.product([40, 60, 80, 100], [("theta", "theta"), ("zmargin", "score")]):
        kw = dict(f=f, w=1, rule=rule, confidence=conf)
        row = {"params": kw, "music": {k: v for k, v in run(MuSIC(TECHS, 1000, **kw), mats, gt).items() if k in keys},
               "sic": {t: {k: v for k, v in run(SIC(t, 1000, **kw), mats, gt).items() if k in keys} for t in TECHS}}
        res["music"].append(row)
        print(kw, "MuSIC", row["music"], "SIC R@1", {t: r["recall_at_1"] for t, r in row["sic"].items()}, flush=True)
    for kw in (dict(), dict(f=100), dict(f=60), dict(rule="theta", confidence="theta"),
               dict(select_frames=10), dict(select_frames=20), dict(select_frames=40)):
        m = {k: v for k, v in run(AMuSIC(TECHS, 1000, **kw), mats, gt).items() if k in keys}
        m["runs_vs_music"] = m["technique_runs"] / 3000
        res["a_music"].append({"params": kw, **m})
        print("A-MuSIC", kw, m, flush=True)
    out = REPO / "benchmarks" / "results" / "sequence_confirm.json"
    out.write_text(json.dumps(with_cpu(res), indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
