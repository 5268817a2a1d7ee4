"""Training-free baselines (HOG, CoHOG, SAD) on the Nordland dev block: single-frame accuracy and timing.

Data: ../shared/data/nordland (read in place), summer = reference map, winter = queries, the dev
block = sorted file names [1000:2000] (the validation block, docs/design.md "Evaluation protocol"); ground
truth: the aligned place +- 1 (tolerance 1).

For every technique: fit on the references; then, one query at a time, time ``encode`` (pre-processing
included, from the decoded image) and ``match`` (the similarity vector over all N places) and keep
the vector. Timing is single-threaded (``torch.set_num_threads(1)``, ``cv2.setNumThreads(1)``); the
figures are medians over the queries. Accuracy: R@1, R@5, the VPR-Bench and standard AUCs from
:mod:`service.vpr.metrics` on the (queries x places) similarity matrix.

    python benchmarks/baselines_nordland.py                 # all three, the full dev block
    python benchmarks/baselines_nordland.py --techniques hog sad --places 300

Prints a table and writes benchmarks/results/baselines_nordland.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.vpr.images import read_image  # noqa: E402
from service.vpr.metrics import GroundTruth, evaluate_similarity  # noqa: E402
from service.vpr.techniques import make_technique  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

DEFAULT_DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", REPO.parent / "shared" / "data")) / "nordland"


def load_block(data: Path, start: int, places: int) -> tuple[list[np.ndarray], list[np.ndarray], list[str]]:
    names = sorted(p.name for p in (data / "summer").glob("images-*.png"))[start:start + places]
    if len(names) < places:
        raise SystemExit(f"{data}: only {len(names)} places from index {start}, {places} requested")
    refs = [read_image(str(data / "summer" / n)) for n in names]
    queries = [read_image(str(data / "winter" / n)) for n in names]
    return refs, queries, names


def run(name: str, refs, queries, tolerance: int) -> dict:
    tech = make_technique(name)
    t0 = time.perf_counter()
    tech.fit(refs)
    fit_s = time.perf_counter() - t0
    tech.score(queries[0])  # warm-up (first-call allocations, lazy imports)
    enc_t, match_t, enc_cpu, match_cpu = [], [], [], []
    sims = np.empty((len(queries), tech.n_places), dtype=np.float32)
    for i, q in enumerate(queries):
        c0, t0 = time.thread_time(), time.perf_counter()
        e = tech.encode(q)
        c1, t1 = time.thread_time(), time.perf_counter()
        sims[i] = tech.match(e)
        c2, t2 = time.thread_time(), time.perf_counter()
        enc_t.append(t1 - t0)
        match_t.append(t2 - t1)
        enc_cpu.append(c1 - c0)
        match_cpu.append(c2 - c1)
    gt = GroundTruth.from_tolerance(len(queries), tech.n_places, tolerance)
    m = evaluate_similarity(sims, gt)
    correct = np.abs(sims.argmax(axis=1) - np.arange(len(queries))) <= tolerance
    return {
        "technique": name,
        "params": tech.params(),
        "recall_at_1": float(correct.mean()),
        "recall_at_5": m.get("recall_at_5"),
        "auc_vprbench": m.get("auc_vprbench"),
        "auc_standard": m.get("auc"),
        "encode_ms_median": 1e3 * statistics.median(enc_t),
        "match_ms_median": 1e3 * statistics.median(match_t),
        "encode_cpu_ms_median": 1e3 * statistics.median(enc_cpu),
        "match_cpu_ms_median": 1e3 * statistics.median(match_cpu),
        "encode_ms_p90": 1e3 * float(np.percentile(enc_t, 90)),
        "match_ms_p90": 1e3 * float(np.percentile(match_t, 90)),
        "fit_s": fit_s,
        "model_bytes": tech.nbytes(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--start", type=int, default=1000)
    ap.add_argument("--places", type=int, default=1000)
    ap.add_argument("--tolerance", type=int, default=1)
    ap.add_argument("--techniques", nargs="+", default=["hog", "cohog", "sad"])
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "baselines_nordland.json")
    args = ap.parse_args(argv)
    if not (args.data / "summer").is_dir():
        print(f"skipped: {args.data} is missing (the benchmark reads ../shared/data in place)")
        return 0
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    refs, queries, names = load_block(args.data, args.start, args.places)
    results = []
    for name in args.techniques:
        r = run(name, refs, queries, args.tolerance)
        results.append(r)
        print(f"{name}: R@1 {r['recall_at_1']:.3f}  encode {r['encode_ms_median']:.2f} ms  "
              f"match {r['match_ms_median']:.2f} ms", flush=True)
    header = (f"{'technique':<10}{'R@1':>7}{'R@5':>7}{'AUC(VPR-Bench)':>16}{'AUC(std)':>10}"
              f"{'encode ms':>11}{'(cpu)':>8}{'match ms':>10}{'(cpu)':>8}{'fit s':>8}")
    print(f"\nNordland winter vs summer, places {args.start}..{args.start + args.places - 1}, tolerance {args.tolerance}, one thread")
    print(header)
    for r in results:
        print(f"{r['technique']:<10}{r['recall_at_1']:>7.3f}{r['recall_at_5']:>7.3f}{r['auc_vprbench']:>16.3f}"
              f"{r['auc_standard']:>10.3f}{r['encode_ms_median']:>11.2f}{r['encode_cpu_ms_median']:>8.2f}"
              f"{r['match_ms_median']:>10.2f}{r['match_cpu_ms_median']:>8.2f}{r['fit_s']:>8.1f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "benchmark": "baselines_nordland",
        "data": "nordland winter (query) vs summer (reference)",
        "places": [names[0], names[-1]],
        "start": args.start,
        "n_places": args.places,
        "tolerance": args.tolerance,
        "threads": 1,
        "timing": ("median per query over all queries; encode from the decoded image, match = one similarity "
                   "vector; *_ms = wall clock, *_cpu_ms = this thread's CPU time (excludes time descheduled "
                   "on a shared machine)"),
        "load_average_at_end": os.getloadavg(),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "python": platform.python_version(),
                    "numpy": np.__version__, "opencv": cv2.__version__, "torch": torch.__version__},
        "command": "python benchmarks/baselines_nordland.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "results": results,
    }
    args.out.write_text(json.dumps(with_cpu(payload), indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
