"""Soak (issue 22): 64 robots x 2.5 Hz for 20 minutes against ``vprloc serve``, attackers beside them.

The server runs in a process of its own (``python -m service.cli serve``, SQLite, no job executor) on a
map of ``--places`` synthetic 160x120 references with ``--techniques`` (default ``region_drosonet``, the
thesis's technique, trained at set-up in seconds; ``hog,sad`` costs ~9 ms of CPU a frame, VPR-Bench's HOG
at 512x512, so 64 x 2.5 Hz of it alone keeps 1.5 of 2 cores busy and its tail is the machine's). The robots
are ``grpc.aio`` streams in this process (``--robots`` over ``--robots / 8`` robot keys, ``--hz`` each,
distinct JPEG frames encoded once, random phases); a robot whose stream ends reconnects (counted). The
attackers run in a second process (``--attack``), all the time:

- **bombs**: two streams of a key sending PNGs whose header declares 60000x60000 pixels, 5 Hz each;
- **fuzz**: undecodable protobuf bytes as ``LocalizeOnce`` calls, 20/s, from another key;
- **key-less flood**: 100 ``Health.Watch`` streams and 20 idle reflection streams kept open (reopened when
  refused or ended), and 10/s calls with random well-formed keys (each a key lookup);
- **slow HTTP clients**: 300 connections sending a request line and then a header byte every 5 s
  (reopened when the server cuts them).

Every minute it prints and records the server's RSS, open file descriptors and threads (``/proc``, read
every 5 s: the row holds the minute's largest, since the slow clients' connections come and go), the robots'
answer-latency p50/p99 (frame sent -> its answer, client side) and the server's own (the answers'
``latency_ms``: frame received -> answer ready), answers, STALE and other error answers, reconnects, the
longest gap between two answers of one robot, the server's log growth, and the cores each process used
(server, attackers, this generator: ``/proc/<pid>/stat``), so a tail that moves can be told from a cost that
grows, and what stalls the whole server, from its ``/metrics`` (``stalls``: event-loop ticks that ran over
20/50/100 ms late, garbage collections by generation with their seconds, session checkpoints). The JSON
(``benchmarks/results/soak.json``) holds the rows, the attackers' outcome counts, whether RSS, fds, threads
and p99 stay within 10 % from minute 2 to the end, the same over pooled 5-minute windows (at 64 x 2.5 Hz a
minute's p99 rests on its ~96 slowest answers), and the rank correlation of each with the minute (a trend is
a correlation near +1). Run niced on a shared machine:

    nice -n 10 python benchmarks/soak.py                       # 64 robots x 2.5 Hz, 20 minutes
    python benchmarks/soak.py --robots 8 --minutes 2           # a quick look
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
from cpu_record import cpu_line, process_cpu_seconds, with_cpu  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

RESULTS = REPO / "benchmarks" / "results"
MAP = "route"
GARBAGE = b"\x0a\xff\xff\xff\xff\x0f\x01\x02"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bomb_png(width: int = 60000, height: int = 60000) -> bytes:
    import struct
    import zlib

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = chunk(b"IDAT", zlib.compress(b"\0" * 4096))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + idat + chunk(b"IEND", b"")


def setup(data_dir: Path, places: int, robot_keys: int, techniques: tuple[str, ...] = ("region_drosonet",)) -> dict:
    import cv2

    from service.auth import KeyStore
    from service.db.engine import default_database_url, make_engine, migrate, session_factory
    from service.store import ModelsStore
    from service.vpr.datasets import synthetic_route

    refs, queries = synthetic_route(places, seed=0)
    store = ModelsStore(data_dir)
    info = store.create_version(MAP, [(f"p{i:04d}.png", cv2.imencode(".png", r)[1].tobytes())
                                      for i, r in enumerate(refs)])
    store.train_version(MAP, info.version, techniques=techniques, seed=0)
    url = default_database_url(data_dir)
    migrate(url)
    engine = make_engine(url)
    keys = KeyStore(session_factory(engine))
    made = {"robots": [keys.create("robot", f"soak robots {i}")[0] for i in range(robot_keys)],
            "bomb": keys.create("robot", "soak bomber")[0], "fuzz": keys.create("robot", "soak fuzzer")[0],
            "metrics": keys.create("metrics", "soak scrape")[0]}
    engine.dispose()
    made["frames"] = [cv2.imencode(".jpg", q, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes() for q in queries]
    return made


def start_server(data_dir: Path, grpc_port: int, http_port: int, log_path: Path) -> subprocess.Popen:
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--data-dir", str(data_dir),
                             "--grpc-port", str(grpc_port), "--http-port", str(http_port)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=log, text=True,
                            env={**os.environ, "VPRLOC_JOBS_EMBEDDED": "0", "PYTHONPATH": str(REPO)})
    deadline = time.monotonic() + 300
    for line in proc.stdout:  # type: ignore[union-attr]
        if line.startswith("vprloc serving"):
            break
        if time.monotonic() > deadline:
            raise RuntimeError("the server did not start")
    threading.Thread(target=lambda: [None for _ in proc.stdout], daemon=True).start()  # type: ignore[union-attr]
    return proc


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (0.0 once it is gone)."""
    try:
        return process_cpu_seconds(pid)
    except OSError:
        return 0.0


