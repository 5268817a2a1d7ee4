"""Shared pieces of the HTTP API tests: a real server on a migrated database, tiny synthetic routes."""
from __future__ import annotations

import io
import struct
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from service.config import Settings
from service.db.engine import migrate
from service.vpr.datasets import synthetic_route
from tests.support.server import RunningServer, encode_all
from tests.support.waits import wait_for

#: Fast training of the tests' tiny maps (the real defaults take minutes).
FAST = {"region_drosonet": {"epochs": 5, "lr": 1e-2, "batch_size": 16}}
#: Executor and upload settings of the test servers: quick polls and heartbeats, small limits.
TEST_ENV = {
    "VPRLOC_JOBS_POLL_S": "0.2",
    "VPRLOC_JOBS_HEARTBEAT_S": "0.5",
    "VPRLOC_JOBS_STALE_S": "6",
    "VPRLOC_JOBS_CANCEL_GRACE_S": "3",
    "VPRLOC_JOBS_PROGRESS_INTERVAL_S": "0.2",
    "VPRLOC_UPLOAD_MAX_BODY_BYTES": str(4 << 20),
    "VPRLOC_UPLOAD_MAX_IMAGES": "200",
    "VPRLOC_UPLOAD_MAX_UNCOMPRESSED_BYTES": str(16 << 20),
}


@contextmanager
def api_server(data_dir: Path, database_url: str, monkeypatch: pytest.MonkeyPatch) -> Iterator[RunningServer]:
    """A running server (HTTP + gRPC + embedded executor) on ``database_url``, migrated first."""
    for name, value in TEST_ENV.items():
        monkeypatch.setenv(name, value)
    migrate(database_url)
    with RunningServer(Settings(data_dir=data_dir, database_url=database_url)) as server:
        yield server


@contextmanager
def module_api_server(folder: Path) -> Iterator[RunningServer]:
    """:func:`api_server` for a module-scoped fixture (no per-test ``monkeypatch``): the test settings for
    its lifetime, a SQLite database in ``folder`` (e.g. ``tmp_path_factory.mktemp(...)``), data in
    ``folder / "data"``. For tests that leave nothing behind (refusals) or use names of their own."""
    with pytest.MonkeyPatch.context() as patch:
        with api_server(folder / "data", f"sqlite:///{folder / 'vprloc.sqlite'}", patch) as server:
            yield server


def client(server: RunningServer, scope: str | None = "operator") -> httpx.Client:
    """An httpx client of the server with a fresh key of ``scope`` (None: no key)."""
    headers = {"authorization": f"Bearer {server.create_key(scope)}"} if scope else {}
    return httpx.Client(base_url=server.http_url, headers=headers, timeout=60)


def route(places: int = 20, seed: int = 0) -> tuple[list[tuple[str, bytes]], list[tuple[str, bytes]], list, list]:
    """(reference files, query files, reference arrays, query arrays) of a synthetic route."""
    refs, queries = synthetic_route(places, seed=seed)
    ref_files = [(f"ref{i:04d}.png", data) for i, data in enumerate(encode_all(refs))]
    query_files = [(f"q{i:04d}.png", data) for i, data in enumerate(encode_all(queries))]
    return ref_files, query_files, refs, queries


def as_parts(files: list[tuple[str, bytes]], field: str = "files") -> list[tuple[str, tuple[str, bytes, str]]]:
    return [(field, (name, data, "image/png")) for name, data in files]


def zip_of(entries: list[tuple[str, bytes]], compression: int = zipfile.ZIP_STORED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=compression) as archive:
        for name, data in entries:
            archive.writestr(name, data)
    return buffer.getvalue()


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose IHDR declares ``width x height`` (8-bit RGB) but carries no pixel data."""
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


def wait_job(http: httpx.Client, job_id: int, timeout: float | None = None,
             until: tuple[str, ...] = ("succeeded", "failed", "cancelled")) -> tuple[dict, list[dict]]:
    """Poll a job until its status is in ``until`` (the event); returns (last state, every state seen).

    A slow job is waited for as long as its state moves (status, stage, message, progress); ``timeout``,
    if given, is the patience without any change (default VPRLOC_TEST_PATIENCE_S)."""
    seen: list[dict] = []

    def reached():
        job = http.get(f"/api/v1/jobs/{job_id}", timeout=60).json()
        seen.append(job)
        return job["status"] in until

    def moved():
        job = seen[-1] if seen else {}
        return tuple(job.get(k) for k in ("status", "attempts", "stage", "message", "progress"))

    wait_for(reached, f"job {job_id} never reached {'/'.join(until)}", progress=moved, patience=timeout,
             interval=0.2)
    return seen[-1], seen


def upload(http: httpx.Client, name: str, files: list[tuple[str, bytes]]) -> dict:
    response = http.post(f"/api/v1/maps/{name}/versions", files={"archive": ("refs.zip", zip_of(files), "application/zip")})
    assert response.status_code == 201, response.text
    return response.json()


def train(http: httpx.Client, name: str, version: int | None = None, techniques=("region_drosonet", "hog"),
          params=None, **extra) -> dict:
    body = {"map": name, "version": version, "techniques": list(techniques), "params": FAST if params is None else params}
    body.update(extra)
    response = http.post("/api/v1/jobs/train", json=body)
    assert response.status_code == 202, response.text
    return response.json()
