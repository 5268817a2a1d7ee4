"""Ports are exclusive and start-up is all or nothing: a taken gRPC or HTTP port ends `vprloc serve` with
one line and exit status 2, having touched nothing (no data dir, no port left bound, no log line)."""
from __future__ import annotations

import asyncio
import socket

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.app import ServiceContext, StartupError
from service.config import Settings
from service.startup import preflight
from tests.security.support import Served, free_port, port_is_free

pytestmark = pytest.mark.timeout(300)


def in_use_line(what: str, port: int, flag: str) -> str:
    return f"vprloc: error: {what} port 127.0.0.1:{port} is in use (another vprloc serve?); choose another with {flag}"


def listeners(port: int) -> int:
    """Listening TCP sockets on ``port`` (IPv4 and IPv6), from /proc/net/tcp{,6}."""
    count = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(table) as f:
            next(f)
            for line in f:
                fields = line.split()
                if int(fields[1].rsplit(":", 1)[1], 16) == port and fields[3] == "0A":
                    count += 1
    return count


def health(target: str) -> int:
    with grpc.insecure_channel(target) as channel:
        return health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=10).status


@pytest.fixture
def holder():
    """A plain socket listening on a free loopback port (another program holding it)."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen()
    yield sock.getsockname()[1]
    sock.close()


@pytest.mark.slow
def test_a_second_server_on_a_taken_grpc_port_exits_with_one_line(tmp_path):
    grpc_port, http_port, other_http = free_port(), free_port(), free_port()
    first = Served("--data-dir", tmp_path / "a", "--grpc-port", grpc_port, "--http-port", http_port)
    try:
        first.wait_ready()
        second = Served("--data-dir", tmp_path / "b", "--grpc-port", grpc_port, "--http-port", other_http)
        rc, seconds = second.wait_exit(120)
        print(f"\nsecond server on a taken gRPC port: exit {rc} after {seconds:.1f} s (process start to end)")
        assert rc == 2
        assert second.stderr == [in_use_line("gRPC", grpc_port, "--grpc-port")]
        assert second.stdout == []
        assert not (tmp_path / "b").exists(), "the second server built its data dir before refusing"
        assert port_is_free(other_http), "the second server left its HTTP port bound"
        assert listeners(grpc_port) == 1
        assert health(f"127.0.0.1:{grpc_port}") == health_pb2.HealthCheckResponse.SERVING
    finally:
        first.stop()


@pytest.mark.slow
def test_a_taken_http_port_exits_2_with_one_line_and_nothing_started(tmp_path, holder):
    grpc_port = free_port()
    served = Served("--data-dir", tmp_path / "d", "--grpc-port", grpc_port, "--http-port", holder)
    rc, seconds = served.wait_exit(120)
    print(f"\ntaken HTTP port: exit {rc} after {seconds:.1f} s")
    assert rc == 2
    assert served.stderr == [in_use_line("HTTP", holder, "--http-port")]
    assert served.stdout == []
    assert port_is_free(grpc_port) and listeners(grpc_port) == 0, "gRPC was left listening"
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
def test_a_grpc_port_held_by_another_program_exits_with_one_line(tmp_path, holder):
    served = Served("--data-dir", tmp_path / "d", "--grpc-port", holder, "--http-port", free_port())
    rc, _ = served.wait_exit(120)
    assert rc == 2
    assert served.stderr == [in_use_line("gRPC", holder, "--grpc-port")]


@pytest.mark.slow
def test_a_grpc_server_that_allows_port_sharing_does_not_get_a_second_listener(tmp_path):
    """grpc's default is SO_REUSEPORT: another gRPC server (or an older vprloc) that set it still keeps
    the port to itself, because our bind never sets it."""

    async def scenario():
        other = grpc.aio.server()  # grpc defaults: grpc.so_reuseport=1
        port = other.add_insecure_port("127.0.0.1:0")
        await other.start()
        try:
            served = Served("--data-dir", tmp_path / "d", "--grpc-port", port, "--http-port", free_port())
            rc, _ = await asyncio.to_thread(served.wait_exit, 120)
            return port, rc, served.stderr, listeners(port)
        finally:
            await other.stop(None)

    port, rc, stderr, count = asyncio.run(scenario())
    assert rc == 2
    assert stderr == [in_use_line("gRPC", port, "--grpc-port")]
    assert count == 1


def test_start_on_a_taken_grpc_port_raises_and_unbinds_http(tmp_path):
    """ServiceContext.start itself (no preflight: e.g. the port was taken in between): the gRPC bind is
    exclusive, the error names the port, and the HTTP socket it had bound is released."""

    async def scenario():
        first = ServiceContext(Settings(data_dir=tmp_path / "a"))
        await first.start(grpc_port=0, http_port=0)
        try:
            http_port = free_port()
            second = ServiceContext(Settings(data_dir=tmp_path / "b"))
            with pytest.raises(StartupError) as caught:
                await second.start(grpc_port=first.grpc_port, http_port=http_port)
            return first.grpc_port, http_port, str(caught.value), second, listeners(first.grpc_port)
        finally:
            await first.stop()

    grpc_port, http_port, message, second, count = asyncio.run(scenario())
    assert message == in_use_line("gRPC", grpc_port, "--grpc-port").removeprefix("vprloc: error: ")
    assert count == 1
    assert port_is_free(http_port)
    assert not second.started and second.http is None


def test_start_on_a_taken_http_port_raises_before_grpc_binds(tmp_path, holder):
    grpc_port = free_port()
    ctx = ServiceContext(Settings(data_dir=tmp_path / "a"))
    with pytest.raises(StartupError, match=f"HTTP port 127.0.0.1:{holder} is in use"):
        asyncio.run(ctx.start(grpc_port=grpc_port, http_port=holder))
    assert ctx.grpc is None and port_is_free(grpc_port)


def test_the_same_port_for_grpc_and_http_is_refused():
    port = free_port()
    with pytest.raises(StartupError, match=f"--grpc-port and --http-port are both {port}"):
        preflight(Settings(grpc_port=port, http_port=port))


def test_the_probe_releases_the_ports_it_checks():
    """preflight only checks: both ports are free again straight after (the server binds them next)."""
    grpc_port, http_port = free_port(), free_port()
    preflight(Settings(grpc_port=grpc_port, http_port=http_port))
    assert port_is_free(grpc_port) and port_is_free(http_port)


def test_an_address_not_on_this_machine_is_one_line():
    with pytest.raises(StartupError, match=r"cannot bind gRPC to 192\.0\.2\.1:\d+: Cannot assign requested address"):
        preflight(Settings(host="192.0.2.1", grpc_port=free_port(), http_port=free_port(), insecure=True))