def scrape(http_port: int, key: str) -> dict[tuple, float]:
    """The server's ``/metrics`` histograms: {(sample name, labels without le, le): value}."""
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    req = urllib.request.Request(f"http://127.0.0.1:{http_port}/metrics", headers={"Authorization": f"Bearer {key}"})
    with urllib.request.urlopen(req, timeout=30) as resp:
        text = resp.read().decode()
    out: dict[tuple, float] = {}
    for family in text_string_to_metric_families(text):
        if family.type != "histogram":
            continue
        for sample in family.samples:
            labels = tuple(sorted((k, v) for k, v in sample.labels.items() if k != "le"))
            out[(sample.name, labels, sample.labels.get("le"))] = sample.value
    return out


def pauses(before: dict[tuple, float], now: dict[tuple, float]) -> dict:
    """One minute of what stalls the whole server, from two scrapes: event-loop ticks that ran late by
    more than 20 / 50 / 100 ms, garbage collections by generation (count, seconds, how many took over
    50 ms) and session checkpoints (count, seconds)."""
    def delta(name: str, le: str | None = None, labels: tuple = ()) -> float:
        return now.get((name, labels, le), 0.0) - before.get((name, labels, le), 0.0)

    lag = "vprloc_event_loop_lag_seconds"
    ticks = delta(f"{lag}_count")
    out = {"loop_ticks": int(ticks), "loop_late_s": round(delta(f"{lag}_sum"), 2)}
    for ms, le in ((20, "0.02"), (50, "0.05"), (100, "0.1")):
        out[f"loop_late_over_{ms}ms"] = int(ticks - delta(f"{lag}_bucket", le))
    for gen in ("0", "1", "2"):
        labels = (("generation", gen),)
        n = delta("vprloc_gc_pause_seconds_count", labels=labels)
        out[f"gc{gen}"] = {"n": int(n), "s": round(delta("vprloc_gc_pause_seconds_sum", labels=labels), 3),
                           "over_50ms": int(n - delta("vprloc_gc_pause_seconds_bucket", "0.05", labels))}
    out["checkpoints"] = int(delta("vprloc_session_checkpoint_seconds_count"))
    out["checkpoint_s"] = round(delta("vprloc_session_checkpoint_seconds_sum"), 2)
    return out


def spearman(values: list[float]) -> float | None:
    """Rank correlation of ``values`` with their order (ties broken by order): +1 rises, -1 falls."""
    n = len(values)
    if n < 3:
        return None
    ranks = [0] * n
    for rank, i in enumerate(sorted(range(n), key=lambda i: values[i])):
        ranks[i] = rank
    return round(1 - 6 * sum((r - i) ** 2 for i, r in enumerate(ranks)) / (n * (n * n - 1)), 2)


def proc_stats(pid: int) -> dict:
    status = Path(f"/proc/{pid}/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {"rss_mb": round(int(fields["VmRSS"].split()[0]) / 1024, 1), "threads": int(fields["Threads"]),
            "fds": len(os.listdir(f"/proc/{pid}/fd"))}


