"""Pieces of the security tests: real certificates (trustme), a tiny trained map, `vprloc serve` processes."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import trustme

from service.vpr.datasets import synthetic_route
from tests.support.server import encode_all
from tests.support.waits import wait_for

VPRLOC = [sys.executable, "-m", "service.cli"]
MAP = "route"


@dataclass
class Certs:
    """PEM files of a server CA with a certificate for 127.0.0.1/localhost, and of a separate client CA
    with one robot certificate (plus a robot certificate from a CA the server does not trust)."""

    ca: Path
    cert: Path
    key: Path
    client_ca: Path
    client_cert: Path
    client_key: Path
    stranger_cert: Path
    stranger_key: Path
    ca_obj: trustme.CA


def make_certs(folder: Path) -> Certs:
    folder.mkdir(parents=True, exist_ok=True)
    ca = trustme.CA()
    server = ca.issue_cert("127.0.0.1", "localhost")
    client_ca = trustme.CA()
    robot = client_ca.issue_cert("robot-1.fleet.example")
    stranger = trustme.CA().issue_cert("robot-1.fleet.example")
    paths = {name: folder / f"{name}.pem" for name in
             ("ca", "cert", "key", "client_ca", "client_cert", "client_key", "stranger_cert", "stranger_key")}
    ca.cert_pem.write_to_path(paths["ca"])
    server.cert_chain_pems[0].write_to_path(paths["cert"])
    server.private_key_pem.write_to_path(paths["key"])
    client_ca.cert_pem.write_to_path(paths["client_ca"])
    robot.cert_chain_pems[0].write_to_path(paths["client_cert"])
    robot.private_key_pem.write_to_path(paths["client_key"])
    stranger.cert_chain_pems[0].write_to_path(paths["stranger_cert"])
    stranger.private_key_pem.write_to_path(paths["stranger_key"])
    return Certs(**paths, ca_obj=ca)


def make_map(data_dir: Path, places: int = 30) -> list:
    """A trained map ``route`` (hog + sad: no training, seconds) in ``data_dir``; returns the query images."""
    from service.store import ModelsStore

    refs, queries = synthetic_route(places, seed=0)
    store = ModelsStore(data_dir)
    info = store.create_version(MAP, [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))])
    store.train_version(MAP, info.version, techniques=("hog", "sad"))
    return queries


def make_key(data_dir: Path, scope: str = "robot") -> str:
    """An API key in the data dir's (migrated) SQLite database, as `vprloc keys create` makes it."""
    from service.auth import KeyStore
    from service.db.engine import default_database_url, make_engine, migrate, session_factory

    url = default_database_url(data_dir)
    migrate(url)
    engine = make_engine(url)
    try:
        key, _ = KeyStore(session_factory(engine)).create(scope, f"test {scope}")
    finally:
        engine.dispose()
    return key


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
        return True


def run_cli(*args, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*VPRLOC, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})


def run_cli_here(capfd, monkeypatch, *args, env: dict | None = None) -> subprocess.CompletedProcess:
    """``vprloc ARGS`` in this process with ``env`` added (each subprocess would pay the torch import):
    its exit code and what it wrote to file descriptors 1 and 2 (capfd: C-level output such as
    gRPC's own logging is counted too), as a CompletedProcess."""
    from tests.support.cli import run_cli as run_main

    capfd.readouterr()  # only this command's output
    with monkeypatch.context() as mp:
        for name, value in (env or {}).items():
            mp.setenv(name, value)
        code, out, err = run_main(capfd, *args)
    return subprocess.CompletedProcess(["vprloc", *map(str, args)], code, out, err)


class Served:
    """A `vprloc serve` process; its output is collected by a thread, ``wait_ready`` waits for the
    ready line (or the process's end)."""

    def __init__(self, *args, env: dict | None = None):
        self.args = [*VPRLOC, "serve", *map(str, args)]
        self.started_at = time.monotonic()
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env={**os.environ, **(env or {})})
        self.stdout: list[str] = []
        self.stderr: list[str] = []
        self.ready = threading.Event()
        self._readers = [threading.Thread(target=self._read, args=(self.proc.stdout, self.stdout), daemon=True),
                         threading.Thread(target=self._read, args=(self.proc.stderr, self.stderr), daemon=True)]
        for reader in self._readers:
            reader.start()

    def _read(self, stream, into: list[str]) -> None:
        for line in stream:
            into.append(line.rstrip("\n"))
            if line.startswith("vprloc serving"):
                self.ready.set()

    def wait_ready(self) -> "Served":
        """The event: its ready line; fails when it exits, or prints nothing for the patience."""
        def up():
            if self.proc.poll() is not None and not self.ready.is_set():
                for reader in self._readers:
                    reader.join(5)
                raise AssertionError(f"vprloc serve exited {self.proc.returncode}: {self.stderr[-5:]}")
            return self.ready.wait(0.1)

        wait_for(up, f"vprloc serve not ready: {self.stderr[-5:]}", progress=lambda: len(self.stderr), interval=0)
        return self

    def wait_exit(self, timeout: float = 120) -> tuple[int, float]:
        """(exit status, seconds from the start of the process to its end)."""
        rc = self.proc.wait(timeout)
        elapsed = time.monotonic() - self.started_at
        for reader in self._readers:
            reader.join(5)
        return rc, elapsed

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
