"""Probe a real vprloc server with the error, bounds and read-only-database cases of issue 11 (items 6, 8).

Starts a server (gRPC + HTTP on free loopback ports, embedded job executor) on a synthetic map in a
temporary folder, sends each case as an attacker or a careless client would, and prints one line per
case: what was sent and what came back (status, a short detail, timings, bytes). ``--json FILE``
writes the same as JSON. Run it on two commits to compare them::

    .venv/bin/python scripts/security_probe.py --json /tmp/probe.json

Cases that need PostgreSQL (a database made read-only after the keys exist) are skipped when
127.0.0.1:5432 does not answer; the full-disk case needs a tmpfs mount (root) and is skipped otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import grpc  # noqa: E402
import httpx  # noqa: E402
from sqlalchemy import create_engine  # noqa: E402
from sqlalchemy.pool import NullPool  # noqa: E402

from service.client import LocalizationClient  # noqa: E402
from service.config import Settings  # noqa: E402
from service.db.engine import migrate  # noqa: E402
from service.store import ModelsStore  # noqa: E402
from service.vpr.datasets import synthetic_route  # noqa: E402
from tests.security.http_support import big_upload  # noqa: E402
from tests.support.server import RunningServer, encode_all  # noqa: E402

PG_ADMIN = os.environ.get("VPRLOC_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
RESULTS: list[dict] = []


def build_map(data_dir: Path, name: str, places: int, techniques) -> tuple[list, list]:
    """A trained map of a synthetic route (classical techniques only: seconds to fit)."""
    refs, queries = synthetic_route(places, seed=0)
    store = ModelsStore(data_dir)
    info = store.create_version(name, [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))])
    store.train_version(name, info.version, techniques=techniques, seed=0)
    return refs, queries


def record(case: str, sent: str, answer: str, **extra) -> None:
    RESULTS.append({"case": case, "sent": sent, "answer": answer, **extra})
    more = "".join(f"  {k}={v}" for k, v in extra.items())
    print(f"{case:<34} | {sent:<58} | {answer}{more}", flush=True)


def short(text: str, n: int = 150) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= n else text[: n - 3] + "..."


def http_answer(response: httpx.Response) -> str:
    try:
        body = response.json()
    except ValueError:
        body = response.text
    return f"{response.status_code} {short(json.dumps(body) if not isinstance(body, str) else body)}"


def grpc_open(target: str, key: str, **open_kw) -> str:
    with LocalizationClient(target, key) as client:
        try:
            with client.session(**open_kw) as session:
                return f"OK session {session.info['session_id']}"
        except grpc.RpcError as err:
            return f"{err.code().name} {short(err.details() or '')}"


def grpc_localize(target: str, key: str, frame: bytes, **open_kw) -> str:
    with LocalizationClient(target, key) as client:
        try:
            with client.session(**open_kw) as session:
                answer = session.localize(frame)
                return f"OK place {answer.get('place_index')}" if "error" not in answer else f"frame error {answer}"
        except grpc.RpcError as err:
            return f"{err.code().name} {short(err.details() or '')}"


def wait_job(http: httpx.Client, job_id: int, timeout: float = 300) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = http.get(f"/api/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.3)
    return job


def evaluation_case(http: httpx.Client, case: str, methods: str, queries, wait: bool, **form) -> None:
    t0 = time.perf_counter()
    data = {"map": "route", "methods": methods, "tolerance": "1", **form}
    response = http.post("/api/v1/evaluations", data=data,
                         files=[("files", (f"q{i:03d}.png", b, "image/png")) for i, b in enumerate(queries)])
    took = time.perf_counter() - t0
    sent = methods + (f" {form}" if form else "")
    if response.status_code == 202 and not wait:  # not run: it would hold the executor (e.g. 3000 nets)
        job_id = response.json()["job"]["id"]
        http.post(f"/api/v1/jobs/{job_id}/cancel")
        record(case, sent, f"202 accepted (job {job_id} queued; cancelled by the probe)", submit_s=round(took, 2))
    elif response.status_code == 202:
        job = wait_job(http, response.json()["job"]["id"])
        outcome = f"job {job['status']}"
        if job["status"] == "succeeded":
            doc = http.get(f"/api/v1/evaluations/{job['id']}").json()["results"]
            r1 = {m: round(v.get("recall_at_1", v.get("r_at_1", -1)), 3) for m, v in doc["methods"].items()}
            outcome += f" R@1 {r1}"
        else:
            outcome += f": {short(job['error'] or '', 120)}"
        record(case, sent, f"202 then {outcome}", submit_s=round(took, 2))
    else:
        record(case, sent, http_answer(response), submit_s=round(took, 2))


def readonly_postgres_case(tmp: Path, frame: bytes) -> None:
    try:
        admin = create_engine(PG_ADMIN, poolclass=NullPool, isolation_level="AUTOCOMMIT",
                              connect_args={"connect_timeout": 3})
        with admin.connect() as c:
            c.exec_driver_sql("SELECT 1")
    except Exception as err:  # noqa: BLE001
        record("read-only PostgreSQL", "-", f"skipped: {short(str(err), 80)}")
        return
    name = f"vprloc_probe_{os.getpid()}"
    with admin.connect() as c:
        c.exec_driver_sql(f'CREATE DATABASE "{name}"')
    url = PG_ADMIN.rsplit("/", 1)[0] + "/" + name
    try:
        migrate(url)
        data_dir = tmp / "pgdata"
        build_map(data_dir, "route", places=12, techniques=("hog", "sad"))
        with RunningServer(Settings(data_dir=data_dir, database_url=url)) as server:
            robot, reader = server.create_key("robot"), server.create_key("robot")
            with admin.connect() as c:
                c.exec_driver_sql(f'ALTER DATABASE "{name}" SET default_transaction_read_only = on')
                c.exec_driver_sql(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{name}'")
            answer = grpc_localize(server.grpc_target, robot, frame, robot_id="r1", map_id="route")
            record("read-only PostgreSQL: Localize", "stream 1 frame, key never used before", answer)
            with httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {reader}"}) as http:
                record("read-only PostgreSQL: GET /maps", "GET /api/v1/maps", http_answer(http.get("/api/v1/maps")))
    finally:
        with admin.connect() as c:
            c.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()


def full_disk_case(tmp: Path, frame: bytes) -> None:
    mount = tmp / "small_disk"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(mount)], capture_output=True).returncode:
        record("full disk (SQLite)", "-", "skipped: cannot mount a tmpfs (not root)")
        return
    try:
        url = f"sqlite:///{mount / 'vprloc.sqlite'}"
        migrate(url)
        data_dir = tmp / "fulldata"
        build_map(data_dir, "route", places=12, techniques=("hog", "sad"))
        with RunningServer(Settings(data_dir=data_dir, database_url=url)) as server:
            robot, reader = server.create_key("robot"), server.create_key("robot")
            engine = create_engine(url, poolclass=NullPool)
            with engine.connect() as c:
                c.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
            engine.dispose()
            subprocess.run(["dd", "if=/dev/zero", f"of={mount / 'filler'}", "bs=64k"], capture_output=True)
            answer = grpc_localize(server.grpc_target, robot, frame, robot_id="r1", map_id="route")
            record("full disk (SQLite): Localize", "stream 1 frame, key never used before", answer)
            with httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {reader}"}) as http:
                record("full disk (SQLite): GET /maps", "GET /api/v1/maps", http_answer(http.get("/api/v1/maps")))
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--big-mb", type=int, default=500)
    parser.add_argument("--skip-jobs", action="store_true", help="do not wait for evaluation jobs")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        data_dir = tmp / "data"
        refs, queries = build_map(data_dir, "route", places=20, techniques=("hog", "sad"))
        build_map(data_dir, "broken", places=12, techniques=("hog",))
        tensors = next((data_dir / "maps" / "broken" / "v1" / "artifacts").glob("hog.safetensors"))
        blob = bytearray(tensors.read_bytes())
        blob[-64:] = bytes(b ^ 0xFF for b in blob[-64:])
        tensors.write_bytes(bytes(blob))
        query_bytes = encode_all(queries, ".png")
        os.environ.setdefault("VPRLOC_JOBS_POLL_S", "0.2")
        datasets = tmp / "datasets"
        (datasets / "q").mkdir(parents=True)
        for i, b in enumerate(query_bytes):
            (datasets / "q" / f"{i:03d}.png").write_bytes(b)
        os.environ["VPRLOC_DATASET_ROOTS"] = str(datasets)
        with RunningServer(Settings(data_dir=data_dir)) as server:
            robot, operator, admin = (server.create_key(s) for s in ("robot", "operator", "admin"))
            target = server.grpc_target
            print(f"{'case':<34} | {'sent':<58} | answer")
            record("corrupted model file: Localize", "OpenSession map_id=broken",
                   grpc_open(target, robot, robot_id="r1", map_id="broken"))
            with httpx.Client(base_url=server.http_url, timeout=300) as anon, \
                    httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {robot}"},
                                 timeout=300) as robot_http, \
                    httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {operator}"},
                                 timeout=300) as http, \
                    httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {admin}"},
                                 timeout=300) as admin_http:
                maps = robot_http.get("/api/v1/health/maps").json()
                record("corrupted model file: health", "GET /api/v1/health/maps (robot key)",
                       short(json.dumps(maps["maps"].get("broken"))))
                for path in ("/etc", str(datasets / ".." / ".." / ".."), "relative/dir", str(datasets / "q")):
                    try:
                        response = admin_http.post("/api/v1/evaluations", data={
                            "map": "route", "methods": "hog", "query_path": path, "tolerance": "1"})
                        answer = http_answer(response)
                    except httpx.HTTPError as err:
                        answer = f"{type(err).__name__}: {err}"
                    record("query_path (admin)", f"query_path={short(path, 40)}", answer)
                for body in ({"drosonet": {"n_nets": 3000}}, {"hog": {"cells": 8}}, {"sad": {"bogus": 1}}):
                    method = next(iter(body))
                    evaluation_case(http, "technique_params (evaluation)", method, query_bytes, wait=False,
                                    technique_params=json.dumps(body))
                for methods in ("sic(hog;k=100000000)", "a_music(hog,sad;budget_ms=-5)", "a_music(hog,sad;e=-1)",
                                "sic(hog;f=100000000)", "seqslam(hog;ds=100000)", "mpf(hog,sad;seq_len=10000000)",
                                "sic(hog;reliable_threshold=nan)"):
                    evaluation_case(http, "sequence parameters", methods, query_bytes, wait=not args.skip_jobs)
                size = args.big_mb << 20
                for chunked, reads, headers, who in (
                        (False, True, {}, "no key"), (True, True, {}, "no key"),
                        (False, False, {}, "no key, client never reads"),
                        (True, False, {}, "no key, client never reads"),
                        (False, True, {"Authorization": "Bearer vprloc_" + "A" * 43}, "wrong key"),
                        (False, True, {"Authorization": f"Bearer {robot}"}, "robot key")):
                    t0 = time.perf_counter()
                    result = big_upload(server.http_url, size, headers=headers, chunked=chunked,
                                        read_while_sending=reads)
                    record("big upload", f"{size >> 20} MB {'chunked' if chunked else 'Content-Length'}, {who}",
                           short(result.head.splitlines()[0], 40), sent_mb=round(result.sent / 2**20, 1),
                           seconds=round(time.perf_counter() - t0, 2))
                signin = anon.post("/ui/signin", content=b"key=" + b"A" * (64 << 20),
                                   headers={"content-type": "application/x-www-form-urlencoded"})
                record("dashboard sign-in, 64 MB form", "POST /ui/signin 64 MB body", http_answer(signin))
            long_name = "m" * 10_000
            record("10k-char map_id over gRPC", "OpenSession map_id='m'*10000",
                   grpc_open(target, robot, robot_id="r1", map_id=long_name))
            record("10k-char robot_id over gRPC", "OpenSession robot_id='r'*10000",
                   grpc_open(target, robot, robot_id="r" * 10_000, map_id="route"))
            record("100k-char method over gRPC", "OpenSession method='sic(hog;k=1)'+' '*100000",
                   grpc_open(target, robot, robot_id="r2", map_id="route", method="x" * 100_000))
        readonly_postgres_case(tmp, query_bytes[3])
        full_disk_case(tmp, query_bytes[3])
    if args.json:
        args.json.write_text(json.dumps(RESULTS, indent=1))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
