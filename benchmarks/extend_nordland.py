"""Growing a map: Nordland summer places 1000..1499, extended by 1500..1999, against a map built from all 1000.

    nice -n 10 python benchmarks/extend_nordland.py [--techniques droso_tags,hog,sad] [--out FILE]

Through the models store in a temporary folder, as `vprloc map create/train/extend` run it: the base
version (500 places) is created and trained, then extended by the next 500 (``extend_version``); a
third version is created and trained from all 1000 at once. Each version is loaded and scored on the
winter frames 1000..1999 (tolerance 1): R@1, VPR-Bench AUC and standard AUC, and the wall time of
the extension against the full build (each includes writing and checksumming the model files).
RegionDrosoNet is not in the default list: it cannot append (one output column per place; training
only the new columns was measured in ``region_drosonet_extend.py`` and does not come close) and is
trained again on all places, so its extension costs a full build (``--techniques region_drosonet``
measures that). The appending techniques decode only the new references.

Writes benchmarks/results/extend_nordland.json. Reads ../shared/data/nordland in place.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

from service.store import MapRegistry, ModelsStore
from service.vpr.datasets import list_images, load_traversal
from service.vpr.metrics import GroundTruth, evaluate_similarity
from service.vpr.techniques import droso, droso_tags, hog, sad  # noqa: F401  (loaded up front)
from cpu_record import with_cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def upload(paths):
    return [(p.name, p.read_bytes()) for p in paths]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--techniques", default="droso_tags,hog,sad")
    ap.add_argument("--base-places", type=int, default=500,
                    help="places 1000 .. 1000+B-1 make the base version, the rest up to 1999 extend it")
    ap.add_argument("--out", type=Path, default=RESULTS / "extend_nordland.json")
    args = ap.parse_args()
    if not (DATA / "nordland").is_dir():
        print(f"skipped: {DATA / 'nordland'} not found", file=sys.stderr)
        return 0
    torch.set_num_threads(1)
    techniques = tuple(args.techniques.split(","))
    summer = list_images(DATA / "nordland" / "summer")
    _, winter = load_traversal(DATA / "nordland" / "winter")
    queries = winter[1000:2000]
    gt = GroundTruth.from_tolerance(1000, 1000, 1)
    with tempfile.TemporaryDirectory(prefix="vprloc-extend-") as root:
        store = ModelsStore(root)
        cut = 1000 + args.base_places
        base = store.create_version("nordland", upload(summer[1000:cut])).version
        store.train_version("nordland", base, techniques=techniques)
        t0 = time.perf_counter()
        grown = store.extend_version("nordland", upload(summer[cut:2000]))
        extend_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        full = store.create_version("nordland", upload(summer[1000:2000])).version
        store.train_version("nordland", full, techniques=techniques)
        full_s = time.perf_counter() - t0
        registry = MapRegistry(store)
        out = {}
        for name in techniques:
            row = {}
            for label, version in (("extended", grown.version), ("full", full)):
                tech = registry.get("nordland", version).techniques[name]
                m = evaluate_similarity(tech.score_batch(queries), gt)
                row[label] = {k: m.get(k) for k in ("recall_at_1", "auc_vprbench", "auc")}
            row["identical_arrays"] = all(
                (registry.get("nordland", grown.version).techniques[name].arrays()[k] == a).all()
                for k, a in registry.get("nordland", full).techniques[name].arrays().items())
            row["fit_seconds"] = {"extend": grown.techniques[name].fit_seconds,
                                  "full": store.version_info("nordland", full).techniques[name].fit_seconds}
            row["fit_extend_over_full"] = row["fit_seconds"]["extend"] / row["fit_seconds"]["full"]
            out[name] = row
            print(f"{name}: {row}", flush=True)
    doc = {"data": f"base: nordland summer 1000..{cut - 1}, extended by {cut}..1999; full: 1000..1999 at once; "
                   "queries winter 1000..1999, tolerance 1", "new_over_all_places": (2000 - cut) / 1000,
           "techniques": out, "extend_seconds": extend_s, "full_build_seconds": full_s,
           "extend_over_full": extend_s / full_s, "load_avg_1m": os.getloadavg()[0]}
    args.out.parent.mkdir(exist_ok=True)
    args.out.write_text(json.dumps(with_cpu(doc), indent=1))
    print(json.dumps({k: v for k, v in doc.items() if k != "techniques"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
