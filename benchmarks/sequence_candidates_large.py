"""SIC on a 100 000-place map: whole vectors against candidate sets, exact tags against the index.

The map is ``map_scale.py``'s: the 2 000 Nordland summer frames and augmented copies of them up to
N places (each copy a whole traversal, so the copies are parallel routes: the hardest distractors
a sequence method can meet). Queries: the real winter frames 1000..1999, in order; a match is
right when it shows the query's summer frame within 1 place, or a copy of one.

The technique is ``droso_tags`` (the only one here whose map builds at this size in minutes).
Rows, all SIC with the defaults (K = 200, F = 80, W = 1):

- ``whole``: the exact tags' whole (N,) vectors (what SIC read before candidate sets);
- ``kept M``: the same vectors reduced to their M best places (exact reduction); at the default M
  (``sic.DEFAULT_CANDIDATES``, also the whole vectors' clip) it is the same method as ``whole``;
- ``index kept M``: the HNSW index's M best (``DrosoTags.match_candidates``: mean and std estimated
  on 1 024 places), what a server with the index hands a session; no step reads all N values;
- ``index 1000, kept 200``: the index asked for 1000, the session keeping the best 200 of them.

Per row: R@1, the fraction of frames whose match equals the whole-vector row's (``same``) and whose
match shows the same summer frame, a copy counting as its place (``place``), SIC's step time per
frame (median after 40 frames; the reduction to candidates is the technique's work and is timed
apart, per query), and the bytes of one technique's SIC state. Single-frame R@1 beside them.

    nice -n 10 python benchmarks/sequence_candidates_large.py [--n 100000]

Writes benchmarks/results/sequence_candidates_large.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from map_scale import DATA, QUERIES, build, build_references, correct, frame_of, say  # noqa: E402

from service.vpr.candidates import Candidates  # noqa: E402
from service.vpr.datasets import load_traversal  # noqa: E402
from service.vpr.images import to_gray  # noqa: E402
from service.vpr.sequence import SIC, replay  # noqa: E402
from service.vpr.sequence.sic import DEFAULT_CANDIDATES  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

#: The default M (the whole vectors' clip too, so ``kept M`` is the same method as ``whole``), then larger sets.
KEPT = (DEFAULT_CANDIDATES, 200, 1000)
WARMUP = 40


def same_place(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of frames whose two matches show the same summer frame (a place or a copy of it)."""
    return float(np.mean(frame_of(a) == frame_of(b)))


def state_bytes(method) -> int:
    return int(sum(v.nbytes for v in method.state_dict().values() if isinstance(v, np.ndarray)))