class Stats:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.reset()
        self.reconnects_total = 0

    def reset(self) -> None:
        self.latencies: list[float] = []
        self.server_ms: list[float] = []
        self.errors: Counter = Counter()
        self.answers = 0
        self.max_gap = 0.0
        self.reconnects = 0


async def robot(index: int, target: str, key: str, frames: list[bytes], hz: float, stats: Stats,
                stop: asyncio.Event) -> None:
    import grpc

    from service.rpc.gen.vprloc.v1 import localization_pb2 as pb
    from service.rpc.gen.vprloc.v1 import localization_pb2_grpc as pb_grpc

    period = 1.0 / hz
    loop = asyncio.get_running_loop()
    rng = random.Random(index)
    first = True
    async with grpc.aio.insecure_channel(target) as channel:
        stub = pb_grpc.LocalizationStub(channel)
        while not stop.is_set():
            sent: dict[int, float] = {}

            async def requests():
                yield pb.LocalizeRequest(open=pb.OpenSession(robot_id=f"robot-{index}", map_id=MAP))
                seq, next_t = 0, loop.time() + rng.random() * period
                while not stop.is_set():
                    await asyncio.sleep(max(0.0, next_t - loop.time()))
                    next_t += period
                    seq += 1
                    sent[seq] = time.monotonic()
                    yield pb.LocalizeRequest(frame=pb.Frame(seq=seq, encoded=frames[(index + seq) % len(frames)],
                                                            timestamp=time.time()))
            last = time.monotonic()
            try:
                call = stub.Localize(requests(), metadata=(("authorization", f"Bearer {key}"),))
                async for response in call:
                    now = time.monotonic()
                    which = response.WhichOneof("msg")
                    if which == "session":
                        continue
                    with stats.lock:
                        stats.max_gap = max(stats.max_gap, now - last)
                        if which == "match":
                            stats.answers += 1
                            t0 = sent.pop(response.match.seq, None)
                            if t0 is not None:
                                stats.latencies.append(now - t0)
                            stats.server_ms.append(response.match.latency_ms)
                        else:
                            stats.errors[response.error.code or "error"] += 1
                            sent.pop(response.error.seq, None)
                    last = now
            except grpc.aio.AioRpcError as err:
                with stats.lock:
                    stats.errors[f"stream {err.code().name}"] += 1
            if not stop.is_set():
                with stats.lock:
                    stats.reconnects += 1
                    stats.reconnects_total += 1
                await asyncio.sleep(0.5 if not first else 0.1)
            first = False


