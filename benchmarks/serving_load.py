"""Serving under load: concurrent robot streams against a real ``vprloc serve`` process over loopback.

The server runs in a process of its own (``python -m service.cli serve``)
so the load generator never competes with it for a GIL; the generator is ``grpc.aio`` (one asyncio
loop per generator process, ``--procs``), and it measures itself (send lateness against the frame
schedule, event-loop lag, its CPU use) so a generator-bound figure is flagged, not reported as the
server's.

Setup: a models store in a temporary folder with one map of ``--places`` synthetic 640x480 reference
frames (upscaled smooth random images, PNG), only ``region_drosonet`` trained (2 epochs: speed does not
depend on what was learned). Robots open ``Localize`` streams with ``techniques=["region_drosonet"]``
(method ``a_music`` over one technique = SIC) and send 640x480 colour JPEG frames (``--gray``: grayscale; 20 distinct ones,
encoded once) at a fixed rate, reading answers concurrently; each robot starts at a random phase.

Phases (each prints a table; all results go to ``benchmarks/results/serving_load.json``):

1. **per-frame cost**, offline in this process on the same map, one 640x480 JPEG, median of 200:
   decode (``cv2.imdecode``; also the server's whole decode path), regions (``technique.encode``),
   nets (``ensemble.logits``: projection, codes, int8 W O), vote (softmax and top-K from the integer
   logits), nets and vote fused as the server runs them (``technique.match``), session (the server's
   A-MuSIC session object, ``step`` with a ready vector).
2. **steady**: ``--robots`` streams at ``--rate`` Hz for ``--seconds``: server-side latency (answers'
   ``latency_ms``), client round trip, frames sent / answered / dropped (``dropped_before`` plus frames
   never answered), achieved aggregate rate, server and generator CPU.
3. **ramp** (``--no-ramp`` to skip): the same robots at rising rates (x1.25 per step; down x0.8 when the
   first step already fails) until p99 > 50 ms or drops > 1 %; the last good step is the highest
   sustainable aggregate frame rate.
4. **restart** (``--no-restart``): while robots stream, SIGTERM the server, wait for it to exit, start
   it again on the same ports; robots retry on UNAVAILABLE with backoff, reconnect, and every
   reconnect must report ``SessionInfo.resumed``; the resumed session's frame and drop counters must
   equal what the robot received (no answer computed and lost), and inside every stream each answer's
   ``dropped_before`` must equal the gap since the previous answer.
5. **swap** (``--no-swap``): while robots stream, a new version of the map is created in the same data
   dir and trained (1 epoch): ``--swap-mode store`` (default) trains it directly in the data dir, as
   ``vprloc map train`` does, and the server's version watcher must pick it up; ``--swap-mode http``
   trains it through the server's job API (the job's completion hook refreshes the registry). A probe
   session with ``map_version`` 0 shows which version new sessions get; the open streams keep theirs
   and must neither break nor lose or duplicate an answer.

Full scale (the defaults; about 3 minutes):

    python benchmarks/serving_load.py

Small scale while developing:

    python benchmarks/serving_load.py --robots 4 --seconds 8 --places 200 --no-ramp --no-swap --no-restart
    python benchmarks/serving_load.py --robots 4 --seconds 4 --places 200 --no-ramp   # + restart, swap

The machine may be shared: the load average before and after is recorded with the results.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import os
import platform
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from pathlib import Path

import numpy as np
from cpu_record import process_cpu_seconds, with_cpu  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

RESULTS = REPO / "benchmarks" / "results"
MAP = "load"
TECH = "region_drosonet"
TRAIN_PARAMS = {TECH: {"epochs": 2, "lr": 1e-2}}
SWAP_PARAMS = {TECH: {"epochs": 1, "lr": 1e-2}}
SIZE = (640, 480)
N_FRAMES = 20
P99_LIMIT_MS = 50.0
DROP_LIMIT = 0.01
SURELY_READ_S = 0.1  # a frame sent this long before SIGTERM has reached the server's stream reader
GENERATOR_SKIP_LIMIT = 0.01  # a generator that skips more than this share of its frames is the bottleneck


# -- images -----------------------------------------------------------------------------------------
def smooth_image(rng: np.random.Generator) -> np.ndarray:
    """640x480 grayscale: a 16x12 random image upscaled (bicubic)."""
    import cv2

    return cv2.resize(rng.integers(0, 256, (12, 16), dtype=np.uint8), SIZE, interpolation=cv2.INTER_CUBIC)


def make_images(n_places: int, seed: int = 0, gray: bool = False) -> tuple[list[tuple[str, bytes]], list[bytes]]:
    """The map's reference PNGs and N_FRAMES colour (or grayscale) JPEG query frames of places spread
    over the map."""
    import cv2

    seeds = np.random.SeedSequence(seed).spawn(n_places)
    picks = np.linspace(0, n_places - 1, N_FRAMES).astype(int).tolist()

    def reference(i: int) -> bytes:
        im = smooth_image(np.random.default_rng(seeds[i]))
        return cv2.imencode(".png", im, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()

    def query(i: int) -> bytes:  # a camera frame of place i: tinted colour, sensor noise
        im = smooth_image(np.random.default_rng(seeds[i])).astype(np.float32)
        noise = np.random.default_rng(seed + 1 + i).normal(0, 6, im.shape + (3,))
        bgr = np.clip(np.stack([im * 0.8 + 20, im * 0.95, im * 1.05 - 10], axis=-1) + noise, 0, 255).astype(np.uint8)
        if gray:
            bgr = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        return cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()

    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:  # OpenCV releases the GIL
        refs = [(f"p{i:04d}.png", b) for i, b in enumerate(pool.map(reference, range(n_places)))]
        queries = list(pool.map(query, picks))
    return refs, queries


# -- the server process -----------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli(*argv: str) -> str:
    out = subprocess.run([sys.executable, "-m", "service.cli", *argv], cwd=REPO, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"vprloc {' '.join(argv)} failed: {out.stderr.strip()[-2000:]}")
    return out.stdout


class ServerProcess:
    """``python -m service.cli serve`` on fixed ports; its output goes to ``log``."""

    READY = "vprloc serving:"

    def __init__(self, data_dir: Path, grpc_port: int, http_port: int, log: Path):
        self.data_dir, self.grpc_port, self.http_port, self.log = data_dir, grpc_port, http_port, log
        self.proc: subprocess.Popen | None = None
        self.starts = 0
        self.cpu_done = 0.0  # CPU seconds of server processes that have exited

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def _log_text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def start(self, timeout: float = 120.0) -> float:
        """Start and wait for the ready line; returns seconds to ready."""
        t0 = time.perf_counter()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.setdefault("VPRLOC_MAX_STREAMS_PER_KEY", "4096")  # every simulated robot streams with one key
        with open(self.log, "a") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "service.cli", "serve", "--data-dir", str(self.data_dir),
                 "--grpc-port", str(self.grpc_port), "--http-port", str(self.http_port)],
                cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
        self.starts += 1
        while self._log_text().count(self.READY) < self.starts:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self._log_text()[-3000:]}")
            if time.perf_counter() - t0 > timeout:
                raise RuntimeError(f"server not ready after {timeout} s:\n{self._log_text()[-3000:]}")
            time.sleep(0.05)
        return time.perf_counter() - t0

    def stop(self, timeout: float = 60.0) -> dict:
        """SIGTERM (graceful: drains streams, saves sessions) and wait for the exit (reaped with
        ``os.wait4`` so the process's CPU time up to its exit is kept)."""
        if self.proc is None or self.proc.returncode is not None:
            return {"exit_code": None if self.proc is None else self.proc.returncode, "seconds": 0.0, "killed": False}
        t0 = time.perf_counter()
        self.proc.send_signal(signal.SIGTERM)
        killed = False
        while True:
            pid, status, usage = os.wait4(self.proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() - t0 > timeout and not killed:
                self.proc.kill()
                killed = True
            time.sleep(0.02)
        self.proc.returncode = os.waitstatus_to_exitcode(status)
        self.cpu_done += usage.ru_utime + usage.ru_stime
        return {"exit_code": self.proc.returncode, "seconds": time.perf_counter() - t0, "killed": killed}

    def cpu_seconds(self) -> float:
        """User + system CPU of the server processes so far (threads included; restarts summed).
        Training jobs run in worker processes of their own and are not counted."""
        if self.proc is None or self.proc.returncode is not None:
            return self.cpu_done
        try:
            return self.cpu_done + process_cpu_seconds(self.proc.pid)
        except (OSError, IndexError):
            return float("nan")


# -- the load generator (runs in worker processes) --------------------------------------------------
CHANNEL_OPTIONS = [
    ("grpc.max_send_message_length", 16 << 20),
    ("grpc.max_receive_message_length", 16 << 20),
    # a restarted server is found again within ~0.25 s instead of the default 1 s, 1.6 s, ... backoff
    ("grpc.initial_reconnect_backoff_ms", 100),
    ("grpc.min_reconnect_backoff_ms", 100),
    ("grpc.max_reconnect_backoff_ms", 250),
]


class Robot:
    """One robot: a Localize stream, frames at a fixed rate, answers read concurrently, reconnects."""

    def __init__(self, spec: dict, robot_id: str, stop: asyncio.Event, rng: random.Random):
        self.spec, self.robot_id, self.stop, self.rng = spec, robot_id, stop, rng
        self.period = 1.0 / spec["rate"]
        self.frames = spec["frames"]
        self.sent = self.answered = self.errors = self.dropped_reported = 0
        self.stale = 0  # STALE answers: the server dropped the frame for its wait (max_frame_age_ms)
        self.duplicates = self.out_of_order = self.unknown_seq = self.gap_mismatches = 0
        self.unaccounted = 0  # sent on a stream but neither answered nor reported dropped when it ended
        self.skipped_disconnected = self.late_skipped = 0
        self.latency_ms: list[float] = []
        self.rtt_ms: list[float] = []
        self.first_after_reconnect_ms: list[float] = []  # server latency of a reconnected stream's first answer
        self.lateness_ms: list[float] = []
        self.connects: list[dict] = []
        self.breaks: list[dict] = []
        self.open_failures: dict[str, int] = {}
        self.base: tuple[int, int] | None = None  # session frames / dropped when the phase began
        self.seq = 0
        self.last_send = 0.0

    async def _connect(self, stub, pb, grpc):
        """Open the stream (retrying UNAVAILABLE with backoff); None when stopped meanwhile."""
        delay = 0.05
        t0 = time.perf_counter()
        opts = pb.SessionOptions(techniques=list(self.spec["techniques"]))
        while not self.stop.is_set():
            call = stub.Localize(metadata=(("authorization", f"Bearer {self.spec['key']}"),))
            try:
                await call.write(pb.LocalizeRequest(open=pb.OpenSession(
                    robot_id=self.robot_id, map_id=self.spec["map"], map_version=self.spec.get("map_version", 0),
                    options=opts)))
                first = await call.read()
                if first is grpc.aio.EOF or first.WhichOneof("msg") != "session":
                    raise RuntimeError(f"unexpected first answer {first!r}")
                return call, first.session, time.perf_counter() - t0
            except (grpc.aio.AioRpcError, asyncio.InvalidStateError) as exc:
                code = exc.code().name if isinstance(exc, grpc.aio.AioRpcError) else "INVALID_STATE"
                self.open_failures[code] = self.open_failures.get(code, 0) + 1
                call.cancel()
                if code not in ("UNAVAILABLE", "INVALID_STATE") or not self.spec["reconnect"]:
                    raise
                await asyncio.sleep(delay * (0.5 + self.rng.random()))
                delay = min(delay * 2, 1.0)
        return None

    async def _read(self, call, conn: dict, grpc) -> None:
        """Answers of one stream until it ends; records how it ended in ``conn``."""
        sent_at: dict[int, float] = conn["sent_at"]
        prev = conn["first_seq"] - 1
        seen: set[int] = set()
        try:
            while True:
                resp = await call.read()
                if resp is grpc.aio.EOF:
                    conn["end"] = "OK"
                    break
                now = time.perf_counter()
                which = resp.WhichOneof("msg")
                if which == "error":
                    seq, dropped = resp.error.seq, resp.error.dropped_before
                    self.dropped_reported += dropped
                    if resp.error.code == "STALE":
                        self.stale += 1
                    else:
                        self.errors += 1
                elif which == "match":
                    m = resp.match
                    seq, dropped = m.seq, m.dropped_before
                    self.latency_ms.append(m.latency_ms)
                    self.dropped_reported += dropped
                else:
                    continue
                if seq in seen:
                    self.duplicates += 1
                    continue
                seen.add(seq)
                if seq not in sent_at:
                    self.unknown_seq += 1
                    continue
                if seq <= prev:
                    self.out_of_order += 1
                elif dropped != seq - prev - 1:
                    self.gap_mismatches += 1
                if which == "match":
                    self.answered += 1
                    self.rtt_ms.append((now - sent_at[seq]) * 1e3)
                    if conn["reconnected"] and not conn["answers"]:
                        self.first_after_reconnect_ms.append(m.latency_ms)
                    conn["answers"] += 1
                conn["last_answered"] = max(conn["last_answered"], seq)
                for s in range(prev + 1, seq + 1):  # answered or dropped: no longer in flight
                    sent_at.pop(s, None)
                prev = max(prev, seq)
        except grpc.aio.AioRpcError as exc:
            conn["end"] = exc.code().name
            conn["details"] = exc.details()
        except asyncio.CancelledError:
            conn["end"] = "CANCELLED_BY_CLIENT"
        finally:
            conn["in_flight"] = len(sent_at)

    async def run(self, start_at: float) -> None:
        import grpc

        from service.rpc.gen.vprloc.v1 import localization_pb2 as pb
        from service.rpc.gen.vprloc.v1 import localization_pb2_grpc as pb_grpc

        loop = asyncio.get_running_loop()
        wall_offset = time.time() - time.perf_counter()
        channel = grpc.aio.insecure_channel(self.spec["target"], options=CHANNEL_OPTIONS)
        stub = pb_grpc.LocalizationStub(channel)
        next_t: float | None = None
        try:
            while not self.stop.is_set():
                t_lost = time.perf_counter()
                opened = await self._connect(stub, pb, grpc)
                if opened is None:
                    break
                call, info, open_s = opened
                if self.base is None:
                    self.base = (info.frames, info.dropped_frames)
                connect = {"resumed": info.resumed, "map_version": info.map_version, "open_s": open_s,
                           "session_frames": info.frames - self.base[0],
                           "client_answered": self.answered,
                           "session_dropped": info.dropped_frames - self.base[1],
                           "client_dropped": self.dropped_reported}
                if self.connects:
                    connect["outage_s"] = time.perf_counter() - t_lost
                self.connects.append(connect)
                if next_t is None:  # first connection: wait for the common start, then a random phase
                    await asyncio.sleep(max(0.0, start_at - time.time()))
                    next_t = loop.time() + self.rng.random() * self.period
                conn = {"first_seq": self.seq + 1, "last_answered": 0, "sent_at": {}, "end": None, "answers": 0,
                        "reconnected": len(self.connects) > 1}
                reader = asyncio.create_task(self._read(call, conn, grpc))
                broken = False
                n_sent_here = 0
                while not self.stop.is_set():
                    now = loop.time()
                    behind = now - next_t
                    if behind > self.period:  # a whole period late (or we were disconnected): skip
                        skipped = int(behind / self.period)
                        if n_sent_here == 0 and len(self.connects) > 1:  # frames of the outage, never sent
                            self.skipped_disconnected += skipped
                        else:  # the generator fell behind its own schedule
                            self.late_skipped += skipped
                        next_t += skipped * self.period
                    if next_t > now:
                        await asyncio.sleep(next_t - now)
                    if self.stop.is_set():
                        break
                    if reader.done():
                        broken = True
                        break
                    seq = self.seq + 1
                    frame = pb.LocalizeRequest(frame=pb.Frame(
                        seq=seq, timestamp=time.time(), encoded=self.frames[seq % len(self.frames)]))
                    t_send = time.perf_counter()
                    if n_sent_here or len(self.connects) == 1:  # not the first frame after a reconnect
                        self.lateness_ms.append((loop.time() - next_t) * 1e3)
                    conn["sent_at"][seq] = t_send
                    try:
                        await call.write(frame)
                    except (grpc.aio.AioRpcError, asyncio.InvalidStateError):
                        conn["sent_at"].pop(seq, None)
                        broken = True
                        break
                    self.seq = seq
                    self.sent += 1
                    self.last_send = time.time()
                    n_sent_here += 1
                    next_t += self.period
                if not broken:
                    try:
                        await call.done_writing()
                    except (grpc.aio.AioRpcError, asyncio.InvalidStateError):
                        pass
                try:
                    await asyncio.wait_for(asyncio.shield(reader), timeout=30.0)
                except asyncio.TimeoutError:
                    reader.cancel()
                    await asyncio.gather(reader, return_exceptions=True)
                last_sent = self.seq
                tail = max(0, last_sent - max(conn["last_answered"], conn["first_seq"] - 1))
                self.unaccounted += tail
                if conn["end"] == "OK" and broken:
                    conn["end"] = "ENDED_BY_SERVER"  # an OK end the robot did not ask for
                if conn["end"] != "OK":
                    self.breaks.append({"code": conn["end"], "details": conn.get("details", ""),
                                        "unanswered_tail": tail, "sent_on_stream": n_sent_here,
                                        "tail_sent_wall": sorted(wall_offset + t for t in conn["sent_at"].values()),
                                        "detected_wall": time.time()})
                    call.cancel()
                if not self.spec["reconnect"] and conn["end"] != "OK":
                    break
        finally:
            await channel.close()

    def result(self) -> dict:
        return {k: getattr(self, k) for k in (
            "robot_id", "sent", "answered", "errors", "stale", "dropped_reported", "duplicates", "out_of_order",
            "unknown_seq", "gap_mismatches", "unaccounted", "skipped_disconnected", "late_skipped",
            "latency_ms", "rtt_ms", "lateness_ms", "connects", "breaks", "open_failures", "last_send",
            "first_after_reconnect_ms")}


async def _run_robots(spec: dict) -> dict:
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    lag: list[float] = []
    deadline = spec["start_at"] + spec["max_seconds"]

    async def ticker():  # event-loop lag; also watches the stop file and the deadline
        while not stop.is_set():
            t = loop.time()
            await asyncio.sleep(0.01)
            lag.append((loop.time() - t - 0.01) * 1e3)
            if time.time() >= deadline or (spec["stop_file"] and os.path.exists(spec["stop_file"])):
                stop.set()

    rng = random.Random(spec["seed"])
    robots = [Robot(spec, rid, stop, random.Random(rng.random())) for rid in spec["robot_ids"]]
    cpu0, wall0 = time.process_time(), time.time()
    tick = asyncio.create_task(ticker())
    outcomes = await asyncio.gather(*(r.run(spec["start_at"]) for r in robots), return_exceptions=True)
    stop.set()
    await tick
    failures = [f"{type(o).__name__}: {o}" for o in outcomes if isinstance(o, BaseException)]
    end = time.time()
    return {"robots": [r.result() for r in robots], "loop_lag_ms": lag, "failures": failures,
            "cpu_s": time.process_time() - cpu0, "wall_s": end - max(wall0, spec["start_at"]),
            "send_s": max((r.last_send for r in robots), default=end) - spec["start_at"]}


def run_robots(spec: dict) -> dict:
    """Worker-process entry point: run ``spec['robot_ids']`` in one asyncio loop."""
    return asyncio.run(_run_robots(spec))


def _warm_worker(_=None) -> int:
    import grpc  # noqa: F401

    from service.rpc.gen.vprloc.v1 import localization_pb2_grpc  # noqa: F401

    return os.getpid()


# -- phases -----------------------------------------------------------------------------------------
def pct(values, q) -> float | None:
    return float(np.percentile(values, q)) if len(values) else None


class Bench:
    def __init__(self, args, server: ServerProcess, key: str, frames: list[bytes], tmp: Path):
        self.args, self.server, self.key, self.frames, self.tmp = args, server, key, frames, tmp
        self.pool = ProcessPoolExecutor(args.procs, mp_context=multiprocessing.get_context("spawn"))
        list(self.pool.map(_warm_worker, range(args.procs)))  # imports done before any timing
        self.n_phase = 0

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)

    def phase(self, name: str, rate: float, seconds: float, reconnect: bool = False, during=None,
              max_seconds: float | None = None) -> dict:
        """Run the robots for ``seconds`` (or until ``during`` touches the stop file) and summarise."""
        self.n_phase += 1
        stop_file = str(self.tmp / f"stop-{self.n_phase}") if during else ""
        start_at = time.time() + 1.0 + 0.02 * self.args.robots  # every stream open before frames flow
        ids = [f"robot-{i:03d}" for i in range(self.args.robots)]
        specs = [{"target": self.server.target, "key": self.key, "map": MAP, "techniques": [TECH],
                  "robot_ids": ids[p::self.args.procs], "rate": rate, "frames": self.frames,
                  "start_at": start_at, "max_seconds": max_seconds or seconds, "stop_file": stop_file,
                  "reconnect": reconnect, "seed": self.n_phase * 1000 + p}
                 for p in range(self.args.procs) if ids[p::self.args.procs]]
        cpu0, load0 = self.server.cpu_seconds(), os.getloadavg()
        futures = [self.pool.submit(run_robots, s) for s in specs]
        action = None
        if during is not None:
            time.sleep(max(0.0, start_at - time.time()))
            try:
                action = during()
            except Exception as exc:  # noqa: BLE001 - reported with the phase; the robots still stop cleanly
                action = {"error": f"{type(exc).__name__}: {exc}"}
            finally:
                Path(stop_file).touch()
        outs = [f.result() for f in futures]
        summary = summarise(name, rate, outs, self.server.cpu_seconds() - cpu0, action)
        summary["loadavg_before"] = list(load0)
        if action is not None:
            summary["action"] = action
        return summary


def summarise(name: str, rate: float, outs: list[dict], server_cpu_s: float, action: dict | None = None) -> dict:
    robots = [r for o in outs for r in o["robots"]]

    def cat(key: str) -> list:
        return [v for r in robots for v in r[key]]

    def total(key: str) -> int:
        return int(sum(r[key] for r in robots))

    wall = max(o["wall_s"] for o in outs)  # sending, then the last answers
    send_s = max(o["send_s"] for o in outs)  # the common start to the last frame sent
    sent, answered, dropped = total("sent"), total("answered"), total("dropped_reported")
    unaccounted = total("unaccounted")
    lat, rtt, late, lag = cat("latency_ms"), cat("rtt_ms"), cat("lateness_ms"), [v for o in outs for v in o["loop_lag_ms"]]
    connects = [c for r in robots for c in r["connects"]]
    reconnects = [c for r in robots for c in r["connects"][1:]]
    breaks = [b for r in robots for b in r["breaks"]]
    codes: dict[str, int] = {}
    details: dict[str, int] = {}  # "CODE: details" of breaks other than the expected UNAVAILABLE
    for b in breaks:
        codes[b["code"]] = codes.get(b["code"], 0) + 1
        if b["code"] != "UNAVAILABLE":
            key = f"{b['code']}: {b['details']}"[:300]
            details[key] = details.get(key, 0) + 1
    open_failures: dict[str, int] = {}
    for r in robots:
        for k, v in r["open_failures"].items():
            open_failures[k] = open_failures.get(k, 0) + v
    s = {
        "phase": name, "robots": len(robots), "rate_hz": rate, "target_aggregate_hz": rate * len(robots),
        "wall_s": wall, "send_s": send_s,
        "sent": sent, "answered": answered, "frame_errors": total("errors"), "dropped_reported": dropped,
        "stale_answers": total("stale"), "unanswered": unaccounted,
        "dropped_total": dropped + unaccounted + total("stale"),
        "drop_fraction": (dropped + unaccounted + total("stale")) / sent if sent else None,
        "aggregate_sent_hz": sent / send_s if send_s > 0 else None,
        "aggregate_answered_hz": answered / send_s if send_s > 0 else None,
        "server_latency_ms": {"p50": pct(lat, 50), "p90": pct(lat, 90), "p99": pct(lat, 99),
                              "max": max(lat) if lat else None},
        "rtt_ms": {"p50": pct(rtt, 50), "p90": pct(rtt, 90), "p99": pct(rtt, 99), "max": max(rtt) if rtt else None},
        "checks": {"duplicates": total("duplicates"), "out_of_order": total("out_of_order"),
                   "unknown_seq": total("unknown_seq"), "gap_mismatches": total("gap_mismatches"),
                   "stream_breaks": len(breaks), "break_codes": codes, "unexpected_break_details": details,
                   "open_failures": open_failures,
                   "robot_failures": [f for o in outs for f in o["failures"]]},
        "connects": len(connects), "reconnects": len(reconnects),
        "skipped_while_disconnected": total("skipped_disconnected"),
        "map_versions": sorted({c["map_version"] for c in connects}),
        "generator": {"procs": len(outs), "send_lateness_ms": {"p50": pct(late, 50), "p99": pct(late, 99),
                                                                "max": max(late) if late else None},
                      "loop_lag_ms": {"p50": pct(lag, 50), "p99": pct(lag, 99), "max": max(lag) if lag else None},
                      "late_skipped_frames": total("late_skipped"),
                      "cpu_cores": sum(o["cpu_s"] for o in outs) / wall if wall else None},
        "server_cpu_cores": server_cpu_s / wall if wall else None,
        "server_cpu_ms_per_frame": server_cpu_s * 1e3 / answered if answered else None,
    }
    # The generator is the bottleneck when it cannot keep its own schedule: frames skipped because it
    # fell a whole period behind, or a send lateness p99 beyond half a period.
    s["generator"]["bottleneck"] = bool(total("late_skipped") > GENERATOR_SKIP_LIMIT * max(sent, 1)
                                        or (late and pct(late, 99) > 0.5e3 / rate))
    if reconnects:
        s["resume"] = {
            "resumed": sum(c["resumed"] for c in reconnects), "not_resumed": sum(not c["resumed"] for c in reconnects),
            "robots_reconnected": sum(1 for r in robots if len(r["connects"]) > 1),
            "answers_lost": sum(max(0, c["session_frames"] - c["client_answered"]) for c in reconnects),
            "counter_mismatches": sum((c["session_frames"] != c["client_answered"])
                                      or (c["session_dropped"] != c["client_dropped"]) for c in reconnects),
            "outage_s": {"p50": pct([c["outage_s"] for c in reconnects], 50),
                         "max": max(c["outage_s"] for c in reconnects)},
            "tail_unanswered_at_break": sum(b["unanswered_tail"] for b in breaks),
            "first_answer_after_reconnect_ms": {"p50": pct(cat("first_after_reconnect_ms"), 50),
                                                "max": max(cat("first_after_reconnect_ms"), default=None)},
        }
        if action and "sigterm_wall" in action:
            # The server starts draining (stops reading frames) only after SIGTERM, once its job
            # executor has stopped: a frame sent well before the signal was certainly read, i.e.
            # accepted; the client cannot tell for frames sent later (the protocol does not say which
            # frame was the last one read), so those are only counted.
            t = action["sigterm_wall"] - SURELY_READ_S
            tails = [w for b in breaks for w in b["tail_sent_wall"]]
            s["resume"]["unanswered_sent_before_sigterm"] = sum(w < t for w in tails)
            s["resume"]["unanswered_sent_after_sigterm"] = sum(w >= t for w in tails)
    s["sustainable"] = bool(lat and pct(lat, 99) <= P99_LIMIT_MS and s["drop_fraction"] is not None
                            and s["drop_fraction"] <= DROP_LIMIT and not breaks)
    return s


def ramp(bench: Bench, args) -> dict:
    steps, rate = [], args.ramp_start or args.rate
    direction = 0
    for _ in range(args.ramp_steps):
        s = bench.phase(f"ramp {rate:g} Hz", rate, args.ramp_seconds)
        steps.append(s)
        print_ramp_step(s)
        if s["generator"]["bottleneck"]:
            break  # beyond here the generator, not the server, would be measured
        if direction == 0:
            direction = 1 if s["sustainable"] else -1
        if direction == 1 and not s["sustainable"]:
            break
        if direction == -1 and s["sustainable"]:
            break
        rate = round(rate * (1.25 if direction == 1 else 0.8), 3)
    good = [s for s in steps if s["sustainable"] and not s["generator"]["bottleneck"]]
    best = max(good, key=lambda s: s["aggregate_answered_hz"]) if good else None
    limited = any(s["generator"]["bottleneck"] for s in steps)
    return {"steps": steps, "limits": {"p99_ms": P99_LIMIT_MS, "drop_fraction": DROP_LIMIT},
            "last_good": None if best is None else {
                "rate_hz": best["rate_hz"], "robots": best["robots"],
                "aggregate_answered_hz": best["aggregate_answered_hz"],
                "server_latency_ms": best["server_latency_ms"], "drop_fraction": best["drop_fraction"]},
            "stopped_by_generator": limited,
            "upper_bound_not_reached": bool(best is not None and best is steps[-1] and direction == 1)}


def restart_action(server: ServerProcess, before_s: float, after_s: float):
    def action() -> dict:
        time.sleep(before_s)
        t0, sigterm_wall = time.perf_counter(), time.time()
        stopped = server.stop()
        t_exit = time.perf_counter()
        ready_s = server.start()
        out = {"sigterm_wall": sigterm_wall, "sigterm_to_exit_s": t_exit - t0, "exit_code": stopped["exit_code"],
               "killed": stopped["killed"], "restart_to_ready_s": ready_s,
               "sigterm_to_ready_s": time.perf_counter() - t0}
        time.sleep(after_s)
        return out
    return action


def probe_version(server: ServerProcess, key: str, map_version: int = 0) -> int:
    """The map version a new session gets (a stream opened and closed without frames)."""
    from service.client import LocalizationClient

    with LocalizationClient(server.target, key) as client, \
            client.session("swap-probe", MAP, map_version=map_version, techniques=[TECH]) as s:
        return int(s.info["map_version"])


def swap_action(server: ServerProcess, data_dir: Path, refs, robot_key: str, operator_key: str, mode: str,
                before_s: float, after_s: float):
    def action() -> dict:
        import httpx

        from service.store import ModelsStore

        time.sleep(before_s)
        out: dict = {"mode": mode, "version_before": probe_version(server, robot_key)}
        t0 = time.perf_counter()
        store = ModelsStore(data_dir)
        info = store.create_version(MAP, refs, description="swap under load")
        out["new_version"] = info.version
        out["create_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        if mode == "http":
            with httpx.Client(base_url=server.http, headers={"authorization": f"Bearer {operator_key}"},
                              timeout=60.0) as http:
                r = http.post("/api/v1/jobs/train", json={"map": MAP, "version": info.version, "techniques": [TECH],
                                                          "params": SWAP_PARAMS})
                if r.status_code != 202:
                    out["error"] = f"POST /api/v1/jobs/train: {r.status_code} {r.text[:500]}"
                    return out
                job = r.json()
                while job["status"] in ("queued", "running"):
                    time.sleep(0.25)
                    job = http.get(f"/api/v1/jobs/{job['id']}").json()
                out["job"] = {"id": job["id"], "status": job["status"], "error": job.get("error")}
        else:
            store.train_version(MAP, info.version, techniques=(TECH,), params=SWAP_PARAMS)
        out["train_s"] = time.perf_counter() - t1
        # The swap follows the job's completion hook (http) or the server's version watcher (store).
        t2, version = time.perf_counter(), out["version_before"]
        wait = 20.0  # the server's version watcher looks every VPRLOC_VERSION_WATCH_S (5 s)
        while time.perf_counter() - t2 < wait:
            version = probe_version(server, robot_key)
            if version == info.version:
                break
            time.sleep(0.25)
        out["version_after"] = version
        out["picked_up"] = version == info.version
        out["pickup_s"] = time.perf_counter() - t2 if out["picked_up"] else None
        if not out["picked_up"]:
            try:
                out["explicit_version_opens"] = probe_version(server, robot_key, info.version) == info.version
            except Exception as exc:  # noqa: BLE001 - reported
                out["explicit_version_opens"] = f"{type(exc).__name__}: {exc}"
        out["swap_s"] = time.perf_counter() - t0
        time.sleep(after_s)
        return out
    return action


# -- per-frame cost (offline, in this process) ------------------------------------------------------
def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def frame_costs(data_dir: Path, version: int, jpegs: list[bytes], repeats: int, gray_frames: bool = False) -> dict:
    import cv2
    import torch

    from service.config import Settings
    from service.serving.frames import FrameInput, decode_frame
    from service.serving.sessions import SessionOptions, new_method
    from service.store import ModelsStore
    from service.vpr import _kernels

    torch.set_num_threads(1)  # as the server does
    store = ModelsStore(data_dir)
    tech = store.load_artifact(MAP, version, TECH)
    n = tech.n_places
    settings = Settings()
    jpeg = jpegs[0]
    buf = np.frombuffer(jpeg, np.uint8)
    need = tech.input_spec()  # the server decodes each frame as the technique declares it needs it
    gray = decode_frame(FrameInput(1, encoded=jpeg), settings.max_frame_bytes, settings.max_frame_pixels, need)
    encoded = tech.encode(gray)
    acc = tech.ensemble.int_logits_batch(encoded[None]).numpy()
    options = SessionOptions((TECH,), 0.0, "a_music").validate((TECH,))
    method = new_method(options, n)
    vectors = [tech.score(decode_frame(FrameInput(i, encoded=j), settings.max_frame_bytes, settings.max_frame_pixels,
                                       need)) for i, j in enumerate(jpegs)]
    for i in range(40):  # a full history before timing
        method.step({TECH: vectors[i % len(vectors)]})
    it = iter(range(10 ** 9))
    parts = {
        "decode (cv2.imdecode)": median_ms(lambda: cv2.imdecode(buf, cv2.IMREAD_UNCHANGED), repeats),
        "decode (server: checks + imdecode + gray)": median_ms(
            lambda: decode_frame(FrameInput(1, encoded=jpeg), settings.max_frame_bytes, settings.max_frame_pixels,
                                 need), repeats),
        "regions (technique.encode)": median_ms(lambda: tech.encode(gray), repeats),
        "nets (ensemble.logits: projection, codes, int8 W O)": median_ms(lambda: tech.ensemble.logits(encoded), repeats),
        "vote (softmax + top-K from the integer logits)": median_ms(
            lambda: _kernels.int_topk_vote_batch(acc, tech.ensemble.scale, tech.top_k, np.empty((1, n))), repeats),
        "nets + vote fused (technique.match, as served)": median_ms(lambda: tech.match(encoded), repeats),
        "session (A-MuSIC step)": median_ms(lambda: method.step({TECH: vectors[next(it) % len(vectors)]}), repeats),
        "score (technique.score, end to end)": median_ms(lambda: tech.score(gray), repeats),
    }
    parts["sum (server decode + regions + fused nets and vote + session)"] = (
        parts["decode (server: checks + imdecode + gray)"] + parts["regions (technique.encode)"]
        + parts["nets + vote fused (technique.match, as served)"] + parts["session (A-MuSIC step)"])
    return {"places": n, "jpeg_bytes": len(jpeg), "frame": f"{SIZE[0]}x{SIZE[1]} {'grayscale' if gray_frames else 'colour'} JPEG q90",
            "method": method.__class__.__name__, "repeats": repeats, "median_ms": parts,
            "cores": os.cpu_count(),
            "compute_bound_aggregate_hz": (os.cpu_count() or 1) * 1e3
            / parts["sum (server decode + regions + fused nets and vote + session)"]}


# -- output ----------------------------------------------------------------------------------------
def _f(v, fmt="{:.1f}") -> str:
    return "-" if v is None else fmt.format(v)


def print_phase(s: dict) -> None:
    lat, rtt, g = s["server_latency_ms"], s["rtt_ms"], s["generator"]
    c = s["checks"]
    print(f"\n== {s['phase']}: {s['robots']} robots x {s['rate_hz']:g} Hz "
          f"(target {s['target_aggregate_hz']:.0f} frames/s), {s['wall_s']:.1f} s")
    print(f"  frames      sent {s['sent']}, answered {s['answered']}, errors {s['frame_errors']}, "
          f"dropped {s['dropped_total']} (reported {s['dropped_reported']} + STALE answers {s['stale_answers']} "
          f"+ never answered {s['unanswered']})"
          f" = {_f(100 * s['drop_fraction'] if s['drop_fraction'] is not None else None, '{:.2f}')} %")
    print(f"  rate        sent {_f(s['aggregate_sent_hz'])}/s, answered {_f(s['aggregate_answered_hz'])}/s")
    print(f"  server lat  p50 {_f(lat['p50'], '{:.2f}')} ms, p90 {_f(lat['p90'], '{:.2f}')}, "
          f"p99 {_f(lat['p99'], '{:.2f}')}, max {_f(lat['max'])}")
    print(f"  round trip  p50 {_f(rtt['p50'], '{:.2f}')} ms, p90 {_f(rtt['p90'], '{:.2f}')}, "
          f"p99 {_f(rtt['p99'], '{:.2f}')}, max {_f(rtt['max'])}")
    print(f"  cpu         server {_f(s['server_cpu_cores'], '{:.2f}')} cores "
          f"({_f(s.get('server_cpu_ms_per_frame'), '{:.2f}')} ms per answered frame), generator "
          f"{_f(g['cpu_cores'], '{:.2f}')} cores; send lateness p99 {_f(g['send_lateness_ms']['p99'])} ms, "
          f"loop lag p99 {_f(g['loop_lag_ms']['p99'])} ms{' (GENERATOR-BOUND)' if g['bottleneck'] else ''}")
    print(f"  checks      duplicates {c['duplicates']}, out of order {c['out_of_order']}, gap mismatches "
          f"{c['gap_mismatches']}, unknown seq {c['unknown_seq']}, stream breaks {c['stream_breaks']} "
          f"{c['break_codes'] or ''}, open failures {c['open_failures'] or 0}"
          f"{', robot failures ' + str(c['robot_failures']) if c['robot_failures'] else ''}")
    for detail, n in c["unexpected_break_details"].items():
        print(f"  break       {n} x {detail}")
    print(f"  sessions    connects {s['connects']}, reconnects {s['reconnects']}, map versions {s['map_versions']}")
    if "resume" in s:
        r = s["resume"]
        print(f"  resume      {r['resumed']} resumed / {r['not_resumed']} not ({r['robots_reconnected']} robots), "
              f"counter mismatches {r['counter_mismatches']}, answers lost {r['answers_lost']}, outage p50 "
              f"{_f(r['outage_s']['p50'], '{:.2f}')} s max {_f(r['outage_s']['max'], '{:.2f}')} s, "
              f"sent-but-unanswered at the breaks {r['tail_unanswered_at_break']} (sent before SIGTERM: "
              f"{r.get('unanswered_sent_before_sigterm', '-')}), "
              f"frames not sent while disconnected {s['skipped_while_disconnected']}, server latency of the "
              f"first answer after a reconnect p50 {_f(r['first_answer_after_reconnect_ms']['p50'])} ms max "
              f"{_f(r['first_answer_after_reconnect_ms']['max'])} ms")
    if "action" in s:
        print(f"  action      {json.dumps(s['action'])}")
        return
    print(f"  verdict     {'sustainable' if s['sustainable'] else 'NOT sustainable'} "
          f"(p99 <= {P99_LIMIT_MS:g} ms, drops <= {100 * DROP_LIMIT:g} %, no stream break)")


def print_ramp_step(s: dict) -> None:
    lat = s["server_latency_ms"]
    print(f"  {s['robots']:3d} x {s['rate_hz']:6.2f} Hz  answered {_f(s['aggregate_answered_hz']):>6}/s  "
          f"p50 {_f(lat['p50'], '{:.2f}'):>6} ms  p99 {_f(lat['p99'], '{:.2f}'):>7} ms  rtt p99 "
          f"{_f(s['rtt_ms']['p99'], '{:.2f}'):>7} ms  dropped "
          f"{_f(100 * s['drop_fraction'] if s['drop_fraction'] is not None else None, '{:.2f}'):>5} %  "
          f"cpu server {_f(s['server_cpu_cores'], '{:.2f}')} generator {_f(s['generator']['cpu_cores'], '{:.2f}')}"
          f"  {'ok' if s['sustainable'] else 'FAIL'}{' GENERATOR-BOUND' if s['generator']['bottleneck'] else ''}",
          flush=True)


def print_ramp(r: dict) -> None:
    lg = r["last_good"]
    if lg is None:
        print("  highest sustainable aggregate rate: none of the steps")
    else:
        print(f"  highest sustainable aggregate rate: {lg['aggregate_answered_hz']:.0f} frames/s "
              f"({lg['robots']} robots x {lg['rate_hz']:g} Hz)"
              + (" -- the generator stopped the ramp" if r["stopped_by_generator"] else "")
              + (" -- a lower bound: the ramp ran out of steps" if r["upper_bound_not_reached"] else ""))


def print_costs(c: dict) -> None:
    print(f"\n== per-frame cost, offline, one thread, median of {c['repeats']} "
          f"({c['frame']}, {c['jpeg_bytes']} bytes, N = {c['places']}, session {c['method']})")
    for k, v in c["median_ms"].items():
        print(f"  {k:<55} {v:7.3f} ms")
    print(f"  => compute-bound ceiling on {c['cores']} cores: {c['compute_bound_aggregate_hz']:.0f} frames/s "
          f"(no gRPC, no Python serving overhead)")


def machine() -> dict:
    import grpc

    return {"cpu_count": os.cpu_count(), "loadavg": list(os.getloadavg()), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "python": platform.python_version(),
            "grpc": grpc.__version__}


def verdicts(result: dict) -> dict:
    out = {}
    st = result.get("steady")
    if st:
        lat = st["server_latency_ms"]
        out["steady_p50_le_10ms"] = lat["p50"] is not None and lat["p50"] <= 10.0
        out["steady_p99_le_50ms"] = lat["p99"] is not None and lat["p99"] <= 50.0
        out["steady_none_dropped"] = st["dropped_total"] == 0
        out["steady_generator_ok"] = not st["generator"]["bottleneck"]
    rs = result.get("restart")
    if rs:
        r, c = rs.get("resume", {}), rs["checks"]
        out["restart_every_robot_reconnected"] = r.get("robots_reconnected", 0) == rs["robots"]
        out["restart_all_resumed"] = bool(r) and r["not_resumed"] == 0
        out["restart_no_answer_lost"] = bool(r) and r["counter_mismatches"] == 0 and c["gap_mismatches"] == 0 \
            and c["duplicates"] == 0 and c["out_of_order"] == 0 and r.get("unanswered_sent_before_sigterm", 1) == 0
        out["restart_streams_ended_unavailable_only"] = set(c["break_codes"]) <= {"UNAVAILABLE"} \
            and not c["robot_failures"]
    sw = result.get("swap")
    if sw:
        c = sw["checks"]
        out["swap_no_stream_broke"] = c["stream_breaks"] == 0 and not c["robot_failures"]
        out["swap_exactly_one_answer_per_frame"] = c["duplicates"] == 0 and c["gap_mismatches"] == 0 \
            and c["out_of_order"] == 0 and sw["unanswered"] == 0
        out["swap_new_sessions_get_new_version"] = bool(sw.get("action", {}).get("picked_up"))
    return out


# -- main -------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=64, help="concurrent robot streams (default 64)")
    p.add_argument("--rate", type=float, default=5.0, help="frames per second per robot (default 5)")
    p.add_argument("--seconds", type=float, default=30.0, help="steady phase length (default 30)")
    p.add_argument("--places", type=int, default=1000, help="places in the map (default 1000)")
    p.add_argument("--gray", action="store_true", help="grayscale JPEG frames instead of colour")
    p.add_argument("--procs", type=int, default=1, help="load generator processes, one asyncio loop each")
    p.add_argument("--ramp", action=argparse.BooleanOptionalAction, default=True, help="find the sustainable rate")
    p.add_argument("--ramp-start", type=float, help="first ramp rate per robot (default --rate)")
    p.add_argument("--ramp-seconds", type=float, default=6.0, help="length of one ramp step (default 6)")
    p.add_argument("--ramp-steps", type=int, default=5, help="at most this many ramp steps (default 5)")
    p.add_argument("--restart", action=argparse.BooleanOptionalAction, default=True,
                   help="restart the server under load")
    p.add_argument("--swap", action=argparse.BooleanOptionalAction, default=True, help="swap the model under load")
    p.add_argument("--swap-mode", choices=["store", "http"], default="store",
                   help="train the new version directly in the data dir (default) or through the server's job API")
    p.add_argument("--cost-repeats", type=int, default=200)
    p.add_argument("--keep", action="store_true", help="keep the temporary data dir (and the server log)")
    p.add_argument("--json", type=Path, default=RESULTS / "serving_load.json")
    args = p.parse_args(argv)
    sys.stdout.reconfigure(line_buffering=True)

    result: dict = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                    "server_env": {k: v for k, v in os.environ.items() if k.startswith("VPRLOC_")},
                    "machine_before": machine()}
    tmp = Path(tempfile.mkdtemp(prefix="vprloc-load-"))
    data_dir = tmp / "data"
    server = ServerProcess(data_dir, free_port(), free_port(), tmp / "server.log")
    bench = None
    t_start = time.perf_counter()
    try:
        from service.store import ModelsStore

        print(f"setup: {args.places} reference frames {SIZE[0]}x{SIZE[1]}, map '{MAP}', data in {tmp}", flush=True)
        t0 = time.perf_counter()
        refs, jpegs = make_images(args.places, gray=args.gray)
        t1 = time.perf_counter()
        store = ModelsStore(data_dir)
        info = store.create_version(MAP, refs)
        t2 = time.perf_counter()
        store.train_version(MAP, info.version, techniques=(TECH,), params=TRAIN_PARAMS)
        t3 = time.perf_counter()
        robot_key = cli("keys", "create", "--scope", "robot", "--data-dir", str(data_dir)).strip().splitlines()[-1]
        operator_key = cli("keys", "create", "--scope", "operator", "--data-dir",
                           str(data_dir)).strip().splitlines()[-1]
        result["setup"] = {"images_s": t1 - t0, "create_s": t2 - t1, "train_s": t3 - t2,
                           "train_params": TRAIN_PARAMS, "jpeg_bytes_mean": float(np.mean([len(j) for j in jpegs]))}
        print(f"  images {t1 - t0:.1f} s, create {t2 - t1:.1f} s, train {t3 - t2:.1f} s", flush=True)

        result["costs"] = frame_costs(data_dir, info.version, jpegs, args.cost_repeats, args.gray)
        print_costs(result["costs"])

        ready_s = server.start()
        print(f"\nserver pid {server.proc.pid} ready in {ready_s:.1f} s (gRPC {server.target}, HTTP {server.http})")
        from service.client import LocalizationClient

        with LocalizationClient(server.target, robot_key) as client, \
                client.session("warmup", MAP, techniques=[TECH]) as s:  # load the map, compile the kernels
            for j in jpegs:
                s.localize(j)
        bench = Bench(args, server, robot_key, jpegs, tmp)

        steady = bench.phase("steady", args.rate, args.seconds)
        result["steady"] = steady
        print_phase(steady)
        if args.ramp:
            print(f"\n== ramp: rate per robot x1.25 per step until p99 > {P99_LIMIT_MS:g} ms or drops > "
                  f"{100 * DROP_LIMIT:g} % ({args.ramp_seconds:g} s per step)", flush=True)
            result["ramp"] = ramp(bench, args)
            print_ramp(result["ramp"])
        if args.restart:
            s = bench.phase("restart", args.rate, 0, reconnect=True, max_seconds=120,
                            during=restart_action(server, before_s=3.0, after_s=5.0))
            result["restart"] = s
            print_phase(s)
        if args.swap:
            s = bench.phase(f"swap ({args.swap_mode})", args.rate, 0, max_seconds=240,
                            during=swap_action(server, data_dir, refs, robot_key, operator_key, args.swap_mode,
                                               before_s=2.0, after_s=2.0))
            result["swap"] = s
            print_phase(s)
    finally:
        if bench is not None:
            bench.close()
        stopped = server.stop()
        log = server._log_text()
        lines = [ln for ln in log.splitlines() if "HTTP/1.1" not in ln]
        result["server_log_problems"] = [ln for ln in lines if any(
            w in ln for w in ('"level": "warning"', '"level": "error"', "Traceback", "Error"))][:50]
        result["server_log_tail"] = lines[-15:]
        result["server_final_stop"] = stopped
        if args.keep:
            print(f"\nkept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    result["machine_after"] = machine()
    result["total_s"] = time.perf_counter() - t_start
    result["verdicts"] = verdicts(result)
    print("\n== verdicts")
    for k, v in result["verdicts"].items():
        print(f"  {k:<45} {'yes' if v else 'NO'}")
    print(f"\ntotal {result['total_s']:.0f} s; load average before {result['machine_before']['loadavg']}, "
          f"after {result['machine_after']['loadavg']}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    tmp_json = args.json.with_suffix(".json.tmp")
    tmp_json.write_text(json.dumps(with_cpu(result), indent=1))
    tmp_json.replace(args.json)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
