"""Start-up checks that need nothing built: the exposure policy, the TLS files, both ports free.

Kept apart from :mod:`service.app` (whose imports pull in the whole serving stack) so that
``vprloc serve`` refuses a taken port or a bad certificate in a moment, before the database, the
sessions or a worker process are touched. :meth:`service.app.ServiceContext.start` runs the same
checks again and then binds for real.
"""
from __future__ import annotations

import errno
import ipaddress
import os
import socket

from .config import Settings
from .vpr import cpu


class StartupError(Exception):
    """The server cannot start (a port in use, a bad TLS file, plaintext on an exposed host); the
    message is one line for the operator."""


def is_loopback(host: str) -> bool:
    """True when every address ``host`` resolves to is a loopback address (an unresolvable or
    wildcard host is not)."""
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(str(info[4][0]).split("%")[0]).is_loopback for info in infos)


def check_exposure(settings: Settings):
    """The checked TLS material (``service.tls.ServerTLS``, None without TLS). Serving plaintext on a
    host other than loopback needs ``insecure``: API keys and frames would cross the network readable."""
    from .tls import TLSConfigError, load_server_tls

    try:
        tls = load_server_tls(settings.tls_cert, settings.tls_key, settings.tls_client_ca)
    except TLSConfigError as exc:
        raise StartupError(str(exc)) from None
    if tls is None and not settings.insecure and not is_loopback(settings.host):
        raise StartupError(f"refusing to serve {settings.host} without TLS: give --tls-cert and --tls-key "
                           "(VPRLOC_TLS_CERT/VPRLOC_TLS_KEY), or --insecure (VPRLOC_INSECURE=1) to serve "
                           "plaintext on a network you trust")
    return tls


def _in_use_message(what: str, host: str, port: int, flag: str) -> str:
    return f"{what} port {host}:{port} is in use (another vprloc serve?); choose another with {flag}"


def bind_port(host: str, port: int, what: str, flag: str, keep: bool = False) -> list[socket.socket]:
    """Bind ``host:port`` (every address the host resolves to; SO_REUSEADDR so that a port in
    TIME_WAIT is free, never SO_REUSEPORT) and return the listening sockets when ``keep``, else close
    them (a check that the port is free). Raises :class:`StartupError` naming the port."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise StartupError(f"--host {host}: cannot resolve ({exc.strerror})") from None
    seen, sockets = set(), []
    try:
        for family, kind, proto, _, address in infos:
            if (family, address) in seen:
                continue
            seen.add((family, address))
            sock = socket.socket(family, kind, proto)
            sockets.append(sock)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            sock.bind(address)
            if keep:
                sock.listen(2048)  # held from now on: a second server's bind fails even before we serve
                sock.setblocking(False)
            if port == 0:
                break  # one free port, on the first address
    except OSError as exc:
        for sock in sockets:
            sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise StartupError(_in_use_message(what, host, port, flag)) from None
        raise StartupError(f"cannot bind {what} to {host}:{port}: {exc.strerror or exc}") from None
    if not keep:
        for sock in sockets:
            sock.close()
        return []
    return sockets


def preflight(settings: Settings) -> None:
    """The checks of :meth:`ServiceContext.start` that need nothing built: exposure policy, TLS files,
    both ports free. Run before the database, the sessions and the worker processes are touched, so a
    second server on a taken port changes nothing of the first one's and fails in a moment."""
    check_exposure(settings)
    try:
        cpu.parse_paths(os.environ.get(cpu.ENV, ""))
    except ValueError as exc:
        raise StartupError(str(exc)) from None
    cpu.paths()  # the DrosoNet kernels for this CPU, chosen and logged once
    if settings.grpc_port and settings.grpc_port == settings.http_port:
        raise StartupError(f"--grpc-port and --http-port are both {settings.grpc_port}: give them different ports")
    if settings.grpc_port:
        bind_port(settings.host, settings.grpc_port, "gRPC", "--grpc-port")
    if settings.http_port:
        bind_port(settings.host, settings.http_port, "HTTP", "--http-port")
