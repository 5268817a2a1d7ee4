"""Issue 22, cases 3, 4, 5, 7 and 8, before/after in one run: a real ``vprloc serve`` of each tree
(``--before``: a worktree with its own venv; after: this one): per tree one server and data dir for
cases 3 to 7, run one after the other, and one for case 8 (PostgreSQL behind a proxy).

In every case key B's robot (the *victim*) streams an ordinary frame after frame on its own stream
while the attack runs, and one legitimate call is timed during the attack. Measured per case:

- **peak RSS**: the largest ``VmRSS`` of the server process during the case, minus its value before;
- **victim gap**: the longest time the victim robot waited between two answers during the attack;
- **time to answer**: the legitimate call made during the attack (its outcome beside it);
- case-specific: the server's open file descriptors (7), its log growth (7), what leaked (5).

Cases:

- ``squat`` (3): key C opens robot ``fleet-7`` first and keeps streaming on it; then key A, the
  robot's owner, opens ``fleet-7`` and sends a frame (the timed call).
- ``flood`` (4): 600 ``Health.Watch`` streams without a key are held; then a ``LocalizeOnce`` of key A.
- ``leaks`` (5): an undecodable ``LocalizeOnce`` (the timed call: its code and whether the details
  name protobuf's exception), opening a map whose model file is damaged (do the details carry a
  server path or the parser's text?).
- ``slowloris`` (7): 3000 HTTP connections sending a request line and then a header byte every few
  seconds; then a ``GET /api/v1/health/live`` (the timed call) and a frame of key A.
- ``hung-db`` (8): the server on PostgreSQL behind a TCP proxy; the proxy hangs (forwarding stopped,
  connections kept); then a ``LocalizeOnce`` of a key never used before (the timed call, client
  deadline 40 s); the victim's key is cached.

Usage::

    nice -n 10 python benchmarks/hostile_probe.py --before /work/before
    python benchmarks/hostile_probe.py --before /work/before --cases squat flood

Writes ``benchmarks/results/hostile_probe.json`` and prints the before/after table.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import grpc  # noqa: E402

from benchmarks.cpu_record import cpu_line, with_cpu  # noqa: E402
from service.client import LocalizationClient  # noqa: E402
from tests.support.tcp_proxy import TcpProxy  # noqa: E402

MAP = "route"
CASES = ("squat", "flood", "leaks", "slowloris", "hung-db")
GARBAGE = b"\x0a\xff\xff\xff\xff\x0f\x01\x02"
#: Run by each tree's own python in its own checkout: a map, a damaged map, keys; prints the keys.
SETUP = r"""
import sys, json
from pathlib import Path
import cv2
from service.auth import KeyStore
from service.db.engine import default_database_url, make_engine, migrate, session_factory
from tests.security.support import make_map
d = Path(sys.argv[1]); url = sys.argv[2] if len(sys.argv) > 2 and sys.argv[2] else default_database_url(d)
queries = make_map(d, places=20)
if "sqlite" in url:
    from service.store import ModelsStore
    from service.vpr.datasets import synthetic_route
    refs, _ = synthetic_route(8, seed=1)
    store = ModelsStore(d)
    files = [(f"p{i}.png", cv2.imencode(".png", r)[1].tobytes()) for i, r in enumerate(refs)]
    info = store.create_version("broken", files)
    store.train_version("broken", info.version, techniques=("hog",))
    for f in (d / "maps" / "broken").rglob("*.safetensors"):
        f.write_bytes(f.read_bytes()[:1000])
migrate(url)
engine = make_engine(url)
ks = KeyStore(session_factory(engine))
keys = {n: ks.create("robot", n)[0] for n in ("a", "b", "c", "fresh")}
engine.dispose()
cv2.imwrite(str(d / "good.jpg"), queries[3])
print(json.dumps(keys))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tree_python(tree: Path) -> str:
    """The tree's own venv; a checkout without one (a plain worktree of this tree) runs on this python,
    from its own folder (``-m`` and ``-c`` put the working directory first on the path)."""
    venv = tree / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def status_kb(pid: int, field: str) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


