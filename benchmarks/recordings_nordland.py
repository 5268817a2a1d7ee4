"""A map from one recording, a second recording evaluated against it, the error in metres: Nordland's
validation block (places 1000..1999), summer as a ROS 2 bag (sqlite3, raw rgb8 images, odometry),
winter as an MCAP file (the PNGs as CompressedImage, PoseStamped).

    nice -n 5 python benchmarks/recordings_nordland.py [--spacing 10]

The frames are real; the poses are synthetic (the dataset has none): place i is ``i * spacing``
metres along a line in both traversals, published at twice the frame rate, half a period off the
frames, so every frame's pose is an interpolation. The ground truth is the places within
``spacing`` metres of each query (the thesis's tolerance of +-1 frame). Also times reading each
recording against reading the same images from a folder (the baseline, same run).

Writes benchmarks/results/recordings_nordland.json. Reads ../shared/data/nordland in place.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.jobs import tasks  # noqa: E402
from service.recordings import read_recording  # noqa: E402
from service.store import ModelsStore  # noqa: E402
from service.vpr.datasets import read_traversal  # noqa: E402
from tests.support.recordings import read_images, write_recording  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

RESULTS = REPO / "benchmarks" / "results"
DATA = Path(os.environ.get("VPRLOC_SHARED_DATA", REPO.parent / "shared" / "data"))
METHODS = ["hog", "sad", "droso_tags", "sic(hog)", "sic(droso_tags)", "a_music(hog,sad,droso_tags)"]
COLS = ("recall_at_1", "auc", "position_error_median_m", "within_5m", "within_10m", "within_25m")


def machine() -> dict:
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())
    flags = subprocess.run("grep -o -w 'avx2\\|avx512f\\|avx512_vnni\\|avx512_bf16' /proc/cpuinfo | sort -u",
                           shell=True, capture_output=True, text=True).stdout.split()
    return {"cpu": model, "flags": flags, "cores": os.cpu_count(), "loadavg": list(os.getloadavg()),
            "python": platform.python_version()}


def say(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spacing", type=float, default=10.0, help="metres between places")
    ap.add_argument("--start", type=int, default=1000)
    ap.add_argument("--count", type=int, default=1000)
    args = ap.parse_args()
    if not (DATA / "nordland").is_dir():
        print(f"skipped: {DATA / 'nordland'} not found", file=sys.stderr)
        return 0
    result: dict = {"machine_before": machine(), "block": [args.start, args.start + args.count - 1],
                    "spacing_m": args.spacing, "methods": {}}
    summer = read_images(DATA / "nordland" / "summer", args.count, start=args.start)
    winter = read_images(DATA / "nordland" / "winter", args.count, start=args.start)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        t0 = time.perf_counter()
        ref_path = write_recording(tmp / "summer", "ros2-sqlite3", summer, raw="rgb8", pose_topic="/odom",
                                   spacing=args.spacing)
        qry_path = write_recording(tmp / "winter", "mcap", winter, pose_topic="/pose", pose_kind="pose",
                                   spacing=args.spacing)
        result["write_s"] = round(time.perf_counter() - t0, 2)
        folder = tmp / "folder"
        folder.mkdir()
        for i, data in enumerate(winter):
            (folder / f"{i:06d}.png").write_bytes(data)
        timings = {}
        reads = (("folder (baseline)", lambda: read_traversal(folder)),
                 ("ROS 2 bag, raw rgb8 + odometry", lambda: read_recording(ref_path, "/camera/image", "/odom")),
                 ("MCAP, PNG + PoseStamped", lambda: read_recording(qry_path, "/camera/image", "/pose")))
        for label, call in reads:
            t0 = time.perf_counter()
            value = call()
            timings[label] = time.perf_counter() - t0
            say(f"read {label}: {timings[label]:.2f} s")
            if label.startswith("ROS 2"):
                reference = value
        result["read_s"] = {k: round(v, 3) for k, v in timings.items()}
        result["read_ratio_to_folder"] = {k: round(v / timings["folder (baseline)"], 2) for k, v in timings.items()}
        store = ModelsStore(tmp / "store")
        info = store.create_version("nordland", reference.images(), place_names=reference.place_names(),
                                    poses=reference.poses)
        t0 = time.perf_counter()
        store.train_version("nordland", info.version, techniques=("hog", "sad", "droso_tags"))
        say(f"map trained in {time.perf_counter() - t0:.1f} s")
        doc = tasks.evaluate(store, {
            "map": "nordland", "version": info.version, "methods": METHODS, "seed": 0, "output_dir": str(tmp / "out"),
            "query_recording": {"path": str(qry_path), "image_topic": "/camera/image", "pose_topic": "/pose"},
            "ground_truth_radius_m": args.spacing}, lambda f, s, m: None)
    for name, res in doc["methods"].items():
        result["methods"][name] = {c: res.get(c) for c in COLS}
    result["machine_after"] = machine()
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "recordings_nordland.json").write_text(json.dumps(with_cpu(result), indent=1))
    print(f"Nordland places {args.start}..{args.start + args.count - 1}, summer ROS 2 bag -> map, winter MCAP -> "
          f"queries, ground truth within {args.spacing:g} m")
    print(f"{'method':<30} {'R@1':>6} {'AUC':>6} {'median m':>9} {'<=5m':>6} {'<=10m':>6} {'<=25m':>6}")
    for name, r in result["methods"].items():
        print(f"{name:<30} {r['recall_at_1']:6.3f} {r['auc']:6.3f} {r['position_error_median_m']:9.1f} "
              f"{r['within_5m']:6.3f} {r['within_10m']:6.3f} {r['within_25m']:6.3f}")
    for label, seconds in result["read_s"].items():
        print(f"read {label:<32} {seconds:7.2f} s ({result['read_ratio_to_folder'][label]:.2f}x the folder)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