# ---------------------------------------------------------------------------------------- attackers
async def attack(args) -> None:
    import grpc
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    from service.rpc.gen.vprloc.v1 import localization_pb2 as pb
    from service.rpc.gen.vprloc.v1 import localization_pb2_grpc as pb_grpc

    keys = json.loads(Path(args.keys_file).read_text())
    target, outcomes = args.target, Counter()
    stop_at = time.monotonic() + args.minutes * 60
    bomb = bomb_png()

    async def bombs(i: int) -> None:
        async with grpc.aio.insecure_channel(target) as ch:
            stub = pb_grpc.LocalizationStub(ch)
            while time.monotonic() < stop_at:
                async def requests():
                    yield pb.LocalizeRequest(open=pb.OpenSession(robot_id=f"bomber-{i}", map_id=MAP))
                    for seq in range(1, 10**9):
                        if time.monotonic() > stop_at:
                            return
                        await asyncio.sleep(0.2)
                        yield pb.LocalizeRequest(frame=pb.Frame(seq=seq, encoded=bomb))
                try:
                    async for r in stub.Localize(requests(), metadata=(("authorization", f"Bearer {keys['bomb']}"),)):
                        outcomes[f"bomb {r.error.code if r.WhichOneof('msg') == 'error' else r.WhichOneof('msg')}"] += 1
                except grpc.aio.AioRpcError as err:
                    outcomes[f"bomb stream {err.code().name}"] += 1
                    await asyncio.sleep(1)

    async def fuzz() -> None:
        async with grpc.aio.insecure_channel(target) as ch:
            call = ch.unary_unary("/vprloc.v1.Localization/LocalizeOnce", request_serializer=None,
                                  response_deserializer=None)
            while time.monotonic() < stop_at:
                try:
                    await call(GARBAGE + os.urandom(8), metadata=(("authorization", f"Bearer {keys['fuzz']}"),),
                               timeout=10)
                    outcomes["fuzz OK"] += 1
                except grpc.aio.AioRpcError as err:
                    outcomes[f"fuzz {err.code().name}"] += 1
                await asyncio.sleep(0.05)

    async def random_keys() -> None:
        import secrets

        async with grpc.aio.insecure_channel(target) as ch:
            stub = pb_grpc.LocalizationStub(ch)
            while time.monotonic() < stop_at:
                fake = "vprloc_" + secrets.token_urlsafe(32)
                try:
                    await stub.GetSession(pb.SessionRef(robot_id="x", map_id=MAP),
                                          metadata=(("authorization", f"Bearer {fake}"),), timeout=10)
                except grpc.aio.AioRpcError as err:
                    outcomes[f"random key {err.code().name}"] += 1
                await asyncio.sleep(0.1)

    async def watch() -> None:
        async with grpc.aio.insecure_channel(target) as ch:
            stub = health_pb2_grpc.HealthStub(ch)
            while time.monotonic() < stop_at:
                try:
                    async for _ in stub.Watch(health_pb2.HealthCheckRequest(service="")):
                        if time.monotonic() > stop_at:
                            return
                    outcomes["watch ended OK"] += 1
                except grpc.aio.AioRpcError as err:
                    outcomes[f"watch {err.code().name}"] += 1
                    await asyncio.sleep(0.5)

    async def reflect() -> None:
        async with grpc.aio.insecure_channel(target) as ch:
            stub = reflection_pb2_grpc.ServerReflectionStub(ch)
            while time.monotonic() < stop_at:
                async def idle():
                    yield reflection_pb2.ServerReflectionRequest(list_services="")
                    await asyncio.sleep(max(0.0, stop_at - time.monotonic()))
                try:
                    async for _ in stub.ServerReflectionInfo(idle()):
                        pass
                    outcomes["reflection ended OK"] += 1
                except grpc.aio.AioRpcError as err:
                    outcomes[f"reflection {err.code().name}"] += 1
                    await asyncio.sleep(0.5)

    async def slowloris() -> None:
        while time.monotonic() < stop_at:
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", args.http_port)
                writer.write(b"GET /api/v1/health/live HTTP/1.1\r\nHost: x\r\nX-Slow: ")
                await writer.drain()
                while time.monotonic() < stop_at:
                    try:
                        data = await asyncio.wait_for(reader.read(1024), 5)
                        if not data:
                            outcomes["slowloris cut off"] += 1
                            break
                    except TimeoutError:
                        writer.write(b"a")
                        await writer.drain()
                writer.close()
            except (OSError, ConnectionError):
                outcomes["slowloris refused"] += 1
                await asyncio.sleep(1)

    tasks = [*(bombs(i) for i in range(2)), fuzz(), random_keys(), *(watch() for _ in range(100)),
             *(reflect() for _ in range(20)), *(slowloris() for _ in range(300))]
    await asyncio.gather(*tasks, return_exceptions=True)
    Path(args.out_attack).write_text(json.dumps(dict(outcomes), sort_keys=True))


# ---------------------------------------------------------------------------------------- the soak
def pct(values: list[float], q: float, scale: float = 1.0) -> float | None:
    return round(scale * float(np.percentile(values, q)), 1) if values else None


def flat(values: list[float], skip: int = 1) -> dict:
    tail = values[skip:]  # from minute 2
    if not tail or min(tail) <= 0:
        return {"min": min(tail) if tail else None, "max": max(tail) if tail else None, "within_10pct": None}
    spread = (max(tail) - min(tail)) / min(tail)
    return {"min": min(tail), "max": max(tail), "spread": round(spread, 3), "within_10pct": spread <= 0.10}