class Server:
    def __init__(self, tree: Path, data_dir: Path, log: Path, database_url: str | None = None):
        self.grpc_port, self.http_port = free_port(), free_port()
        args = [tree_python(tree), "-m", "service.cli", "serve", "--data-dir", str(data_dir), "--grpc-port",
                str(self.grpc_port), "--http-port", str(self.http_port)]
        if database_url:
            args += ["--database-url", database_url]
        self.log = log
        self.proc = subprocess.Popen(args, cwd=tree, stdout=subprocess.PIPE, stderr=open(log, "w"), text=True,
                                     env={**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
                                          "VPRLOC_JOBS_EMBEDDED": "0"})
        for line in self.proc.stdout:  # type: ignore[union-attr]
            if line.startswith("vprloc serving"):
                break
        else:
            raise RuntimeError(f"server of {tree} exited {self.proc.wait()}: {log.read_text()[-500:]}")
        threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True).start()  # type: ignore
        self.target = f"127.0.0.1:{self.grpc_port}"

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)


class Victim:
    """Key B's robot streaming the good frame, answer after answer, and the server's peak RSS."""

    def __init__(self, server: Server, key: str, good: bytes):
        self.server, self.key, self.good = server, key, good
        self.times: list[float] = []
        self.errors: list[str] = []
        self.stop = threading.Event()
        self.peak = status_kb(server.proc.pid, "VmRSS")
        self.base = self.peak
        self.peak_fds = fds(server.proc.pid)
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.sampler = threading.Thread(target=self._sample, daemon=True)

    def _sample(self) -> None:
        while not self.stop.is_set():
            self.peak = max(self.peak, status_kb(self.server.proc.pid, "VmRSS"))
            self.peak_fds = max(self.peak_fds, fds(self.server.proc.pid))
            time.sleep(0.05)

    def _run(self) -> None:
        try:
            with LocalizationClient(self.server.target, self.key) as c, c.session("victim", MAP) as s:
                while not self.stop.is_set():
                    answer = s.localize(self.good)
                    self.times.append(time.perf_counter())
                    if "error" in answer:
                        self.errors.append(answer["error"])
        except grpc.RpcError as err:
            self.errors.append(f"stream {err.code().name}")

    def start(self) -> Victim:
        self.sampler.start()
        self.thread.start()
        deadline = time.monotonic() + 120
        while len(self.times) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        self.t_attack = time.perf_counter()
        return self

    def finish(self) -> dict:
        t_end = time.perf_counter()
        self.stop.set()
        self.thread.join(60)
        self.sampler.join(5)
        times = [t for t in self.times if t >= self.t_attack] + [t_end]
        prev = max([t for t in self.times if t < self.t_attack], default=self.t_attack)
        gaps = [b - a for a, b in zip([prev, *times[:-1]], times)]
        return {"peak_rss_growth_mb": round((self.peak - self.base) / 1024, 1),
                "victim_longest_gap_s": round(max(gaps), 3), "victim_answers": len(times) - 1,
                "victim_errors": sorted(set(self.errors)), "peak_fds": self.peak_fds}


def timed(call) -> tuple[float, str, str]:
    """(seconds, outcome, details) of one call."""
    t0 = time.perf_counter()
    try:
        got = call()
        outcome = got.get("error", "match") if isinstance(got, dict) else "OK"
        details = ""
    except grpc.RpcError as err:
        outcome, details = err.code().name, err.details() or ""
    except Exception as exc:  # noqa: BLE001 - an HTTP failure is an outcome too
        outcome, details = type(exc).__name__, str(exc)[:200]
    return round(time.perf_counter() - t0, 3), outcome, details[:300]


def attack_squat(server, keys, good, data_dir):
    squatting = threading.Event()
    stop = threading.Event()

    def squatter():
        with LocalizationClient(server.target, keys["c"]) as c, c.session("fleet-7", MAP) as s:
            s.localize(good)
            squatting.set()
            while not stop.is_set():
                s.localize(good)
                time.sleep(0.2)
    t = threading.Thread(target=squatter, daemon=True)
    t.start()
    squatting.wait(60)

    def owner():
        with LocalizationClient(server.target, keys["a"]) as c, c.session("fleet-7", MAP) as s:
            return s.localize(good)
    result = timed(owner)
    stop.set()
    t.join(30)
    return result, {}


def attack_flood(server, keys, good, data_dir):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    # 8 connections of 75 streams: one HTTP/2 connection would queue most streams on the client side
    channels = [grpc.insecure_channel(server.target, options=[("grpc.use_local_subchannel_pool", 1)])
                for _ in range(8)]
    watches = [health_pb2_grpc.HealthStub(ch).Watch(health_pb2.HealthCheckRequest(service=""))
               for ch in channels for _ in range(75)]
    time.sleep(5)  # the flood is in place
    with LocalizationClient(server.target, keys["a"]) as c:
        result = timed(lambda: c.localize_once("once", MAP, good))
    refused = sum(1 for w in watches if w.done() and w.code() == grpc.StatusCode.RESOURCE_EXHAUSTED)
    for w in watches:
        w.cancel()
    for ch in channels:
        ch.close()
    return result, {"watches_refused": refused}


