"""Maps of 1 000, 10 000 and 100 000 places: memory, match time per query, build time, sequence overhead.

    nice -n 10 python benchmarks/map_scale.py [--sizes 1000 10000 100000] [--hog-max 10000] [--no-dtype]
    nice -n 10 python benchmarks/map_scale.py --sizes 100000 --tags-load-only \
        --out benchmarks/results/map_scale_load.json

Large maps from the real frames: the 2 000 Nordland summer frames (64x32) are places 0..1999 of the
map, the validation block first (map place i < 1000 is summer frame 1000 + i, map places 1000..1999
are frames 0..999); map place i >= 2000 is an augmented copy of the frame of map place ``i % 2000``
(copy ``i // 2000``), drawn from a generator seeded by i: a horizontal flip with probability 1/2, a
random crop keeping 80..95% of each side resized back to 64x32, a brightness gain in [0.8, 1.2] and
Gaussian noise (sigma 6 grey levels). Frames are grayscale (every technique here reads grayscale).
Queries are the real winter frames 1000..1999; a query of frame p counts as correct when its match
is summer frame p - 1, p or p + 1 or a copy of one (the copies are a map's hardest distractors:
other views of neighbouring places).

Per technique and N: ``resident_bytes`` (the technique's own count) and the process's resident-set
growth while it is built; match time per query (median over queries, one thread, the encoding
excluded and given separately); build time. Techniques: ``droso_tags`` with exact search and with
faiss's HNSW index (built from the exact map's codes, as a map load does; its recall against the
exact search is measured), SAD (float32 and float16 references), HOG up to ``--hog-max`` places
(beyond, its memory is computed, 35 721 values per place, and its match time extrapolated linearly,
both said so), and RegionDrosoNet, whose output layer is computed (82 x 192 x N int8) and whose
match time is measured with random int8 weights of that shape (training a 100 000-place map is not
run here; the match cost does not depend on the weights' values).

Sequence overhead: SIC stepping over the tags' real similarity vectors of 120 consecutive winter
frames, median ms per frame after 40 frames of warm-up: K = 200, F = 25, W = 1 and the default
(F = 80) with whole vectors, and the default as a session runs it (above 20 000 places, candidate
sets of 200 places, handed over already reduced).

Also ``reference_dtype``: HOG and SAD R@1 / AUC on the validation block (places 1000..1999, winter
against summer, tolerance 1) with float32 and float16 references.

Writes benchmarks/results/map_scale.json.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from service.vpr.datasets import load_traversal  # noqa: E402
from service.vpr.images import to_gray  # noqa: E402
from service.vpr.metrics import GroundTruth, evaluate_similarity  # noqa: E402
from service.vpr.candidates import Candidates  # noqa: E402
from service.vpr.search import hamming  # noqa: E402
from service.vpr.sequence import SIC, replay  # noqa: E402
from service.vpr.techniques import make_technique  # noqa: E402
from service.vpr.techniques import droso, droso_tags, sad  # noqa: E402, F401  (loaded up front)
from service.vpr.techniques.hog import DESCRIPTOR_SIZE  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
QUERIES = slice(1000, 2000)
N_TIMED = 40  # queries timed one by one


def say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def rss() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def augment(frame: np.ndarray, i: int) -> np.ndarray:
    """Copy ``i // 2000`` of a summer frame (module docstring)."""
    rng = np.random.default_rng(i)
    h, w = frame.shape
    im = frame[:, ::-1] if rng.random() < 0.5 else frame
    ch, cw = int(round(h * rng.uniform(0.8, 0.95))), int(round(w * rng.uniform(0.8, 0.95)))
    y0, x0 = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
    im = cv2.resize(np.ascontiguousarray(im[y0:y0 + ch, x0:x0 + cw]), (w, h), interpolation=cv2.INTER_LINEAR)
    im = im.astype(np.float32) * rng.uniform(0.8, 1.2) + rng.normal(0, 6, im.shape)
    return np.clip(im, 0, 255).astype(np.uint8)


