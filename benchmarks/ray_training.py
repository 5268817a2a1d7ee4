"""RegionDrosoNet training on a local Ray instance against the local fit: seconds, and identical models?

    python benchmarks/ray_training.py [--start 1000 --count 1000] [--cpus 2] [--seed 0]

The map is the Nordland summer block (places 1000..1999 by default, read in place from
../shared/data/nordland), trained with the default schedule. "local" is what a local executor's worker
process does (``technique.fit``: one process, torch's pool on every core); "ray" is what the Ray
executor's driver does (:func:`service.jobs.net_training.fit_with` a
:class:`~service.jobs.ray_executor.RayNetTrainer`: the 82 nets in one task per CPU of a
``ray.init(num_cpus=...)`` instance started here, no dashboard), first with as many torch threads per
task as the local fit uses (the executor's default: the same model, byte for byte), then with one
thread per task (faster on a small node, but the float sums differ). The first Ray run includes
starting its worker processes (imports of torch and the engine); the others reuse them. Prints a table and
writes benchmarks/results/ray_training.json with the machine's load average (the machine is shared).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import sys
import time
from pathlib import Path

import numpy as np

from service.vpr.datasets import load_traversal
from service.vpr.techniques import make_technique
from cpu_record import with_cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--start", type=int, default=1000)
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--cpus", type=int, default=2, help="CPUs of the local Ray instance (= tasks per training)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not (DATA / "nordland").is_dir():
        print(f"skipped: {DATA / 'nordland'} not found", file=sys.stderr)
        return 0
    try:
        import ray
    except ImportError:
        print("skipped: ray is not installed (pip install -e '.[ray]')", file=sys.stderr)
        return 0
    from service.jobs.net_training import fit_with
    from service.jobs.ray_executor import RayNetTrainer

    say = lambda msg: print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)  # noqa: E731
    _, refs = load_traversal(DATA / "nordland" / "summer")
    refs = refs[args.start:args.start + args.count]
    load_before = os.getloadavg()

    say(f"local fit of region_drosonet on {len(refs)} places")
    make_technique("region_drosonet", seed=args.seed, epochs=1).fit(refs[:50])  # compile the kernels first
    local = make_technique("region_drosonet", seed=args.seed)
    t0 = time.perf_counter()
    local.fit(refs)
    local_s = time.perf_counter() - t0
    say(f"local: {local_s:.1f} s")

    os.environ.setdefault("RAY_AUTH_TOKEN", secrets.token_hex(16))  # this run's own instance: a token of its own
    ray.init(num_cpus=args.cpus, include_dashboard=False, object_store_memory=512 * 1024**2,
             logging_level=logging.WARNING, log_to_driver=False)
    host_threads = os.cpu_count() or 1
    slices = RayNetTrainer().plan(local.ensemble.n_nets)
    runs = []
    for label, threads in ((f"ray, {host_threads} threads/task (cold)", host_threads),
                           (f"ray, {host_threads} threads/task", host_threads), ("ray, 1 thread/task", 1)):
        tech = make_technique("region_drosonet", seed=args.seed)
        t0 = time.perf_counter()
        fit_with(RayNetTrainer(poll_s=0.5, threads=threads))(tech, refs, None)
        seconds = time.perf_counter() - t0
        a, b = local.arrays(), tech.arrays()
        identical = set(a) == set(b) and all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]) for k in a)
        runs.append({"run": label, "threads_per_task": threads, "seconds": round(seconds, 2),
                     "identical_int8_model": bool(identical)})
        say(f"{label}: {seconds:.1f} s, identical: {identical}")
    ray.shutdown()

    doc = {
        "data": f"nordland summer, places {args.start}..{args.start + len(refs) - 1}",
        "technique": "region_drosonet", "params": local.params(), "seed": args.seed,
        "machine": {"cpus": os.cpu_count(), "load_avg_before": load_before, "load_avg_after": os.getloadavg()},
        "ray": {"version": ray.__version__, "num_cpus": args.cpus, "tasks": len(slices),
                "nets_per_task": [len(s) for s in slices]},
        "local_seconds": round(local_s, 2),
        "runs": [{**r, "ratio_to_local": round(r["seconds"] / local_s, 3)} for r in runs],
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "ray_training.json").write_text(json.dumps(with_cpu(doc), indent=1))
    print(f"{'run':32s} {'seconds':>8s} {'ratio':>7s}  identical int8 model")
    print(f"{f'local (one process, {host_threads} threads)':32s} {local_s:8.1f} {1.0:7.2f}  -")
    for r in doc["runs"]:
        print(f"{r['run']:32s} {r['seconds']:8.1f} {r['ratio_to_local']:7.2f}  {r['identical_int8_model']}")
    print(f"load average before {load_before[0]:.2f}, after {doc['machine']['load_avg_after'][0]:.2f} "
          f"({os.cpu_count()} CPUs); Ray {ray.__version__}, {len(slices)} tasks of {[len(s) for s in slices]} nets")
    return 0 if all(r["identical_int8_model"] for r in runs if r["threads_per_task"] == host_threads) else 1


if __name__ == "__main__":
    sys.exit(main())