def attack_leaks(server, keys, good, data_dir):
    channel = grpc.insecure_channel(server.target)
    call = channel.unary_unary("/vprloc.v1.Localization/LocalizeOnce", request_serializer=None,
                               response_deserializer=None)
    meta = (("authorization", f"Bearer {keys['a']}"),)

    def undecodable():
        return call(GARBAGE, metadata=meta, timeout=30)
    log0 = server.log.stat().st_size
    result = timed(undecodable)
    for _ in range(299):  # fuzzing from one key: does the log take a traceback per message?
        try:
            call(GARBAGE, metadata=meta, timeout=30)
        except grpc.RpcError:
            pass
    channel.close()
    time.sleep(1)
    fuzz_log = server.log.read_bytes()[log0:].decode(errors="replace")
    with LocalizationClient(server.target, keys["a"]) as c:
        _, code, details = timed(lambda: c.session("r", "broken").__enter__())
    leaked = {"undecodable_details_name_decodeerror": "DecodeError" in result[2],
              "fuzz_300_log_kb": round(len(fuzz_log) / 1024, 1), "fuzz_300_tracebacks": fuzz_log.count("Traceback"),
              "damaged_model_code": code, "damaged_model_details": details,
              "damaged_model_shows_server_text": any(w in details for w in (str(data_dir), "safetensors", "bytes"))}
    return result, leaked


def attack_slowloris(server, keys, good, data_dir):
    socks, stop, refused = [], threading.Event(), 0
    for _ in range(3000):
        try:
            s = socket.create_connection(("127.0.0.1", server.http_port), timeout=5)
            s.sendall(b"GET /api/v1/health/live HTTP/1.1\r\nHost: x\r\nX-Slow: ")
            socks.append(s)
        except OSError:
            refused += 1

    def drip():
        while not stop.is_set():
            for s in socks:
                try:
                    s.send(b"a")
                except OSError:
                    pass
            stop.wait(3)
    t = threading.Thread(target=drip, daemon=True)
    t.start()
    import httpx

    log0 = server.log.stat().st_size
    attempts = [0]

    def get_until_answered():  # a client retrying as a browser or load balancer does, until it is served
        deadline = time.monotonic() + 90
        while True:
            attempts[0] += 1
            try:
                response = httpx.get(f"http://127.0.0.1:{server.http_port}/api/v1/health/live", timeout=60)
                return {"error": f"HTTP {response.status_code}"} if response.status_code != 200 else {}
            except httpx.TransportError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
    result = timed(get_until_answered)
    result = (result[0], "HTTP 200" if result[1] == "match" else result[1], result[2])
    with LocalizationClient(server.target, keys["a"]) as c:
        frame = timed(lambda: c.localize_once("once", MAP, good))
    stop.set()
    t.join(10)
    extra = {"slow_connections_opened": len(socks), "slow_connections_refused": refused,
             "frame_during": frame[:2], "http_attempts": attempts[0],
             "server_fds_now": fds(server.proc.pid),
             "log_growth_kb": round((server.log.stat().st_size - log0) / 1024, 1)}
    for s in socks:
        s.close()
    return result, extra


def attack_hung_db(server, keys, good, data_dir, proxy=None):
    proxy.freeze()
    try:
        with LocalizationClient(server.target, keys["fresh"]) as c:
            result = timed(lambda: c.stub.LocalizeOnce(_once_request(good), metadata=c.metadata, timeout=40)
                           and {"ok": 1})
    finally:
        proxy.thaw()
    return result, {}


def _once_request(good: bytes):
    from service.client import encode_frame
    from service.rpc.gen.vprloc.v1 import localization_pb2 as pb

    return pb.LocalizeOnceRequest(open=pb.OpenSession(robot_id="fresh", map_id=MAP), frame=encode_frame(good, 1))


