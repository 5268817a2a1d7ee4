"""Issue 22, cases 1 and 2 and the 16-bit PNG, before/after in one run: a real `vprloc serve` of each
tree (``--before``: a worktree with its own venv; after: this one), a fresh server per case.

Per case, key A's robot sends the hostile file from two streams at once (``once``: two concurrent
``LocalizeOnce`` calls instead), ``--repeat`` times each, while key B's robot streams an ordinary VGA
JPEG frame after frame on its own stream; both score with SAD alone (the cheapest technique), so the
cost shown is the decode's. Measured:

- **peak RSS**: the largest sum of ``VmRSS`` over the server and all its child processes (decoder
  and technique processes), sampled every 20 ms during the case, minus the same sum just before it
  once the tree has settled (the server's own ``VmHWM`` growth beside it);
- **victim gap**: the longest time key B's robot waited between two answers during the attack;
- **time to answer**: the attacker's slowest hostile frame (its answer: error code or match).

The files are made by ``tests/security/hostile_images.py`` (this tree): a 16x16 TIFF with one
16000x16000 tile (249 KB) and one with an 8192x8192 RGB tile; legal progressive 4096x4096 JPEGs with
1000 and 2600 scans; a legal 16-bit RGBA 4096x4096 PNG (138 KB). Every server runs with
``--max-frame-age-ms 0`` so nothing is dropped as stale and every frame's full cost shows. Usage::

    nice -n 10 python benchmarks/hostile_decoding.py --before /work/before
    python benchmarks/hostile_decoding.py --before /work/before --cases tiff-tile-16000 --repeat 2

Writes ``benchmarks/results/hostile_decoding.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.cpu_record import cpu_line, with_cpu  # noqa: E402
from service.client import LocalizationClient  # noqa: E402
from tests.security.hostile_images import jpeg_many_scans, png16, tiff_tiled  # noqa: E402

CASES = {
    "tiff-tile-16000": ("stream", lambda: tiff_tiled()),
    "tiff-tile-8192-rgb": ("stream", lambda: tiff_tiled(tile=(8192, 8192), samples=3)),
    "jpeg-1000-scans": ("stream", lambda: jpeg_many_scans(4096, 4096, 1000)),
    "jpeg-1000-scans-once": ("once", lambda: jpeg_many_scans(4096, 4096, 1000)),
    "jpeg-2600-scans": ("stream", lambda: jpeg_many_scans(4096, 4096, 2600)),
    "png16-rgba-4096": ("stream", lambda: png16(4096, 4096, 4)),
}
MAP = "route"
SETUP = """
import sys, json
from pathlib import Path
from tests.security.support import make_map, make_key
import cv2
d = Path(sys.argv[1])
queries = make_map(d, places=20)
keys = {"a": make_key(d, "robot"), "b": make_key(d, "robot")}
cv2.imwrite(str(d / "good.jpg"), cv2.resize(queries[3], (640, 480)))
print(json.dumps(keys))
"""


def free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tree_python(tree: Path) -> str:
    return str(tree / ".venv" / "bin" / "python")


def descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            for task in Path(f"/proc/{p}/task").iterdir():
                kids = [int(c) for c in (task / "children").read_text().split()]
                out += kids
                todo += kids
        except OSError:
            pass
    return out


def status_kb(pid: int, field: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def tree_rss_kb(pid: int) -> int:
    return sum(status_kb(p, "VmRSS") for p in [pid, *descendants(pid)])


def settle(pid: int, timeout: float = 120.0) -> None:
    """Wait until the server's process tree stops growing: its RSS within 2 MB over one second."""
    deadline = time.monotonic() + timeout
    last = tree_rss_kb(pid)
    while time.monotonic() < deadline:
        time.sleep(1.0)
        now = tree_rss_kb(pid)
        if abs(now - last) < 2048:
            return
        last = now


class Server:
    def __init__(self, tree: Path, data_dir: Path):
        self.grpc_port, self.http_port = free_port(), free_port()
        self.proc = subprocess.Popen(
            [tree_python(tree), "-m", "service.cli", "serve", "--data-dir", str(data_dir), "--grpc-port",
             str(self.grpc_port), "--http-port", str(self.http_port), "--max-frame-age-ms", "0"],
            cwd=tree, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
            env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
        for line in self.proc.stdout:
            if line.startswith("vprloc serving"):
                break
        else:
            raise RuntimeError(f"server of {tree} exited {self.proc.wait()}")
        threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True).start()

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)


