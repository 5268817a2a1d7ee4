"""Nordland through the HTTP API only, checked against ``vprloc eval`` on the same data and seed.

1. starts ``vprloc serve`` on a fresh data folder and makes an operator key (``vprloc keys create``);
2. uploads the summer traversal's 1000-place block as a map, trains it (RegionDrosoNet + HOG,
   default parameters, seed 0) and records the progress the job reports while it runs;
3. evaluates the winter block against it with ``region_drosonet,hog,music(region_drosonet,hog,sad)``
   (tolerance 1), downloads the PR-curve and selection plots;
4. runs ``vprloc eval`` on the same folders, slice, methods and seed, and compares every method's
   metrics and per-query matches.

Writes ``benchmarks/results/http_nordland.json`` and prints a table. Usage::

    python benchmarks/http_nordland.py [--places 1000] [--data ../shared/data/nordland]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from service.http_client import ApiClient  # noqa: E402
from service.vpr.datasets import list_images  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

METHODS = ["region_drosonet", "hog", "music(region_drosonet,hog,sad)"]
METRICS = ["recall_at_1", "recall_at_5", "auc_vprbench", "auc", "ep", "r_at_100p", "pmr"]


def cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=REPO, text=True, check=True, **kwargs)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--places", type=int, default=1000)
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data" / "nordland"))
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "http_nordland.json"))
    args = parser.parse_args()
    data = Path(args.data)
    say = lambda msg: print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)  # noqa: E731
    work = Path(tempfile.mkdtemp(prefix="vprloc-http-nordland-"))
    store = work / "store"
    key = cli("keys", "create", "--scope", "operator", "--data-dir", str(store), capture_output=True).stdout.split()[-1]
    server = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--data-dir", str(store),
                               "--http-port", "0", "--grpc-port", "0"], cwd=REPO, text=True,
                              stdout=subprocess.PIPE, stderr=open(work / "server.log", "w"))
    report: dict = {"places": args.places, "methods": METHODS, "seed": 0, "machine": {"cores": os.cpu_count()}}
    try:
        url = re.search(r"HTTP (http://\S+)", server.stdout.readline()).group(1)
        api = ApiClient(url, key)
        summer = list_images(data / "summer")[: args.places]
        winter = list_images(data / "winter")[: args.places]
        t0 = time.perf_counter()
        version = api.create_map("nordland", [(p.name, p.read_bytes()) for p in summer])
        report["upload_seconds"] = round(time.perf_counter() - t0, 2)
        say(f"uploaded {version['n_places']} places as v{version['version']} in {report['upload_seconds']} s")

        t0 = time.perf_counter()
        job = api.train_map("nordland", version["version"], ["region_drosonet", "hog"])
        samples: list[tuple[float, float, str]] = []

        def watch(line: str) -> None:
            state = api.job(job["id"])
            samples.append((round(time.perf_counter() - t0, 1), state["progress"], state["stage"] or ""))
            say(line)

        job = api.wait_job(job["id"], progress=watch, poll_s=2.0)
        report["train"] = {"status": job["status"], "seconds": round(time.perf_counter() - t0, 1),
                           "progress_samples": samples, "error": job["error"]}
        if job["status"] != "succeeded":
            raise SystemExit(f"training failed: {job['error']}")

        t0 = time.perf_counter()
        submitted = api.evaluate("nordland", METHODS, [(p.name, p.read_bytes()) for p in winter], tolerance=1, seed=0)
        job = api.wait_job(submitted["job"]["id"], progress=say, poll_s=2.0)
        report["evaluate"] = {"status": job["status"], "seconds": round(time.perf_counter() - t0, 1), "error": job["error"]}
        evaluation = api.evaluation(job["id"])
        http_results = evaluation["results"]["methods"]
        for name, link in evaluation["plots"].items():
            api.download(link, work / f"http_{name}.png")
    finally:
        server.terminate()
        server.wait(30)

    t0 = time.perf_counter()
    cli("eval", "--reference", str(data / "summer"), "--query", str(data / "winter"), "--slice", f"0:{args.places}",
        "--tolerance", "1", "--methods", ",".join(METHODS), "--seed", "0", "--json", str(work / "cli.json"), "--quiet",
        stdout=subprocess.DEVNULL)
    report["cli_seconds"] = round(time.perf_counter() - t0, 1)
    cli_results = json.loads((work / "cli.json").read_text())["methods"]

    comparison = {}
    for name in METHODS:
        got, want = http_results[name], cli_results[name]
        same = got["per_query"]["match"] == want["per_query"]["match"]
        comparison[name] = {
            "matches_equal": same,
            "matches_differing": sum(a != b for a, b in zip(got["per_query"]["match"], want["per_query"]["match"])),
            **{m: {"http": got[m], "cli": want[m]} for m in METRICS},
        }
    report["comparison"] = comparison
    report["equal"] = all(c["matches_equal"] and all(c[m]["http"] == c[m]["cli"] for m in METRICS)
                          for c in comparison.values())
    report["work_dir"] = str(work)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(with_cpu(report), indent=1))
    print(f"{'method':36s} {'R@1 http':>9s} {'R@1 cli':>9s} {'AUC http':>9s} {'AUC cli':>9s}  matches")
    for name, c in comparison.items():
        print(f"{name:36s} {c['recall_at_1']['http']:9.4f} {c['recall_at_1']['cli']:9.4f} "
              f"{c['auc_vprbench']['http']:9.4f} {c['auc_vprbench']['cli']:9.4f}  "
              f"{'equal' if c['matches_equal'] else str(c['matches_differing']) + ' differ'}")
    print(f"upload {report['upload_seconds']} s, train {report['train']['seconds']} s, "
          f"evaluate {report['evaluate']['seconds']} s, vprloc eval {report['cli_seconds']} s; "
          f"results equal: {report['equal']}")
    return 0 if report["equal"] else 1


if __name__ == "__main__":
    sys.exit(main())