def postgres_database() -> tuple[str, str] | None:
    """(URL of a new database, its name) on the local PostgreSQL, or None."""
    import secrets

    from sqlalchemy import create_engine
    from sqlalchemy.pool import NullPool

    for admin in ("postgresql+psycopg://postgres@127.0.0.1:5432/test", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"):
        try:
            engine = create_engine(admin, poolclass=NullPool, isolation_level="AUTOCOMMIT")
            name = f"vprloc_probe_{secrets.token_hex(4)}"
            with engine.connect() as c:
                c.exec_driver_sql(f'CREATE DATABASE "{name}"')
            engine.dispose()
            return admin.rsplit("/", 1)[0] + f"/{name}", admin
        except Exception:  # noqa: BLE001 - try the next admin URL
            continue
    return None


def drop_database(url: str, admin: str) -> None:
    from sqlalchemy import create_engine
    from sqlalchemy.pool import NullPool

    engine = create_engine(admin, poolclass=NullPool, isolation_level="AUTOCOMMIT")
    with engine.connect() as c:
        c.exec_driver_sql(f'DROP DATABASE IF EXISTS "{url.rsplit("/", 1)[1]}" WITH (FORCE)')
    engine.dispose()


def run_cases(tree: Path, cases: list[str]) -> list[dict]:
    """The cases on one server of ``tree`` (one data dir and set of keys), one after the other: the
    victim's stream and the peak RSS are taken afresh for each case. ``hung-db`` needs a server of its
    own (PostgreSQL behind the proxy): give it alone."""
    with tempfile.TemporaryDirectory(prefix="hostile-probe-") as tmp:
        d = Path(tmp)
        db, proxy = None, None
        if "hung-db" in cases:
            db = postgres_database()
            if db is None:
                return [{"case": "hung-db", "skipped": "no PostgreSQL at 127.0.0.1:5432"}]
        try:
            out = subprocess.run([tree_python(tree), "-c", SETUP, str(d), db[0] if db else ""], cwd=tree,
                                 check=True, capture_output=True, text=True,
                                 env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})
            keys = json.loads(out.stdout.strip().splitlines()[-1])
            good = (d / "good.jpg").read_bytes()
            url = None
            if db:
                from sqlalchemy.engine import make_url

                proxy = TcpProxy("127.0.0.1", 5432)
                url = make_url(db[0]).set(port=proxy.port).render_as_string(hide_password=False)
            server = Server(tree, d, d / "server.log", url)
            rows = []
            try:
                with LocalizationClient(server.target, keys["a"]) as c:  # warm the map and key A
                    c.localize_once("warm", MAP, good)
                for case in cases:
                    victim = Victim(server, keys["b"], good).start()
                    attack = {"squat": attack_squat, "flood": attack_flood, "leaks": attack_leaks,
                              "slowloris": attack_slowloris, "hung-db": attack_hung_db}[case]
                    kwargs = {"proxy": proxy} if case == "hung-db" else {}
                    (seconds, outcome, details), extra = attack(server, keys, good, d, **kwargs)
                    rows.append({"case": case, **victim.finish(), "time_to_answer_s": seconds, "outcome": outcome,
                                 "details": details, **extra, "load_avg": [round(x, 2) for x in os.getloadavg()]})
                    print(json.dumps({"tree": str(tree), **rows[-1]}), flush=True)
                    time.sleep(12 if case == "slowloris" else 1)  # the slow connections are cut meanwhile
            finally:
                server.stop()
            return rows
        finally:
            if proxy is not None:
                proxy.close()
            if db:
                drop_database(*db)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--before", type=Path, required=True, help="worktree of the before commit (its .venv)")
    parser.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "hostile_probe.json")
    args = parser.parse_args()
    trees = {"before": args.before.resolve(), "after": REPO}
    commits = {name: subprocess.run(["git", "-C", str(t), "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True).stdout.strip() for name, t in trees.items()}
    print(cpu_line(), flush=True)
    rows = []
    groups = [[c for c in args.cases if c != "hung-db"], [c for c in args.cases if c == "hung-db"]]
    for group in [g for g in groups if g]:
        for name, tree in trees.items():  # interleaved: the machine's load falls on both trees
            rows += [{"tree": name, "commit": commits[name], **row} for row in run_cases(tree, group)]
    rows.sort(key=lambda r: (CASES.index(r["case"]), r["tree"] != "before"))
    print(f"\n{'case':<10} {'tree':<7} {'peak RSS +MB':>12} {'victim gap s':>12} {'answer s':>9}  outcome")
    for r in rows:
        if "skipped" in r:
            print(f"{r['case']:<10} {r['tree']:<7} skipped: {r['skipped']}")
            continue
        print(f"{r['case']:<10} {r['tree']:<7} {r['peak_rss_growth_mb']:>12} {r['victim_longest_gap_s']:>12} "
              f"{r['time_to_answer_s']:>9}  {r['outcome']}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(with_cpu({"command": " ".join(sys.argv), "rows": rows}), indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
