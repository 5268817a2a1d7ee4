"""The sequence layer's own cost per frame against the map size (thesis Fig. 5.5).

Technique scoring is excluded (thesis ch. 5.2.2): the vectors are synthetic and made outside the
timed region; what is timed is ``method.step`` (``replay``'s ``step_ms``), per frame, after a warm-up
of 40 frames (the history is full from frame F on). Four techniques, K = 200, F = 25, W = 1 (our
choice) and W = 3 (Table 5.2), N = 1000, 10000, 100000; beside them SeqSLAM (one technique, OpenSeqSLAM2
defaults) and MPF (the four techniques, 20 frames, jumps 0..5). "MuSIC F=0" keeps only the intake
(reading, z-scoring and the top-K of each vector, no history search) to show what part of the cost
grows with N. The "kept M" rows are the same methods keeping candidate sets
(``service/vpr/candidates.py``; M = 200 is the default above 20 000 places): each frame arrives as its
M best places, reduced outside the timed region as a technique worker reduces it; "whole" rows keep
whole vectors (``candidates=0``).

Two kinds of synthetic vectors: ``route`` (a bump travelling along the map plus Gaussian noise, like
real similarity vectors: the top-K cluster around a few places) and ``random`` (pure noise: the top-K
are scattered over the map, the worst case for memory access).

The machine may be shared and noisy: every figure is the median over frames, and the median over
``--repeats`` runs; ratios to N = 1000 are given.

    python benchmarks/sequence_overhead.py
    python benchmarks/sequence_overhead.py --sizes 1000 10000 --frames 120 --repeats 2

Writes benchmarks/results/sequence_overhead.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.vpr.candidates import Candidates  # noqa: E402
from service.vpr.sequence import MPF, SIC, AMuSIC, MuSIC, SeqSLAM, replay  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

TECH = ("t1", "t2", "t3", "t4")
KEPT = (200, 1000)
WARMUP = 40


def vectors(kind: str, n: int, frames: int, seed: int):
    """score_fn over a small bank of precomputed vectors (cycled), float32 like real techniques."""
    rng = np.random.default_rng(seed)
    bank = {}
    places = np.arange(n, dtype=np.float32)
    n_bank = 16
    for i, t in enumerate(TECH):
        rows = np.empty((n_bank, n), dtype=np.float32)
        for q in range(n_bank):
            rows[q] = rng.standard_normal(n).astype(np.float32) * (0.5 + 0.2 * i)
            if kind == "route":
                rows[q] += np.exp(-0.5 * ((places - (q * 7 + 3) % n) / 2.0) ** 2) * 3.0
        bank[t] = rows

    def score(t: str, q: int) -> np.ndarray:
        return bank[t][q % n_bank]

    return score


def kept(score, m: int):
    """The same frames handed over as their ``m`` best places (``Candidates``), reduced outside the
    timed region as a technique worker does (``Technique.score_candidates``)."""
    cache: dict = {}

    def fn(t: str, q: int):
        if (t, q) not in cache:
            cache[(t, q)] = Candidates.from_vector(score(t, q), m)
        return cache[(t, q)]

    return fn


def methods(n: int):
    return {
        "SIC default F80, whole (1 tech.)": lambda: SIC(TECH[0], n, candidates=0),
        "SIC default F80, kept 200 (1 tech.)": lambda: SIC(TECH[0], n, candidates=200),
        "SIC default F80, kept 1000 (1 tech.)": lambda: SIC(TECH[0], n, candidates=1000),
        "MuSIC default F80, whole (4 tech.)": lambda: MuSIC(TECH, n, candidates=0),
        "MuSIC default F80, kept 200 (4 tech.)": lambda: MuSIC(TECH, n, candidates=200),
        "MuSIC default F80, kept 1000 (4 tech.)": lambda: MuSIC(TECH, n, candidates=1000),
        "A-MuSIC default, kept 200 (4 tech.)": lambda: AMuSIC(TECH, n, candidates=200),
        "MuSIC K200 F25 W1 (4 tech.)": lambda: MuSIC(TECH, n, k=200, f=25, w=1),
        "MuSIC K200 F25 W3 (4 tech.)": lambda: MuSIC(TECH, n, k=200, f=25, w=3),
        "A-MuSIC tuned, steady (4 tech.)": lambda: AMuSIC(TECH, n, k=200, f=25, w=1, e=0.5, error="current"),
        "SIC K200 F25 W1 (1 tech.)": lambda: SIC(TECH[0], n, k=200, f=25, w=1),
        "SIC K200 F25 W1, kept 200 (1 tech.)": lambda: SIC(TECH[0], n, k=200, f=25, w=1, candidates=200),
        "MuSIC F=0: intake only (4 tech.)": lambda: MuSIC(TECH, n, k=200, f=0, w=1),
        "SeqSLAM ds10 (1 tech.)": lambda: SeqSLAM(TECH[0], n),
        "MPF 20 frames (4 tech.)": lambda: MPF(TECH, n),
    }


def time_method(make, score, frames: int, repeats: int) -> dict:
    meds, means = [], []
    for _ in range(repeats):
        r = replay(make(), score, frames)
        ms = r.step_ms[WARMUP:]
        meds.append(float(np.median(ms)))
        means.append(float(np.mean(ms)))
    return {"median_ms": float(np.median(meds)), "mean_ms": float(np.median(means)),
            "runs_medians_ms": meds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--kinds", nargs="+", default=["route", "random"])
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "sequence_overhead.json")
    args = ap.parse_args()
    # compile the numba kernels before timing anything
    replay(MuSIC(TECH, 300, k=200, f=25, w=1), vectors("route", 300, 30, 0), 30)
    replay(MuSIC(TECH, 3000, candidates=200), kept(vectors("route", 3000, 30, 0), 200), 30)

    res = {"machine": {"platform": platform.platform(), "python": platform.python_version(),
                       "cpus": os.cpu_count()},
           "frames": args.frames, "warmup": WARMUP, "repeats": args.repeats, "results": {}}
    for kind in args.kinds:
        table: dict = {}
        for n in args.sizes:
            score = vectors(kind, n, args.frames, seed=n)
            kept_score = {m: kept(score, m) for m in KEPT}
            for name, make in methods(n).items():
                fn = kept_score[int(name.split("kept ")[1].split()[0])] if "kept" in name else score
                table.setdefault(name, {})[n] = time_method(make, fn, args.frames, args.repeats)
                print(f"[{kind}] N={n:>6} {name:34s} {table[name][n]['median_ms']:9.4f} ms", flush=True)
        res["results"][kind] = table
        print(f"\n{kind} vectors: median ms per frame (ratio to N={args.sizes[0]})")
        print(f"{'method':34s} " + " ".join(f"{'N=' + str(n):>20s}" for n in args.sizes))
        for name, row in table.items():
            base = row[args.sizes[0]]["median_ms"]
            cells = " ".join(f"{row[n]['median_ms']:10.4f} ({row[n]['median_ms'] / base:5.1f}x)"
                             for n in args.sizes)
            print(f"{name:34s} {cells}")
        print()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(with_cpu(res), indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
