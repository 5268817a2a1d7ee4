"""RegionDrosoNet's vote in the serving hot path: the reciprocal-rank vote (the default, K = 50) against
the tempered softmax (the previous default, T = 0.5, K = 20) on the same nets, one query at a time
(one thread), in the same run, interleaved round by round.

Rows (every one from a decoded 640x480 grayscale frame to the (N,) similarity, ``Technique.score``):

- ``softmax T=0.5 K=20``: the fused softmax kernel (``_kernels.region_votes``);
- ``reciprocal K=50, NumPy``: the rank vote as it was served before this benchmark, float logits from
  the single-frame kernels, back to int16, then ``votes.rank_vote`` in NumPy (rebuilt here);
- ``reciprocal K=50, fused``: the served path now (``_kernels.region_votes`` with the rank rule);
- ``borda K=20, fused``.

Also the batch path (``score_batch`` of 64 queries, one thread) for the softmax and the reciprocal vote.
Weights come from a short training run (speed does not depend on what was learned).

    nice -n 10 python benchmarks/vote_speed.py [--places 1000] [--rounds 15] [--per-round 20]

Prints a table and writes benchmarks/results/vote_speed.json: medians of wall and thread-CPU ms per
query, and every row's ratio to the softmax row of the same run (the machine is shared).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cpu_record import cpu_line, with_cpu  # noqa: E402
from drosonet_speed import frames  # noqa: E402

from service.vpr import votes  # noqa: E402
from service.vpr.techniques import make_technique  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
ROWS = {
    "softmax T=0.5 K=20": {"vote": "softmax", "top_k": 20, "vote_temperature": 0.5},
    "reciprocal K=50, NumPy": {"vote": "reciprocal", "top_k": 50, "vote_offset": 5.0, "numpy": True},
    "reciprocal K=50, fused": {"vote": "reciprocal", "top_k": 50, "vote_offset": 5.0},
    "borda K=20, fused": {"vote": "borda", "top_k": 20},
}


def configure(tech, row: dict) -> None:
    tech.vote, tech.top_k = row["vote"], row["top_k"]
    tech.vote_temperature = row.get("vote_temperature", 1.0)
    tech.vote_offset = row.get("vote_offset", 0.0)


def numpy_rank_score(tech, image) -> np.ndarray:
    """The rank vote as served before the fused kernel: float logits of the single-frame kernels,
    rounded back to the exact int16 ``Wq O``, then ``votes.rank_vote`` in NumPy."""
    enc = tech.encode(image)
    e = tech.ensemble
    ints = np.rint(e.logits(enc) / e.scale[:, None]).astype(np.int16)
    return votes.rank_vote(ints, tech.vote, tech.top_k, tech.vote_offset).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--places", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--per-round", type=int, default=20)
    ap.add_argument("--out", default=str(RESULTS / "vote_speed.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    os.environ["VPRLOC_THREADS"] = "1"
    refs = frames(args.places, seed=0)
    queries = frames(64, seed=1)
    load0 = os.getloadavg()
    tech = make_technique("region_drosonet", seed=0, epochs=2).fit(refs)
    # the same function on every path: the NumPy rank vote equals the fused one
    configure(tech, ROWS["reciprocal K=50, fused"])
    assert np.array_equal(numpy_rank_score(tech, queries[0]), tech.score(queries[0]))
    calls = {label: (lambda q, r=row: numpy_rank_score(tech, q)) if row.get("numpy") else (lambda q: tech.score(q))
             for label, row in ROWS.items()}
    wall: dict[str, list[float]] = {k: [] for k in ROWS}
    cpu: dict[str, list[float]] = {k: [] for k in ROWS}
    for label, row in ROWS.items():  # warm-up (compilation)
        configure(tech, row)
        calls[label](queries[0])
    for r in range(args.rounds):
        for label, row in ROWS.items():
            configure(tech, row)
            for i in range(args.per_round):
                q = queries[(r * args.per_round + i) % len(queries)]
                c0, t0 = time.thread_time(), time.perf_counter()
                calls[label](q)
                wall[label].append((time.perf_counter() - t0) * 1e3)
                cpu[label].append((time.thread_time() - c0) * 1e3)
    batch: dict[str, dict] = {}
    for label in ("softmax T=0.5 K=20", "reciprocal K=50, fused"):
        configure(tech, ROWS[label])
        tech.score_batch(queries[:4])
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            tech.score_batch(queries)
            times.append(time.perf_counter() - t0)
        batch[label] = {"ms_per_query": round(float(np.median(times)) * 1e3 / len(queries), 3)}
    base_w, base_c = float(np.median(wall["softmax T=0.5 K=20"])), float(np.median(cpu["softmax T=0.5 K=20"]))
    rows = {}
    for label in ROWS:
        w, c = float(np.median(wall[label])), float(np.median(cpu[label]))
        rows[label] = {"wall_ms": round(w, 3), "cpu_ms": round(c, 3), "wall_vs_softmax": round(w / base_w, 3),
                       "cpu_vs_softmax": round(c / base_c, 3), "samples": len(wall[label])}
    doc = {"command": "nice -n 10 python benchmarks/vote_speed.py " + " ".join(sys.argv[1:]),
           "places": args.places, "nets": int(tech.ensemble.n_nets), "threads": 1,
           "frames": "640x480 grayscale, decoded", "rounds": args.rounds, "per_round": args.per_round,
           "single_query": rows, "batch_64_one_thread": batch,
           "load_avg_before": [round(v, 2) for v in load0], "load_avg": [round(v, 2) for v in os.getloadavg()]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(with_cpu(doc), indent=1))
    print(cpu_line())
    print(f"N = {args.places}, {tech.ensemble.n_nets} nets, one thread, medians of {len(wall['softmax T=0.5 K=20'])} "
          f"interleaved queries; load {doc['load_avg_before']} -> {doc['load_avg']}")
    print(f"{'vote':26s} {'wall ms':>8s} {'cpu ms':>8s} {'wall/softmax':>13s} {'cpu/softmax':>12s}")
    for label, r in rows.items():
        print(f"{label:26s} {r['wall_ms']:8.3f} {r['cpu_ms']:8.3f} {r['wall_vs_softmax']:13.3f} "
              f"{r['cpu_vs_softmax']:12.3f}")
    for label, b in batch.items():
        print(f"batch of 64, {label}: {b['ms_per_query']:.3f} ms/query")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
