"""Helpers of the error, HTTP-bounds and read-only-database tests: a quick map, a raw-socket big upload."""
from __future__ import annotations

import select
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from service.store import ModelsStore
from service.vpr.datasets import synthetic_route
from tests.support.server import encode_all
from tests.support.waits import patience_s


def hog_map(data_dir: Path, name: str = "route", places: int = 12, techniques=("hog", "sad")) -> list[bytes]:
    """A trained map of a synthetic route (classical techniques: seconds to fit); returns its queries as PNG."""
    refs, queries = synthetic_route(places, seed=0)
    store = ModelsStore(data_dir)
    info = store.create_version(name, [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))])
    store.train_version(name, info.version, techniques=techniques, seed=0)
    return encode_all(queries, ".png")


@dataclass
class BigUpload:
    status: int | None  # the HTTP status the server answered with, None if it answered nothing readable
    head: str  # the answer's status line and headers (or what happened)
    sent: int  # bytes of the request our kernel accepted before the answer (or the connection's end)


def big_upload(http_url: str, total: int, headers: dict[str, str] | None = None, chunked: bool = False,
               read_while_sending: bool = True, path: str = "/api/v1/maps/big/versions") -> BigUpload:
    """POST a ``total``-byte multipart body on a raw socket and report what the server answered.

    ``read_while_sending``: look for the answer between chunks, as a careful client does; otherwise
    send blindly until the server's end of the connection refuses more (a client that never reads).
    The socket's send buffer is kept small (64 KB), so ``sent`` bounds what the server received:
    the server read at most ``sent`` bytes (its kernel buffers included)."""
    host, port = http_url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=60)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 64 * 1024)
    lines = [f"POST {path} HTTP/1.1", f"Host: {host}:{port}", "Content-Type: multipart/form-data; boundary=xyz",
             "Transfer-Encoding: chunked" if chunked else f"Content-Length: {total}"]
    lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
    sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
    part = (b'--xyz\r\nContent-Disposition: form-data; name="files"; filename="a.png"\r\n'
            b"Content-Type: image/png\r\n\r\n")
    frame = (lambda data: f"{len(data):x}\r\n".encode() + data + b"\r\n") if chunked else (lambda data: data)
    pending, sent, answer = frame(part), 0, b""
    chunk = b"\0" * (1 << 20)
    sock.setblocking(False)
    try:
        deadline = time.monotonic() + patience_s()  # an outer bound: the events are the server's answer or its reads
        while sent < total and time.monotonic() < deadline:
            readable, writable, _ = select.select([sock] if read_while_sending else [], [sock], [], 5)
            if readable:
                answer = sock.recv(65536)
                break
            if writable:
                if not pending:
                    pending = frame(chunk[: min(len(chunk), total - sent)])
                n = sock.send(pending)
                pending, sent = pending[n:], sent + n
        if not answer:
            if chunked and sent >= total:
                sock.setblocking(True)
                sock.sendall(b"0\r\n\r\n")
            answer = _read_answer(sock)
    except (ConnectionResetError, BrokenPipeError):
        answer = answer or _read_answer(sock)
    finally:
        sock.close()
    head = answer.decode("latin-1").split("\r\n\r\n")[0]
    try:
        status = int(head.split(" ")[1]) if head.startswith("HTTP/") else None
    except (IndexError, ValueError):
        status = None
    return BigUpload(status, head or "no answer", sent)


def _read_answer(sock: socket.socket) -> bytes:
    sock.setblocking(True)
    sock.settimeout(10)
    try:
        return sock.recv(65536)
    except OSError as err:
        return f"{type(err).__name__}".encode()