def run_case(tree: Path, case: str, repeat: int) -> dict:
    mode, make = CASES[case]
    data = make()
    with tempfile.TemporaryDirectory(prefix="hostile-") as tmp:
        d = Path(tmp)
        keys = json.loads(subprocess.run([tree_python(tree), "-c", SETUP, str(d)], cwd=tree, check=True,
                                         capture_output=True, text=True).stdout.strip().splitlines()[-1])
        good = (d / "good.jpg").read_bytes()
        server = Server(tree, d)
        target = f"127.0.0.1:{server.grpc_port}"
        try:
            opts = {"method": "single", "techniques": ["sad"]}  # the cheapest technique: the cost shown is the decode's
            with LocalizationClient(target, keys["a"]) as c:  # warm both keys' paths
                assert "error" not in c.localize_once("warm-a", MAP, good, **opts)
            settle(server.proc.pid)  # the decoder processes (after) have imported and idle
            base_rss = tree_rss_kb(server.proc.pid)
            base_hwm = status_kb(server.proc.pid, "VmHWM")
            peak = [base_rss]
            stop = threading.Event()
            attack_done = threading.Event()

            def sample() -> None:
                while not stop.is_set():
                    peak[0] = max(peak[0], tree_rss_kb(server.proc.pid))
                    time.sleep(0.02)

            victim_times: list[float] = []
            victim_errors: list[str] = []

            def victim() -> None:
                with LocalizationClient(target, keys["b"]) as c:
                    with c.session("victim", MAP, **opts) as s:
                        s.localize(good)
                        victim_times.append(time.perf_counter())
                        while not attack_done.is_set():
                            answer = s.localize(good)
                            victim_times.append(time.perf_counter())
                            if "error" in answer:
                                victim_errors.append(answer["error"])

            answers: list[tuple[float, str]] = []
            lock = threading.Lock()

            def attacker(i: int) -> None:
                with LocalizationClient(target, keys["a"]) as c:
                    if mode == "once":
                        for _ in range(repeat):
                            t0 = time.perf_counter()
                            try:
                                a = c.localize_once(f"attacker-{i}", MAP, data, **opts)
                                code = a.get("error", "match")
                            except Exception as exc:  # noqa: BLE001 - a status is an answer too
                                code = type(exc).__name__
                            with lock:
                                answers.append((time.perf_counter() - t0, code))
                        return
                    with c.session(f"attacker-{i}", MAP, **opts) as s:
                        for _ in range(repeat):
                            t0 = time.perf_counter()
                            a = s.localize(data)
                            with lock:
                                answers.append((time.perf_counter() - t0, a.get("error", "match")))

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            v = threading.Thread(target=victim)
            v.start()
            while not victim_times:
                time.sleep(0.01)
            t_attack = time.perf_counter()
            attackers = [threading.Thread(target=attacker, args=(i,)) for i in range(2)]
            for t in attackers:
                t.start()
            for t in attackers:
                t.join()
            t_end = time.perf_counter()
            attack_done.set()
            v.join()
            stop.set()
            sampler.join()
            times = [t for t in victim_times if t >= t_attack] + [t_end]
            prev = max([t for t in victim_times if t < t_attack], default=t_attack)
            gaps = [b - a for a, b in zip([prev, *times[:-1]], times)]
            hwm = status_kb(server.proc.pid, "VmHWM")
            return {
                "case": case, "mode": mode, "file_bytes": len(data), "repeat": repeat,
                "peak_rss_growth_mb": round((peak[0] - base_rss) / 1024, 1),
                "server_vmhwm_growth_mb": round((hwm - base_hwm) / 1024, 1),
                "victim_longest_gap_s": round(max(gaps), 3), "victim_answers": len(times) - 1,
                "victim_errors": sorted(set(victim_errors)),
                "attack_s": round(t_end - t_attack, 2),
                "time_to_answer_max_s": round(max(a for a, _ in answers), 3),
                "time_to_answer_median_s": round(sorted(a for a, _ in answers)[len(answers) // 2], 3),
                "answers": sorted({c for _, c in answers}),
            }
        finally:
            server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", type=Path, required=True, help="worktree of the before commit (its .venv)")
    parser.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    parser.add_argument("--repeat", type=int, default=3, help="hostile frames per attacker stream")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "hostile_decoding.json")
    args = parser.parse_args()
    trees = {"before": args.before.resolve(), "after": REPO}
    commits = {name: subprocess.run(["git", "-C", str(t), "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True).stdout.strip() for name, t in trees.items()}
    rows = []
    for case in args.cases:
        for name, tree in trees.items():  # interleaved: the machine's load falls on both trees
            row = {"tree": name, "commit": commits[name], **run_case(tree, case, args.repeat),
                   "load_avg": [round(x, 2) for x in os.getloadavg()]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print()
    print(cpu_line())
    header = (f"{'case':22} {'tree':6} {'peak RSS +MB':>12} {'server HWM +MB':>14} {'victim gap s':>12} "
              f"{'answer max s':>12}  answers")
    print(header)
    print("-" * len(header))
    for r in rows:
        print(f"{r['case']:22} {r['tree']:6} {r['peak_rss_growth_mb']:12.1f} {r['server_vmhwm_growth_mb']:14.1f} "
              f"{r['victim_longest_gap_s']:12.3f} {r['time_to_answer_max_s']:12.3f}  {','.join(r['answers'])}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(with_cpu({"commits": commits, "rows": rows,
                                             "command": " ".join(sys.argv)}), indent=1) + "\n")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
