"""Issue 21's kernel targets, before and after, in one run: each tree's own code scores the same model.

    python benchmarks/kernel_targets.py --before /tmp/before [--repeats 3] [--train-repeats 1]

``--before`` is a worktree at the starting commit (``git worktree add /tmp/before 5415265``); this tree
is "after". Every measurement runs in a fresh process whose ``service`` package is that tree's
(PYTHONPATH), alternating before/after (ABBA) so drift in the machine's load falls on both. One model
file is trained once (this tree's code, Nordland tuning places 0..999, summer, default schedule) and
loaded by both trees (the format is unchanged). Queries: the winter images of the same places, resized
to 640x480 grayscale frames (decoded, as drosonet_speed.py has them). Measured (CPU and wall medians; one thread unless said):

- single-frame fused match (``match``: nets and vote, N = 1000);
- batch of 16 (``topk_votes_batch``), per query; int8 logits (``int_logits_batch``) and codes (the dense
  projection, ``codes_batch``) of 64 queries, per query;
- both cores: ``score_batch`` of 1000 frames end to end and ``match_batch`` (nets + vote) in queries/s;
- training (``--train-repeats``): fitting RegionDrosoNet on the 1000 places, default schedule. The
  before tree trains in emulated bf16 (~30 s per epoch here), so it runs ``--before-epochs`` epochs and
  its 60-epoch time is extrapolated from the per-epoch times (progress callbacks) and the fixed cost.

Writes benchmarks/results/kernel_targets.json and prints the table with the CPU and its flags.
``--paired`` instead runs the single-frame and batch-16 kernels of both trees in one process, call by
call in turn (the before tree's ``service/vpr`` imported under another name), checks that both give the
same votes, and writes kernel_targets_paired.json: the comparison least moved by a changing load.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", REPO.parent / "shared" / "data")) / "nordland"
PLACES = slice(0, 1000)  # the tuning block
MODEL = Path("/tmp/vprloc_kernel_targets/region_drosonet_tuning_0_999")


def frames(n: int) -> list[np.ndarray]:
    import cv2

    from service.vpr.datasets import load_traversal

    winter = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im
              for im in load_traversal(DATA / "winter")[1][PLACES]]
    return [cv2.resize(winter[i % len(winter)], (640, 480), interpolation=cv2.INTER_LINEAR) for i in range(n)]


def timed(fn, repeats: int) -> dict:
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.thread_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return {"wall_ms": float(np.median(wall) * 1e3), "cpu_ms": float(np.median(cpu) * 1e3)}


def measure(repeats: int) -> dict:
    """One tree's figures (runs in the child process)."""
    import numba
    import torch

    from service.vpr.artifacts import load_technique

    tech = load_technique(MODEL)
    ens = tech.ensemble
    k, temp = tech.top_k, tech.vote_temperature
    queries = frames(64)
    enc = tech.encode_batch(queries)
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    out: dict = {}
    cycle = iter(range(10**9))
    out["single_fused_match_ms"] = timed(lambda: tech.match(enc[next(cycle) % 64]), 20 * repeats)
    per = {"batch16_match_ms_per_query": (lambda: ens.topk_votes_batch(enc[:16], k, temp), 16),
           "batch64_int8_logits_ms_per_query": (lambda: ens.int_logits_batch(enc), 64),
           "batch64_codes_ms_per_query": (lambda: ens.codes_batch(enc), 64)}
    for name, (fn, size) in per.items():
        t = timed(fn, repeats)
        out[name] = {key: v / size for key, v in t.items()}
    batch = frames(1000)
    encoded = tech.encode_batch(batch)
    tech.score_batch(batch[:64])
    for name, fn in (("score_batch_queries_per_s", lambda: tech.score_batch(batch)),
                     ("match_batch_queries_per_s", lambda: tech.match_batch(encoded))):
        rates, cpu = [], []
        for _ in range(max(1, repeats // 2)):
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            rates.append(len(batch) / (time.perf_counter() - t0))
            cpu.append((time.process_time() - c0) / len(batch) * 1e3)
        out[name] = {"queries_per_s": float(np.median(rates)), "cpu_ms_per_query": float(np.median(cpu))}
    return out


def train(epochs: int | None) -> dict:
    """Fit RegionDrosoNet on the 1000 tuning places; per-epoch times from the progress callback."""
    from service.vpr.datasets import load_traversal
    from service.vpr.drosonet import DEFAULT_SCHEDULE
    from service.vpr.techniques import make_technique

    refs = load_traversal(DATA / "summer")[1][PLACES]
    n_epochs = epochs or DEFAULT_SCHEDULE.epochs
    tech = make_technique("region_drosonet", seed=0, **({} if epochs is None else {"epochs": epochs}))
    stamps: list[float] = []
    c0, t0 = time.process_time(), time.perf_counter()
    tech.fit(refs, progress=lambda fraction, message: stamps.append(time.perf_counter()))
    total = time.perf_counter() - t0
    cpu = time.process_time() - c0
    ends = stamps[-n_epochs:]  # one call per epoch (the technique may add calls of its own before)
    per_epoch = float(np.median(np.diff(ends))) if len(ends) > 1 else float("nan")
    fixed = (ends[0] - t0) - per_epoch
    return {"epochs_run": n_epochs, "seconds": total, "cpu_seconds": cpu, "seconds_per_epoch": per_epoch,
            "fixed_seconds": fixed, "default_schedule_seconds": fixed + DEFAULT_SCHEDULE.epochs * per_epoch,
            "extrapolated": n_epochs != DEFAULT_SCHEDULE.epochs}


def _vpr_of(tree: Path, name: str):
    """The ``service.vpr`` package of another tree, imported as ``name`` (it imports only itself)."""
    import importlib
    import importlib.util

    root = tree / "service" / "vpr"
    spec = importlib.util.spec_from_file_location(name, root / "__init__.py", submodule_search_locations=[str(root)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    techniques = importlib.import_module(f"{name}.techniques")
    registry = techniques._REGISTRY  # technique classes are found by absolute module name: point it here
    for key, (mod, cls) in registry.items():
        registry[key] = (mod.replace("service.vpr", name, 1), cls)
    return importlib.import_module(f"{name}.artifacts")


def paired(before: Path, repeats: int) -> dict:
    """Both trees' kernels in this one process, call by call in turn, so both see the same load: the
    single-frame match (and whether the two give the same votes) and the batch of 16."""
    import numba
    import torch

    from service.vpr import artifacts

    techs = {"before": _vpr_of(before, "vpr_before").load_technique(MODEL), "after": artifacts.load_technique(MODEL)}
    where = {name: sys.modules[type(t.ensemble).__module__].__file__ for name, t in techs.items()}
    assert where["before"].startswith(str(before)) and not where["after"].startswith(str(before)), where
    queries = frames(64)
    enc = {name: tech.encode_batch(queries) for name, tech in techs.items()}
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    same = all(np.array_equal(techs["before"].match(enc["before"][i]), techs["after"].match(enc["after"][i]))
               for i in range(64))
    out: dict = {"modules": where, "same_votes_64_queries": bool(same), "encoded_equal": bool(np.array_equal(enc["before"], enc["after"]))}
    calls = {"single_fused_match_ms": (lambda name, i: techs[name].match(enc[name][i % 64]), 1, 100 * repeats),
             "batch16_match_ms_per_query": (lambda name, i: techs[name].ensemble.topk_votes_batch(
                 enc[name][16 * (i % 4):16 * (i % 4) + 16], techs[name].top_k, techs[name].vote_temperature), 16, 4 * repeats)}
    for key, (fn, size, n) in calls.items():
        times: dict[str, list[float]] = {"before": [], "after": []}
        fn("before", 0), fn("after", 0)
        for i in range(n):
            for name in (("before", "after") if i % 2 == 0 else ("after", "before")):
                c0 = time.thread_time()
                fn(name, i)
                times[name].append((time.thread_time() - c0) * 1e3 / size)
        ratios = np.array(times["before"]) / np.array(times["after"])
        out[key] = {"before_cpu_ms": float(np.median(times["before"])), "after_cpu_ms": float(np.median(times["after"])),
                    "gain_median_of_pairs": float(np.median(ratios)), "pairs": n}
    return out


def child(tree: Path, args: list[str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = ["nice", "-n", "5", sys.executable, str(Path(__file__).resolve()), *args]
    done = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{tree}: {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def ensure_model() -> None:
    if MODEL.with_suffix(".json").exists():
        return
    from service.vpr.artifacts import save_technique
    from service.vpr.datasets import load_traversal
    from service.vpr.techniques import make_technique

    refs = load_traversal(DATA / "summer")[1][PLACES]
    save_technique(make_technique("region_drosonet", seed=0).fit(refs), MODEL)


ROWS = [("single_fused_match_ms", "single-frame fused match, ms", "cpu_ms", False),
        ("batch16_match_ms_per_query", "batch of 16, ms per query", "cpu_ms", False),
        ("batch64_int8_logits_ms_per_query", "int8 logits, 64 queries, ms per query", "cpu_ms", False),
        ("batch64_codes_ms_per_query", "codes (x H), 64 queries, ms per query", "cpu_ms", False),
        ("score_batch_queries_per_s", "score_batch both cores, queries/s", "queries_per_s", True),
        ("match_batch_queries_per_s", "nets+vote both cores, queries/s", "queries_per_s", True)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", type=Path, help="a worktree at the starting commit")
    ap.add_argument("--repeats", type=int, default=3, help="before/after pairs of the scoring measurements")
    ap.add_argument("--train-repeats", type=int, default=1)
    ap.add_argument("--before-epochs", type=int, default=3)
    ap.add_argument("--measure", type=int, metavar="REPEATS", help=argparse.SUPPRESS)
    ap.add_argument("--train", type=int, metavar="EPOCHS", help=argparse.SUPPRESS)  # 0: the default schedule
    ap.add_argument("--paired", action="store_true",
                    help="only the single-frame and batch-16 kernels of both trees, in turn in one process")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "kernel_targets.json")
    args = ap.parse_args()
    if args.measure is not None:
        print(json.dumps(measure(args.measure)))
        return 0
    if args.train is not None:
        print(json.dumps(train(args.train or None)))
        return 0
    if args.before is None or not (DATA / "summer").is_dir():
        print("needs --before and ../shared/data/nordland", file=sys.stderr)
        return 2
    sys.path.insert(0, str(HERE))
    from cpu_record import cpu_line, cpu_record

    ensure_model()
    if args.paired:
        load0 = os.getloadavg()[0]
        res = paired(args.before.resolve(), args.repeats)
        doc = {"cpu": cpu_record(), "load_avg_1m": [load0, os.getloadavg()[0]], **res,
               "command": " ".join(["python", "benchmarks/kernel_targets.py", *sys.argv[1:]])}
        out = args.out.with_name(args.out.stem + "_paired.json")
        out.write_text(json.dumps(doc, indent=1))
        print(cpu_line())
        print(f"same votes before and after on 64 queries: {res['same_votes_64_queries']}")
        for key in ("single_fused_match_ms", "batch16_match_ms_per_query"):
            r = res[key]
            print(f"{key:30s} before {r['before_cpu_ms']:8.3f}  after {r['after_cpu_ms']:8.3f}  "
                  f"gain {r['gain_median_of_pairs']:.2f}x (median of {r['pairs']} pairs, CPU ms)")
        return 0
    trees = {"before": args.before.resolve(), "after": REPO}
    runs: dict[str, list] = {"before": [], "after": []}
    loads = [os.getloadavg()[0]]
    for rep in range(args.repeats):
        for name in (("before", "after") if rep % 2 == 0 else ("after", "before")):
            runs[name].append(child(trees[name], ["--measure", "5"]))
            loads.append(os.getloadavg()[0])
            print(f"[{time.strftime('%H:%M:%S')}] {name} run {rep + 1} done (load {loads[-1]:.1f})", flush=True)
    training: dict[str, list] = {"before": [], "after": []}
    for rep in range(args.train_repeats):
        for name in (("before", "after") if rep % 2 == 0 else ("after", "before")):
            training[name].append(child(trees[name], ["--train", str(args.before_epochs if name == "before" else 0)]))
            loads.append(os.getloadavg()[0])
            print(f"[{time.strftime('%H:%M:%S')}] {name} training {rep + 1}: {training[name][-1]}", flush=True)

    table = {}
    for key, label, field, higher in ROWS:
        b = float(np.median([r[key][field] for r in runs["before"]]))
        a = float(np.median([r[key][field] for r in runs["after"]]))
        table[key] = {"label": label, "field": field, "before": b, "after": a,
                      "gain": (a / b) if higher else (b / a)}
    if args.train_repeats:
        def seconds(r: dict) -> float:  # measured, or extrapolated when fewer epochs ran
            return r["default_schedule_seconds"] if r["extrapolated"] else r["seconds"]

        b = float(np.median([seconds(r) for r in training["before"]]))
        a = float(np.median([seconds(r) for r in training["after"]]))
        table["training_seconds"] = {"label": "training N=1000, default schedule, s", "field": "seconds",
                                     "before": b, "after": a, "gain": b / a,
                                     "before_extrapolated_from_epochs": args.before_epochs}
    doc = {"cpu": cpu_record(), "load_avg_1m": {"min": min(loads), "median": float(np.median(loads)), "max": max(loads)},
           "before_tree": str(trees["before"]), "after_tree": str(REPO), "repeats": args.repeats,
           "table": table, "runs": runs, "training": training, "model": str(MODEL), "places": "nordland 0..999",
           "command": " ".join(["python", "benchmarks/kernel_targets.py", *sys.argv[1:]])}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))
    print(cpu_line())
    print(f"load average (1 min) during the run: min {min(loads):.1f}, median {np.median(loads):.1f}, max {max(loads):.1f}")
    print(f"{'target':44s} {'before':>10s} {'after':>10s} {'gain':>7s}   (medians of {args.repeats} runs each)")
    for row in table.values():
        print(f"{row['label']:44s} {row['before']:10.3f} {row['after']:10.3f} {row['gain']:6.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