def run(method, frames) -> dict:
    rep = replay(method, lambda _t, q: frames[q], len(frames))
    return {"matches": rep.matches, "step_ms": float(np.median(rep.step_ms[WARMUP:])),
            "state_bytes": state_bytes(method)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "sequence_candidates_large.json")
    ap.add_argument("--clips", default="",
                    help="comma-separated SIC clips (sic.CLIPS): the whole and kept rows for each, no index rows")
    args = ap.parse_args()
    torch.set_num_threads(1)
    _, summer = load_traversal(DATA / "nordland" / "summer")
    _, winter = load_traversal(DATA / "nordland" / "winter")
    summer = [to_gray(im) for im in summer]
    queries = [to_gray(im) for im in winter[QUERIES]]
    n = args.n
    res: dict = {"n_places": n, "queries": "nordland winter 1000..1999", "load_avg_1m_start": os.getloadavg()[0],
                 "sic": "K=200 F=80 W=1 (defaults)", "rows": {}}
    t0 = time.perf_counter()
    refs = build_references(summer, n)
    say(f"{n} references in {time.perf_counter() - t0:.0f} s")
    tech, seconds, _ = build("droso_tags", refs, search="exact")
    del refs
    say(f"droso_tags exact built in {seconds:.0f} s")
    enc = tech.encode_batch(queries)
    sim = np.concatenate([tech.match_batch(enc[i:i + 100]) for i in range(0, len(enc), 100)])
    res["single_frame_recall_at_1"] = float(correct(sim.argmax(axis=1)).mean())
    if args.clips:
        return by_clip(args, res, n, sim)

    whole = run(SIC("droso_tags", n, candidates=0), list(sim))
    res["rows"]["whole"] = {"recall_at_1": float(correct(whole["matches"]).mean()), "same_match_as_whole": 1.0,
                            "same_place_as_whole": 1.0,
                            "step_ms": whole["step_ms"], "state_bytes": whole["state_bytes"]}
    say(f"whole: {res['rows']['whole']}")
    for m in KEPT:
        t = time.perf_counter()
        frames = [Candidates.from_vector(v, m) for v in sim]
        reduce_ms = (time.perf_counter() - t) * 1e3 / len(sim)
        r = run(SIC("droso_tags", n, candidates=m), frames)
        res["rows"][f"kept {m}"] = {"recall_at_1": float(correct(r["matches"]).mean()),
                                    "same_match_as_whole": float(np.mean(r["matches"] == whole["matches"])),
                                    "same_place_as_whole": same_place(r["matches"], whole["matches"]),
                                    "step_ms": r["step_ms"], "state_bytes": r["state_bytes"],
                                    "reduce_ms_per_query": reduce_ms}
        say(f"kept {m}: {res['rows'][f'kept {m}']}")
    del sim

    import faiss

    faiss.omp_set_num_threads(1)
    t = time.perf_counter()
    indexed = type(tech).from_state({**tech.params(), "search": "hnsw"}, tech.arrays(), n)
    res["index_build_seconds"] = time.perf_counter() - t
    say(f"index built in {res['index_build_seconds']:.0f} s")
    exact_mu = []
    for m in KEPT:
        frames, ms = [], []
        for q in enc:
            t = time.perf_counter()
            frames.append(indexed.match_candidates(q, m))
            ms.append((time.perf_counter() - t) * 1e3)
        if not exact_mu:
            for q in enc[:50]:
                v = tech.match(q)
                exact_mu.append((float(v.mean()), float(v.std())))
        r = run(SIC("droso_tags", n, candidates=m), frames)
        res["rows"][f"index kept {m}"] = {
            "recall_at_1": float(correct(r["matches"]).mean()),
            "same_match_as_whole": float(np.mean(r["matches"] == whole["matches"])),
            "same_place_as_whole": same_place(r["matches"], whole["matches"]),
            "step_ms": r["step_ms"], "state_bytes": r["state_bytes"],
            "match_candidates_ms_per_query": float(np.median(ms)),
            "mean_rel_error": float(np.median([abs(f.mean - e[0]) / e[1] for f, e in zip(frames, exact_mu)])),
            "std_rel_error": float(np.median([abs(f.std - e[1]) / e[1] for f, e in zip(frames, exact_mu)])),
        }
        say(f"index kept {m}: {res['rows'][f'index kept {m}']}")
    # the index asked for 1000 places, the session keeping the best 200 of them
    frames = [indexed.match_candidates(q, 1000) for q in enc]
    r = run(SIC("droso_tags", n, candidates=200), frames)
    res["rows"]["index 1000, kept 200"] = {
        "recall_at_1": float(correct(r["matches"]).mean()),
        "same_match_as_whole": float(np.mean(r["matches"] == whole["matches"])),
        "same_place_as_whole": same_place(r["matches"], whole["matches"]),
        "step_ms": r["step_ms"], "state_bytes": r["state_bytes"]}
    say(f"index 1000, kept 200: {res['rows']['index 1000, kept 200']}")
    res["load_avg_1m_end"] = os.getloadavg()[0]

    print(f"\nSIC(droso_tags) on {n} places, winter 1000..1999 (single-frame R@1 "
          f"{res['single_frame_recall_at_1']:.3f})")
    print(f"{'row':22s} {'R@1':>6s} {'same':>6s} {'place':>6s} {'step ms':>8s} {'state KB':>9s} {'technique ms':>13s}")
    for name, row in res["rows"].items():
        tech_ms = row.get("match_candidates_ms_per_query", row.get("reduce_ms_per_query"))
        print(f"{name:22s} {row['recall_at_1']:6.3f} {row['same_match_as_whole']:6.3f} "
              f"{row['same_place_as_whole']:6.3f} {row['step_ms']:8.3f} "
              f"{row['state_bytes'] / 1024:9.0f} {'' if tech_ms is None else f'{tech_ms:13.3f}'}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(with_cpu(res), indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


def by_clip(args, res: dict, n: int, sim: np.ndarray) -> int:
    """Whole vectors against candidate sets of 200 for each clip (one SIC at every size)."""
    res["sic"] = "K=200 W=1, F and the rest as in code; clip per row"
    for clip in args.clips.split(","):
        whole = run(SIC("droso_tags", n, candidates=0, clip=clip), list(sim))
        kept = run(SIC("droso_tags", n, candidates=200, clip=clip), [Candidates.from_vector(v, 200) for v in sim])
        for name, r in ((f"{clip} whole", whole), (f"{clip} kept 200", kept)):
            res["rows"][name] = {"recall_at_1": float(correct(r["matches"]).mean()),
                                 "same_match_as_whole": float(np.mean(r["matches"] == whole["matches"])),
                                 "same_place_as_whole": same_place(r["matches"], whole["matches"]),
                                 "step_ms": r["step_ms"], "state_bytes": r["state_bytes"]}
            say(f"{name}: {res['rows'][name]}")
    res["load_avg_1m_end"] = os.getloadavg()[0]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(with_cpu(res), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