def frame_of(place: np.ndarray) -> np.ndarray:
    """The summer frame map place ``place`` shows (itself or a copy of it)."""
    return (np.asarray(place) % 2000 + 1000) % 2000


def build_references(summer: list[np.ndarray], n: int) -> list[np.ndarray]:
    frames = frame_of(np.arange(n))
    return [summer[f] if i < 2000 else augment(summer[f], i) for i, f in enumerate(frames)]


def correct(matches: np.ndarray) -> np.ndarray:
    """Query j is winter frame 1000 + j; a match is right when it shows a summer frame within 1."""
    frame = np.arange(QUERIES.start, QUERIES.stop)[: len(matches)]
    return np.abs(frame_of(matches) - frame) <= 1


def time_match(tech, encoded: np.ndarray) -> float:
    tech.match(encoded[0])  # warm-up
    times = []
    for q in encoded[:N_TIMED]:
        t = time.perf_counter()
        tech.match(q)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def time_encode(tech, images) -> float:
    tech.encode(images[0])
    times = []
    for im in images[:N_TIMED // 2]:
        t = time.perf_counter()
        tech.encode(im)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def build(name: str, refs, **params):
    gc.collect()
    before = rss()
    t0 = time.perf_counter()
    tech = make_technique(name, **params).fit(refs)
    seconds = time.perf_counter() - t0
    gc.collect()
    return tech, seconds, rss() - before


def batched_r1(tech, encoded: np.ndarray) -> float:
    """R@1 (copies counted as their place) of every validation query, scored in blocks."""
    matches = [tech.match_batch(encoded[i:i + 100]).argmax(axis=1) for i in range(0, len(encoded), 100)]
    return float(correct(np.concatenate(matches)).mean())


def sequence_overhead(sim: np.ndarray) -> dict:
    """SIC's step per frame (median after 40 frames) on these real vectors: the thesis's K200 F25 W1
    and the default (F80) keeping whole vectors, and the default as a session runs it on this map
    (candidate sets above 20 000 places; the reduction is the technique's and is not timed)."""
    n = sim.shape[1]
    out = {}
    for label, make in (("k200_f25_whole", lambda: SIC("t", n, k=200, f=25, w=1, candidates=0)),
                        ("default_whole", lambda: SIC("t", n, candidates=0)),
                        ("default", lambda: SIC("t", n))):
        method = make()
        frames = list(sim) if not method.candidates else [Candidates.from_vector(v, method.candidates) for v in sim]
        rep = replay(method, lambda _t, q, frames=frames: frames[q], sim.shape[0])
        out[label] = float(np.median(rep.step_ms[40:]))
    out["default_candidates"] = SIC("t", n).candidates
    return out


def tags_rows(refs, winter_q, n: int) -> dict:
    out = {}
    tech, seconds, grown = build("droso_tags", refs, search="exact")
    enc = tech.encode_batch(winter_q)
    row = {"build_seconds": seconds, "resident_bytes": tech.resident_bytes(), "rss_growth_bytes": grown,
           "bytes_per_place": tech.arrays()["codes"].shape[1], "encode_ms": time_encode(tech, winter_q),
           "match_ms": time_match(tech, enc), "recall_at_1_copies": batched_r1(tech, enc)}
    sim = tech.match_batch(enc[:120])
    row["sic_ms_per_frame"] = sequence_overhead(sim)
    out["droso_tags_exact"] = row
    say(f"N={n} droso_tags exact: {row}")

    # the index, built from the exact map's codes (as loading a saved map builds it)
    import faiss

    faiss.omp_set_num_threads(1)
    params = {**tech.params(), "search": "hnsw"}
    gc.collect()
    before = rss()
    t0 = time.perf_counter()
    indexed = type(tech).from_state(params, tech.arrays(), n)
    seconds = time.perf_counter() - t0
    gc.collect()
    grown = rss() - before
    exact_d = hamming(enc[:200], tech.arrays()["codes"])
    kth = np.sort(exact_d, axis=1)[:, :10]
    dist, idx = indexed._search.search(enc[:200], 10)
    row = {"build_seconds": seconds, "resident_bytes": indexed.resident_bytes(), "rss_growth_bytes": grown,
           "match_ms": time_match(indexed, enc),
           "search_top10_ms": _time_search(indexed, enc),
           "recall_at_1_vs_exact": float(np.mean(dist[:, 0] == kth[:, 0])),
           "recall_at_10_vs_exact": float(np.mean(dist <= kth[:, 9:10])),
           "recall_at_1_copies": batched_r1(indexed, enc),
           "hnsw_m": indexed.hnsw_m, "ef_search": indexed.ef_search}
    out["droso_tags_hnsw"] = row
    say(f"N={n} droso_tags hnsw: {row}")
    del indexed, tech
    return out


def _time_search(tech, enc: np.ndarray) -> float:
    tech.search(enc[:1], 10)
    times = []
    for q in enc[:N_TIMED]:
        t = time.perf_counter()
        tech.search(q[None], 10)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def descriptor_rows(name: str, refs, winter_q, n: int, keep: bool = False, **params):
    tech, seconds, grown = build(name, refs, **params)
    enc = tech.encode_batch(winter_q[:N_TIMED])
    row = {"build_seconds": seconds, "resident_bytes": tech.resident_bytes(), "rss_growth_bytes": grown,
           "match_ms": time_match(tech, enc), "encode_ms": time_encode(tech, winter_q)}
    say(f"N={n} {name} {params}: {row}")
    return (row, tech) if keep else row


def region_drosonet_row(winter_q, n: int) -> dict:
    tech = make_technique("region_drosonet")
    rng = np.random.default_rng(0)
    t, h = tech.ensemble.n_nets, tech.ensemble.hidden
    gc.collect()
    before = rss()
    tech.ensemble.wq = rng.integers(-127, 128, (t, h, n), dtype=np.int8)
    tech.ensemble.scale = np.full(t, 0.01, np.float32)
    tech._n_places = n
    enc = tech.encode_batch(winter_q[:N_TIMED])
    row = {"output_layer_bytes": t * h * n, "resident_bytes": tech.nbytes(), "rss_growth_bytes": rss() - before,
           "match_ms": time_match(tech, enc), "weights": "random int8 of the trained shape (not trained)"}
    say(f"N={n} region_drosonet: {row}")
    return row


def reference_dtype(summer, winter) -> dict:
    refs, queries = summer[QUERIES], winter[QUERIES]
    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    out = {}
    for name in ("hog", "sad"):
        for dtype in ("float32", "float16"):
            tech = make_technique(name, dtype=dtype).fit(refs)
            m = evaluate_similarity(tech.score_batch(queries), gt)
            out[f"{name}_{dtype}"] = {"recall_at_1": m["recall_at_1"], "auc": m.get("auc"),
                                      "auc_vprbench": m.get("auc_vprbench"), "model_bytes": tech.nbytes()}
            say(f"reference dtype {name} {dtype}: {out[f'{name}_{dtype}']}")
    return out


def tags_load_row(refs, n: int) -> dict:
    """Build an indexed tags map, save it, load it back: the load reads the stored index."""
    import tempfile

    import faiss

    from service.vpr.artifacts import load_technique, save_technique

    faiss.omp_set_num_threads(1)
    t0 = time.perf_counter()
    tech = make_technique("droso_tags", search="hnsw").fit(refs)
    build = time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="vprloc-tags-") as tmp:
        t0 = time.perf_counter()
        manifest = save_technique(tech, Path(tmp) / "tags")
        save = time.perf_counter() - t0
        del tech
        gc.collect()
        before = rss()
        t0 = time.perf_counter()
        loaded = load_technique(Path(tmp) / "tags")
        load = time.perf_counter() - t0
        gc.collect()
        row = {"build_seconds": build, "save_seconds": save, "load_seconds": load, "file_bytes": manifest["bytes"],
               "resident_bytes": loaded.resident_bytes(), "rss_growth_on_load_bytes": rss() - before}
    say(f"N={n} droso_tags hnsw save/load: {row}")
    return row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--hog-max", type=int, default=10000)
    ap.add_argument("--out", type=Path, default=RESULTS / "map_scale.json")
    ap.add_argument("--no-dtype", action="store_true", help="skip the float32/float16 accuracy comparison")
    ap.add_argument("--tags-load-only", action="store_true",
                    help="only build, save and load an indexed droso_tags map per size (load time)")
    args = ap.parse_args()
    if not (DATA / "nordland").is_dir():
        print(f"skipped: {DATA / 'nordland'} not found", file=sys.stderr)
        return 0
    torch.set_num_threads(1)
    os.environ["VPRLOC_THREADS"] = "1"
    _, summer = load_traversal(DATA / "nordland" / "summer")
    _, winter = load_traversal(DATA / "nordland" / "winter")
    summer, winter = [to_gray(im) for im in summer], [to_gray(im) for im in winter]
    doc = {"load_avg_1m_start": os.getloadavg()[0], "threads": 1, "queries": "nordland winter 1000..1999",
           "reference_dtype": None if args.no_dtype or args.tags_load_only else reference_dtype(summer, winter),
           "sizes": {}}
    winter_q = winter[QUERIES]
    if args.tags_load_only:
        doc = {"load_avg_1m_start": os.getloadavg()[0], "threads": 1,
               "tags_hnsw_save_load": {str(n): tags_load_row(build_references(summer, n), n) for n in args.sizes}}
        args.out.write_text(json.dumps(with_cpu(doc), indent=1))
        return 0
    for n in args.sizes:
        t0 = time.perf_counter()
        refs = build_references(summer, n)
        rows = {"augment_seconds": time.perf_counter() - t0}
        rows.update(tags_rows(refs, winter_q, n))
        for dtype in ("float32", "float16"):
            rows[f"sad_{dtype}"] = descriptor_rows("sad", refs, winter_q, n, dtype=dtype)
        for dtype in ("float32", "float16"):
            if n <= args.hog_max and dtype == "float32":
                rows["hog_float32"], hog = descriptor_rows("hog", refs, winter_q, n, keep=True)
            elif n <= args.hog_max:  # the same descriptors, stored in float16 (no second encoding)
                half = type(hog).from_state({**hog.params(), "dtype": "float16"},
                                            {"descriptors": hog.arrays()["descriptors"].astype(np.float16)}, n)
                del hog
                enc = half.encode_batch(winter_q[:N_TIMED])
                rows["hog_float16"] = {"resident_bytes": half.resident_bytes(), "match_ms": time_match(half, enc),
                                       "build_seconds": rows["hog_float32"]["build_seconds"]}
                say(f"N={n} hog float16: {rows['hog_float16']}")
                del half
            else:
                base = doc["sizes"].get(str(args.hog_max), {}).get(f"hog_{dtype}")
                rows[f"hog_{dtype}"] = {
                    "resident_bytes": n * DESCRIPTOR_SIZE * np.dtype(dtype).itemsize,
                    "match_ms": base["match_ms"] * n / args.hog_max if base else None,
                    "note": "not built: memory computed" + (f", match time extrapolated linearly from "
                                                             f"N={args.hog_max}" if base else "")}
        rows["region_drosonet"] = region_drosonet_row(winter_q, n)
        rows["load_avg_1m"] = os.getloadavg()[0]
        doc["sizes"][str(n)] = rows
        del refs
        gc.collect()
        args.out.parent.mkdir(exist_ok=True)
        args.out.write_text(json.dumps(with_cpu(doc), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