async def soak(args) -> None:
    work = Path(tempfile.mkdtemp(prefix="vprloc-soak-"))
    data_dir = work / "data"
    made = setup(data_dir, args.places, max(1, args.robots // 8), tuple(args.techniques.split(",")))
    grpc_port, http_port = free_port(), free_port()
    log_path = work / "server.log"
    server = start_server(data_dir, grpc_port, http_port, log_path)
    target = f"127.0.0.1:{grpc_port}"
    keys_file = work / "keys.json"
    keys_file.write_text(json.dumps({k: v for k, v in made.items() if k != "frames"}))
    attack_out = work / "attack.json"
    attacker = None
    if not args.no_attack:
        attacker = subprocess.Popen([sys.executable, __file__, "--attack", "--target", target, "--http-port",
                                     str(http_port), "--keys-file", str(keys_file), "--minutes", str(args.minutes),
                                     "--out-attack", str(attack_out)], cwd=REPO)
    print(cpu_line(), flush=True)
    print(f"soak: {args.robots} robots x {args.hz} Hz for {args.minutes} min over {args.techniques}, attackers "
          f"{'off' if args.no_attack else 'on'}; server pid {server.pid}", flush=True)
    header = (f"{'min':>3} {'RSS MB':>7} {'fds':>5} {'thr':>4} {'p50 ms':>7} {'p99 ms':>7} {'srv p99':>7} "
              f"{'answers':>8} {'stale':>6} {'other':>6} {'recon':>5} {'gap s':>6} {'log KB':>7} {'cores':>14} "
              f"{'load':>5} {'lag50':>5} {'gc2 n/s':>10} {'ckpt n/s':>9}")
    print(header, flush=True)
    stats = Stats()
    stop = asyncio.Event()
    robots = [asyncio.create_task(robot(i, target, made["robots"][i % len(made["robots"])], made["frames"], args.hz,
                                        stats, stop)) for i in range(args.robots)]
    samples: list[dict] = []  # the server's RSS, fds and threads every 5 s: a minute's row holds its largest

    async def sample() -> None:
        while not stop.is_set():
            samples.append(proc_stats(server.pid))
            await asyncio.sleep(5)

    sampler = asyncio.create_task(sample())
    rows, minute_latencies, minute_server_ms = [], [], []
    pids = {"server": server.pid, "attackers": attacker.pid if attacker else None, "generator": os.getpid()}
    cpu_before = {who: cpu_seconds(pid) if pid else 0.0 for who, pid in pids.items()}
    scraped = await asyncio.to_thread(scrape, http_port, made["metrics"])
    t0 = time.monotonic()
    try:
        for minute in range(1, args.minutes + 1):
            await asyncio.sleep(max(0.0, t0 + minute * 60 - time.monotonic()))
            with stats.lock:
                lat, server_ms = stats.latencies, stats.server_ms
                errors, answers, gap, recon = dict(stats.errors), stats.answers, stats.max_gap, stats.reconnects
                stats.reset()
            cpu_now = {who: cpu_seconds(pid) if pid else 0.0 for who, pid in pids.items()}
            cores = {who: round((cpu_now[who] - cpu_before[who]) / 60, 2) for who in pids}
            cpu_before = cpu_now
            scrape_now = await asyncio.to_thread(scrape, http_port, made["metrics"])
            stalls = pauses(scraped, scrape_now)
            scraped = scrape_now
            minute_latencies.append(lat)
            minute_server_ms.append(server_ms)
            taken, samples[:] = samples[:] or [proc_stats(server.pid)], []
            held = {k: max(t[k] for t in taken) for k in ("rss_mb", "fds", "threads")}
            row = {"minute": minute, **held, "fds_min": min(t["fds"] for t in taken),
                   "p50_ms": pct(lat, 50, 1e3), "p99_ms": pct(lat, 99, 1e3),
                   "server_p50_ms": pct(server_ms, 50), "server_p99_ms": pct(server_ms, 99), "cores": cores,
                   "answers": answers, "stale": errors.get("STALE", 0),
                   "other_errors": sum(v for k, v in errors.items() if k != "STALE"), "errors": errors,
                   "reconnects": recon, "longest_gap_s": round(gap, 2),
                   "log_kb": round(log_path.stat().st_size / 1024, 1), "load": round(os.getloadavg()[0], 1),
                   "stalls": stalls}
            rows.append(row)
            shares = "/".join(f"{cores[who]:.2f}" for who in pids)
            print(f"{minute:>3} {row['rss_mb']:>7} {row['fds']:>5} {row['threads']:>4} {row['p50_ms']!s:>7} "
                  f"{row['p99_ms']!s:>7} {row['server_p99_ms']!s:>7} {answers:>8} {row['stale']:>6} "
                  f"{row['other_errors']:>6} {recon:>5} {row['longest_gap_s']:>6} {row['log_kb']:>7} {shares:>14} "
                  f"{row['load']:>5} {stalls['loop_late_over_50ms']:>5} {stalls['gc2']['n']:>3}/"
                  f"{stalls['gc2']['s']:<6} {stalls['checkpoints']:>3}/{stalls['checkpoint_s']:<5}", flush=True)
    finally:
        stop.set()
        await asyncio.gather(*robots, sampler, return_exceptions=True)
        if attacker is not None:
            attacker.wait(120)
        server.terminate()
        server.wait(60)
    attack = json.loads(attack_out.read_text()) if attack_out.exists() else {}
    log_lines = log_path.read_text(errors="replace").splitlines()
    windows = []  # pooled 5-minute windows from minute 2 (the last one may be shorter)
    for start in range(1, len(rows), 5):
        lat = [x for m in minute_latencies[start:start + 5] for x in m]
        srv = [x for m in minute_server_ms[start:start + 5] for x in m]
        windows.append({"minutes": [start + 1, min(start + 5, len(rows))], "p50_ms": pct(lat, 50, 1e3),
                        "p99_ms": pct(lat, 99, 1e3), "server_p99_ms": pct(srv, 99), "samples": len(lat)})
    doc = with_cpu({
        "command": " ".join(sys.argv), "robots": args.robots, "hz": args.hz, "minutes": args.minutes,
        "places": args.places, "techniques": args.techniques, "attackers": not args.no_attack, "rows": rows,
        "attack_outcomes": attack, "windows_5min": windows,
        "flat_from_minute_2": {k: flat([r[k] for r in rows if r[k] is not None])
                               for k in ("rss_mb", "fds", "threads", "p99_ms", "server_p99_ms")},
        "flat_windows_5min": {k: flat([w[k] for w in windows if w[k] is not None], skip=0)
                              for k in ("p99_ms", "server_p99_ms")},
        "trend_from_minute_2": {k: spearman([r[k] for r in rows[1:] if r[k] is not None])
                                for k in ("rss_mb", "p50_ms", "p99_ms", "server_p99_ms")}
                               | {f"{who}_cores": spearman([r["cores"][who] for r in rows[1:]]) for who in pids},
        "server_log": {"lines": len(log_lines), "error_lines": sum('"level": "error"' in ln for ln in log_lines),
                       "traceback_lines": sum("Traceback" in ln for ln in log_lines)},
    })
    print("flat from minute 2 (within 10 %):",
          {k: v["within_10pct"] for k, v in doc["flat_from_minute_2"].items()}, flush=True)
    print("pooled 5-minute windows:", [(w["minutes"], w["p99_ms"], w["server_p99_ms"]) for w in windows],
          "within 10 %:", {k: v["within_10pct"] for k, v in doc["flat_windows_5min"].items()}, flush=True)
    print("rank correlation with the minute:", doc["trend_from_minute_2"], flush=True)
    print("attackers:", attack, flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = Path(args.out)
    out.write_text(json.dumps(doc, indent=1, sort_keys=True))
    print(f"wrote {out}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=64)
    p.add_argument("--hz", type=float, default=2.5)
    p.add_argument("--minutes", type=int, default=20)
    p.add_argument("--places", type=int, default=200)
    p.add_argument("--techniques", default="region_drosonet",
                   help="what the map is trained with (default region_drosonet; hog,sad is the CPU-bound mix)")
    p.add_argument("--no-attack", action="store_true")
    p.add_argument("--out", default=str(RESULTS / "soak.json"))
    # the attacker process
    p.add_argument("--attack", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--target", help=argparse.SUPPRESS)
    p.add_argument("--http-port", type=int, help=argparse.SUPPRESS)
    p.add_argument("--keys-file", help=argparse.SUPPRESS)
    p.add_argument("--out-attack", help=argparse.SUPPRESS)
    args = p.parse_args()
    asyncio.run(attack(args) if args.attack else soak(args))


if __name__ == "__main__":
    main()
