"""The frame pipeline, decode included: exact (full) decode against the reduced libjpeg decode each
technique's declared input allows, for speed and for accuracy.

    nice -n 10 python benchmarks/frame_pipeline.py [--places 1000] [--repeats 400] [--no-accuracy]

Speed: a 640x480 q90 JPEG (a noisy synthetic street, and the corridor's photographs upscaled) to
RegionDrosoNet's voted match over N places, one thread (torch, OpenCV and numba at one thread), a
different frame each call;
"exact" is the full colour decode + grayscale the server did for every frame, "reduced" is what
``decode_frame`` now does for RegionDrosoNet (its 256x128 working size allows libjpeg's 1/2 scale).
Medians of wall and thread-CPU time; the decode share and the ratio come from the same run.

Accuracy: each technique fitted and scored twice, on exact and on reduced decodes, side by side:
Nordland's validation block (places 1000..1999, summer reference, winter query, tolerance 1)
re-encoded as 640x480 q90 JPEGs (the stored frames are 64x32 PNGs, to which no reduced decode
applies), and the corridor's 160x120 JPEG photographs (VPR-Bench's ground truth). HOG and CoHOG
declare ``exact`` (VPR-Bench parity) and a 512x512 working size, so no reduction applies to them at
these sizes anyway: their rows check that the arrays are identical.

Prints tables and writes benchmarks/results/frame_pipeline.json. Reads ../shared/data in place.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from service.serving.frames import FrameInput, decode_frame
from service.vpr.datasets import list_images, synthetic_route
from service.vpr.evaluation import fit_and_score
from service.vpr.images import ImageInput, declared_size, decode_image, reduction, to_gray
from service.vpr.metrics import GroundTruth, evaluate_similarity
from service.vpr.techniques import make_technique
from cpu_record import with_cpu  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
LIMIT = 4096 * 4096


def say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def timed(fn, repeats: int) -> dict:
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.thread_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return {"wall_ms": float(np.median(wall) * 1e3), "cpu_ms": float(np.median(cpu) * 1e3)}


def jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def exact_decode(data: bytes) -> np.ndarray:
    """What every frame cost before: the full colour decode, then grayscale."""
    return to_gray(decode_image(data, max_pixels=LIMIT))


def speed_frames() -> dict[str, list[bytes]]:
    """640x480 q90 JPEG frames: a synthetic street (sensor noise: a large, costly-to-entropy-decode
    file) and, where the data is present, the corridor's photographs upscaled to 640x480 (smooth, a
    small file, closer to a clean camera frame)."""
    _, queries = synthetic_route(32, seed=3, size=(640, 480))
    kinds = {"synthetic street": [jpeg(q) for q in queries]}
    if (DATA / "corridor").is_dir():
        files = list_images(DATA / "corridor" / "query")[:32]
        kinds["corridor photo upscaled"] = [
            jpeg(cv2.resize(cv2.imread(str(f)), (640, 480), interpolation=cv2.INTER_CUBIC)) for f in files]
    return kinds


def speed(places: int, repeats: int) -> dict:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    import numba

    numba.set_num_threads(1)
    say(f"fitting region_drosonet on {places} places (short schedule: speed does not depend on the weights)")
    rng = np.random.default_rng(0)
    refs = [cv2.resize(rng.integers(0, 256, (12, 16), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC)
            for _ in range(places)]
    tech = make_technique("region_drosonet", epochs=2, lr=1e-2).fit(refs)
    need = tech.input_spec()
    assert reduction("JPEG", 640, 480, need) == 2
    out = {"places": places, "repeats": repeats, "frames": {}}
    for kind, frames in speed_frames().items():
        say(f"timing {kind} frames")
        out["frames"][kind] = time_frames(tech, frames, repeats)
    return out


def time_frames(tech, frames: list[bytes], repeats: int) -> dict:
    need = tech.input_spec()
    decoded_exact = [exact_decode(f) for f in frames]
    decoded_reduced = [decode_frame(FrameInput(0, encoded=f), 8 << 20, LIMIT, need) for f in frames]
    cyc = iter(range(10**9))
    nxt = lambda: next(cyc) % len(frames)  # noqa: E731
    reduced = lambda: decode_frame(FrameInput(0, encoded=frames[nxt()]), 8 << 20, LIMIT, need)  # noqa: E731
    rows = {
        "header check (declared_size)": timed(lambda: declared_size(frames[nxt()]), repeats),
        "decode exact (colour + gray)": timed(lambda: exact_decode(frames[nxt()]), repeats),
        "decode reduced (1/2 gray, decode_frame)": timed(reduced, repeats),
        "decode 1/8 gray (cv2 alone, for reference)": timed(
            lambda: cv2.imdecode(np.frombuffer(frames[nxt()], np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8), repeats),
        "score on exact decode (640x480)": timed(lambda: tech.score(decoded_exact[nxt()]), repeats),
        "score on reduced decode (320x240)": timed(lambda: tech.score(decoded_reduced[nxt()]), repeats),
        "frame -> match, exact": timed(lambda: tech.score(exact_decode(frames[nxt()])), repeats),
        "frame -> match, reduced": timed(lambda: tech.score(reduced()), repeats),
    }
    ex, re_ = rows["frame -> match, exact"], rows["frame -> match, reduced"]
    return {
        "mean_jpeg_bytes": float(np.mean([len(f) for f in frames])), "rows": rows,
        "decode_share_exact": rows["decode exact (colour + gray)"]["cpu_ms"] / ex["cpu_ms"],
        "decode_share_reduced": rows["decode reduced (1/2 gray, decode_frame)"]["cpu_ms"] / re_["cpu_ms"],
        "speedup_wall": ex["wall_ms"] / re_["wall_ms"], "speedup_cpu": ex["cpu_ms"] / re_["cpu_ms"],
    }


def _exact(need: ImageInput) -> ImageInput:
    return ImageInput(color=need.color, size=need.size, exact=True)


def accuracy_run(name: str, refs: list[bytes], queries: list[bytes], gt: GroundTruth, seed: int = 0) -> dict:
    need = make_technique(name).input_spec()
    out = {"need": {"color": need.color, "size": list(need.size) if need.size else None, "exact": need.exact}}
    w, h = declared_size(refs[0])[1:]
    out["scale"] = f"1/{reduction('JPEG', w, h, need)}"
    decoded = {}
    for mode, n in (("exact", _exact(need)), ("reduced", need)):
        decoded[mode] = ([decode_image(d, need=n) for d in refs], [decode_image(d, need=n) for d in queries])
    identical = all(np.array_equal(a, b) for a, b in zip(decoded["exact"][0] + decoded["exact"][1],
                                                          decoded["reduced"][0] + decoded["reduced"][1], strict=True))
    out["identical_arrays"] = identical
    for mode in ("exact", "reduced"):
        if mode == "reduced" and identical:
            out[mode] = out["exact"]
            continue
        say(f"{name}: fit and score on {mode} decodes ({out['scale'] if mode == 'reduced' else '1/1'})")
        run = fit_and_score(name, decoded[mode][0], decoded[mode][1], seed=seed)
        metrics = evaluate_similarity(run.similarity, gt)
        out[mode] = {"recall_at_1": metrics["recall_at_1"], "auc_vprbench": metrics["auc_vprbench"],
                     "ms_per_query": run.ms_per_query}
    return out


def nordland(techniques: list[str]) -> dict | None:
    root = DATA / "nordland"
    if not root.is_dir():
        say(f"skipped Nordland: {root} not found")
        return None
    files = list_images(root / "summer")[1000:2000]
    names = [f.name for f in files]
    assert cv2.imread(str(files[0])).shape[:2] == (32, 64)

    def encoded(folder: str) -> list[bytes]:
        return [jpeg(cv2.resize(cv2.imread(str(root / folder / n)), (640, 480), interpolation=cv2.INTER_CUBIC))
                for n in names]

    refs, queries = encoded("summer"), encoded("winter")
    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    return {"data": "nordland places 1000..1999, summer ref / winter query, tol 1, 64x32 PNG upscaled "
                    "(bicubic) to 640x480 and re-encoded as q90 JPEG",
            "techniques": {t: accuracy_run(t, refs, queries, gt) for t in techniques}}


def corridor(techniques: list[str]) -> dict | None:
    root = DATA / "corridor"
    if not root.is_dir():
        say(f"skipped corridor: {root} not found")
        return None
    refs = [p.read_bytes() for p in list_images(root / "reference")]
    queries = [p.read_bytes() for p in list_images(root / "query")]
    gt_lists = json.loads((root / "ground_truth.json").read_text())["query_to_reference"]
    gt = GroundTruth.from_lists(gt_lists, len(refs))
    return {"data": "corridor 111 queries x 111 references, 160x120 JPEG photographs, VPR-Bench ground truth",
            "techniques": {t: accuracy_run(t, refs, queries, gt) for t in techniques}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--places", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=400)
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--cohog", action="store_true", help="also CoHOG on Nordland (about 0.5 s per query)")
    args = ap.parse_args()
    result = {"machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                          "load_avg_1m_start": os.getloadavg()[0]}}
    result["speed"] = speed(args.places, args.repeats)
    if not args.no_accuracy:
        techniques = ["region_drosonet", "sad", "drosonet", "hog"]
        result["corridor"] = corridor(techniques + ["cohog"])
        result["nordland"] = nordland(techniques + (["cohog"] if args.cohog else []))
    result["machine"]["load_avg_1m_end"] = os.getloadavg()[0]
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "frame_pipeline.json").write_text(json.dumps(with_cpu(result), indent=1))

    s = result["speed"]
    print(f"RegionDrosoNet, N={s['places']}, 640x480 q90 JPEG, one thread, medians of {s['repeats']} "
          f"(load avg {result['machine']['load_avg_1m_start']:.1f} -> {result['machine']['load_avg_1m_end']:.1f})")
    for kind, k in s["frames"].items():
        print(f"\n{kind} ({k['mean_jpeg_bytes'] / 1e3:.0f} KB per frame)")
        print(f"{'stage':44s} {'wall ms':>8s} {'cpu ms':>8s}")
        for name, t in k["rows"].items():
            print(f"{name:44s} {t['wall_ms']:8.3f} {t['cpu_ms']:8.3f}")
        print(f"decode share of the frame (cpu): exact {k['decode_share_exact']:.0%}, reduced "
              f"{k['decode_share_reduced']:.0%}; frame -> match x{k['speedup_cpu']:.2f} (cpu), "
              f"x{k['speedup_wall']:.2f} (wall)")
    for key in ("corridor", "nordland"):
        block = result.get(key)
        if not block:
            continue
        print(f"\n{block['data']}")
        print(f"{'technique':16s} {'scale':>6s} {'R@1 exact':>10s} {'R@1 red.':>9s} "
              f"{'AUC exact':>10s} {'AUC red.':>9s}")
        for t, r in block["techniques"].items():
            print(f"{t:16s} {r['scale']:>6s} {r['exact']['recall_at_1']:10.3f} {r['reduced']['recall_at_1']:9.3f} "
                  f"{r['exact']['auc_vprbench']:10.3f} {r['reduced']['auc_vprbench']:9.3f}"
                  + ("   (identical arrays)" if r["identical_arrays"] else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
