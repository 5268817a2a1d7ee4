"""A real TCP proxy in front of a dependency (PostgreSQL, Redis) that a test can hang or take down.

``freeze()`` stops forwarding in both directions while keeping every connection open and accepting
new ones, as a database whose process hangs does (the kernel still accepts and acknowledges, nothing
answers); ``thaw()`` forwards what was held and goes on. ``down()`` closes every connection and
refuses new ones (a database that is stopped); ``up()`` accepts again.
"""
from __future__ import annotations

import select
import socket
import threading


class TcpProxy:
    def __init__(self, target_host: str, target_port: int) -> None:
        self.target = (target_host, target_port)
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self._flowing = threading.Event()
        self._flowing.set()
        self._accepting = True
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sockets: set[socket.socket] = set()
        self._thread = threading.Thread(target=self._accept, daemon=True)
        self._thread.start()

    def freeze(self) -> None:
        self._flowing.clear()

    def thaw(self) -> None:
        self._flowing.set()

    def down(self) -> None:
        self._accepting = False
        with self._lock:
            for sock in list(self._sockets):
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                sock.close()
            self._sockets.clear()

    def up(self) -> None:
        self._accepting = True

    def close(self) -> None:
        self._stop.set()
        self.thaw()
        self.down()
        self._listener.close()

    def _accept(self) -> None:
        self._listener.settimeout(0.2)
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except (TimeoutError, OSError):
                continue
            if not self._accepting:
                client.close()
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._sockets.update((client, upstream))
            threading.Thread(target=self._pipe, args=(client, upstream), daemon=True).start()

    def _pipe(self, a: socket.socket, b: socket.socket) -> None:
        peers = {a: b, b: a}
        try:
            while not self._stop.is_set():
                self._flowing.wait()
                readable, _, _ = select.select([a, b], [], [], 0.2)
                if not self._flowing.is_set():
                    continue  # frozen while waiting: hold what arrived
                for sock in readable:
                    data = sock.recv(65536)
                    if not data:
                        return
                    peers[sock].sendall(data)
        except OSError:
            return
        finally:
            with self._lock:
                self._sockets.discard(a)
                self._sockets.discard(b)
            a.close()
            b.close()
