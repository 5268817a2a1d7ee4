"""Issue 22 against a real gRPC server: key-less floods, bytes that are not protobuf, fuzzed streams.

- **Case 4** (unauthenticated stream flood): health watches and reflection streams without a key get
  a small cap of their own (RESOURCE_EXHAUSTED beyond it) and a lifetime; a valid robot's calls are
  answered throughout, even when the flood is larger than the whole authenticated share. A refused
  reflection stream of grpc's asyncio client gets RESOURCE_EXHAUSTED too, never INTERNAL (the soak's
  leftover).
- **Case 5** (protobuf decode errors): an undecodable unary request is INVALID_ARGUMENT, not
  UNKNOWN "Unexpected <class DecodeError>".
- **Also seen**: a garbage first message is INVALID_ARGUMENT (not INTERNAL); a corrupt frame after
  OpenSession ends the stream with INVALID_ARGUMENT after the frames before it are answered (not OK
  with the later frames silently dropped); fuzzed messages from one key write no ERROR line (and no
  traceback) per message.
"""
from __future__ import annotations

import asyncio
import logging
import threading

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from service.client import LocalizationClient, encode_frame
from service.config import Settings
from service.rpc.gen.vprloc.v1 import localization_pb2 as pb
from tests.security import quick_map
from tests.support.server import RunningServer
from tests.support.waits import wait_for

pytestmark = pytest.mark.timeout(600)

#: Bytes no protobuf parser accepts: field 1, length-delimited, declaring far more bytes than follow.
GARBAGE = b"\x0a\xff\xff\xff\xff\x0f\x01\x02"
OPEN_CAP = 8


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("hostile-grpc")
    frames = quick_map(data_dir)[:6]
    settings = Settings(data_dir=data_dir, max_open_rpcs=OPEN_CAP, open_stream_lifetime_s=30.0,
                        max_concurrent_rpcs=16)
    with RunningServer(settings) as srv:
        srv.robot = srv.create_key("robot")
        srv.frames = frames
        yield srv


def _raw(server, method: str, kind: str = "unary_unary"):
    channel = grpc.insecure_channel(server.grpc_target)
    call = getattr(channel, kind)(method, request_serializer=None, response_deserializer=None)
    return channel, call


def _meta(server):
    return (("authorization", f"Bearer {server.robot}"),)


def test_a_key_less_health_watch_flood_leaves_the_robots_calls_alone(server):
    """200 Health.Watch streams without a key (more than the 16 authenticated calls' share): 8 are
    held, the rest are refused at once, a robot's stream and LocalizeOnce answer meanwhile, and the
    held watches end at their lifetime."""
    channel = grpc.insecure_channel(server.grpc_target)
    stub = health_pb2_grpc.HealthStub(channel)
    watches = [stub.Watch(health_pb2.HealthCheckRequest(service="")) for _ in range(200)]
    outcomes: dict[str, int] = {}
    done = threading.Event()
    flooded = threading.Event()  # every watch beyond the cap was refused: the flood is in place
    lock = threading.Lock()

    def drain(call):
        try:
            for _ in call:
                pass
            code = "OK"
        except grpc.RpcError as err:
            code = err.code().name
        with lock:
            outcomes[code] = outcomes.get(code, 0) + 1
            if outcomes.get("RESOURCE_EXHAUSTED", 0) >= len(watches) - OPEN_CAP:
                flooded.set()
            if sum(outcomes.values()) == len(watches):
                done.set()

    threads = [threading.Thread(target=drain, args=(w,), daemon=True) for w in watches]
    for t in threads:
        t.start()
    try:
        assert flooded.wait(120), outcomes  # 192 refused at once, 8 held
        assert server.ctx.grpc.auth.open_calls == OPEN_CAP and not done.is_set()
        with LocalizationClient(server.grpc_target, server.robot) as client:  # while the 8 are held
            with client.session("victim", "route", reset=True) as s:
                for f in server.frames:
                    assert "error" not in s.localize(f)
            assert "error" not in client.localize_once("victim-once", "route", server.frames[0])
        assert done.wait(120), outcomes  # the held ones end by their lifetime, not by us
        assert outcomes.get("RESOURCE_EXHAUSTED", 0) + outcomes.get("DEADLINE_EXCEEDED", 0) == 200, outcomes
        assert outcomes.get("DEADLINE_EXCEEDED", 0) <= OPEN_CAP, outcomes
        # the server counts a call ended once its handler has unwound, just after the client has its status
        wait_for(lambda: server.ctx.grpc.auth.open_calls == 0, "the held watches end on the server", patience=120)
    finally:
        for w in watches:
            w.cancel()
        channel.close()


def test_idle_reflection_streams_are_capped_and_end_at_their_lifetime(server):
    channel = grpc.insecure_channel(server.grpc_target)
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    stop = threading.Event()

    def idle_requests():
        yield reflection_pb2.ServerReflectionRequest(list_services="")
        stop.wait(300)  # then sends nothing more: an idle stream

    streams = [stub.ServerReflectionInfo(idle_requests()) for _ in range(40)]
    codes: list[str] = []

    def drain(call):
        try:
            for _ in call:
                pass
            codes.append("OK")
        except grpc.RpcError as err:
            codes.append(err.code().name)

    threads = [threading.Thread(target=drain, args=(s,), daemon=True) for s in streams]
    for t in threads:
        t.start()
    try:
        with LocalizationClient(server.grpc_target, server.robot) as client:
            assert "error" not in client.localize_once("refl-victim", "route", server.frames[1])
        for t in threads:
            t.join(120)
        assert len(codes) == 40 and codes.count("RESOURCE_EXHAUSTED") >= 40 - OPEN_CAP, codes
        assert set(codes) <= {"OK", "RESOURCE_EXHAUSTED"}, codes  # the held ones ended by their lifetime
    finally:
        stop.set()
        channel.close()


def test_refused_reflection_streams_of_an_asyncio_client_get_resource_exhausted(server):
    """The soak's reflection attacker (grpc's asyncio client: one request, then idle) beyond the cap:
    every refused stream ends RESOURCE_EXHAUSTED. Refused at once, about one in twenty reached the
    client as INTERNAL "Internal error from Core" (its request write completed after the status)."""
    async def run() -> list[str]:
        release = asyncio.Event()

        def idle_requests():
            async def requests():
                yield reflection_pb2.ServerReflectionRequest(list_services="")
                await release.wait()
            return requests()

        async def outcome(stub, held: asyncio.Event | None = None) -> str:
            try:
                async for _ in stub.ServerReflectionInfo(idle_requests()):
                    if held is not None:
                        held.set()
                return "OK"
            except grpc.aio.AioRpcError as err:
                return err.code().name

        async with grpc.aio.insecure_channel(server.grpc_target) as channel:
            stub = reflection_pb2_grpc.ServerReflectionStub(channel)
            # the calls of the tests before have ended (a cancelled call leaves the server's count late)
            await asyncio.to_thread(wait_for, lambda: server.ctx.grpc.auth.open_calls == 0, "no open calls left")
            held = [asyncio.Event() for _ in range(OPEN_CAP)]
            holders = [asyncio.create_task(outcome(stub, h)) for h in held]
            for h in held:  # the cap is taken: each holder got its answer
                await asyncio.wait_for(h.wait(), 120)
            assert server.ctx.grpc.auth.open_calls == OPEN_CAP
            codes: list[str] = []
            for _ in range(300 // OPEN_CAP):  # 296 refused streams, as many at a time as may wait to be refused
                codes += await asyncio.gather(*(outcome(stub) for _ in range(OPEN_CAP)))
            release.set()
            await asyncio.gather(*holders)
            return codes

    codes = asyncio.run(run())
    assert codes == ["RESOURCE_EXHAUSTED"] * len(codes), {c: codes.count(c) for c in set(codes)}


def test_an_undecodable_unary_request_is_invalid_argument(server):
    for method in ("/vprloc.v1.Localization/LocalizeOnce", "/vprloc.v1.Localization/GetSession"):
        channel, call = _raw(server, method)
        with channel:
            with pytest.raises(grpc.RpcError) as info:
                call(GARBAGE, metadata=_meta(server), timeout=30)
        err = info.value
        assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, (method, err.code(), err.details())
        assert "not a valid protobuf message" in err.details() and "DecodeError" not in err.details()


def test_a_garbage_first_message_is_invalid_argument(server):
    channel, call = _raw(server, "/vprloc.v1.Localization/Localize", "stream_stream")
    with channel:
        with pytest.raises(grpc.RpcError) as info:
            list(call(iter([GARBAGE]), metadata=_meta(server), timeout=30))
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, (info.value.code(), info.value.details())
    assert "message 1 of the stream" in info.value.details()


def test_a_corrupt_frame_after_open_session_ends_the_stream_with_an_error(server):
    open_msg = pb.LocalizeRequest(open=pb.OpenSession(robot_id="corrupt", map_id="route", reset=True))
    frames = [pb.LocalizeRequest(frame=encode_frame(f, seq=i + 1)).SerializeToString()
              for i, f in enumerate(server.frames[:2])]
    later = pb.LocalizeRequest(frame=encode_frame(server.frames[2], seq=9)).SerializeToString()
    answered = threading.Event()

    def requests():
        yield open_msg.SerializeToString()
        yield frames[0]
        answered.wait(60)  # the first frame is answered before the corrupt one is sent
        yield GARBAGE
        yield later

    channel, call = _raw(server, "/vprloc.v1.Localization/Localize", "stream_stream")
    got = []
    with channel:
        with pytest.raises(grpc.RpcError) as info:
            for raw in call(requests(), metadata=_meta(server), timeout=60):
                response = pb.LocalizeResponse.FromString(raw)
                got.append(response.WhichOneof("msg"))
                if response.WhichOneof("msg") == "match":
                    answered.set()
    err = info.value
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT, (err.code(), err.details())
    assert "message 3 of the stream" in err.details()
    assert got == ["session", "match"]  # the frame before was answered; nothing after the corrupt one


def test_fuzzed_messages_write_no_error_line_per_message(server, caplog):
    """300 undecodable messages from one key (unary calls and streams): every one is INVALID_ARGUMENT
    and the server's log gets no ERROR record (no traceback) for them."""
    codes = []
    with caplog.at_level(logging.INFO):
        channel, unary = _raw(server, "/vprloc.v1.Localization/LocalizeOnce")
        with channel:
            stream = channel.stream_stream("/vprloc.v1.Localization/Localize", request_serializer=None,
                                           response_deserializer=None)
            for i in range(300):
                junk = GARBAGE + bytes([i % 256]) * (i % 7)
                try:
                    if i % 2:
                        unary(junk, metadata=_meta(server), timeout=30)
                    else:
                        list(stream(iter([junk]), metadata=_meta(server), timeout=30))
                    codes.append("OK")
                except grpc.RpcError as err:
                    codes.append(err.code().name)
    assert codes == ["INVALID_ARGUMENT"] * 300, sorted(set(codes))
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == [], [r.getMessage()[:200] for r in errors[:5]]
    refused = [r for r in caplog.records if "do not decode" in r.getMessage()]
    assert len(refused) <= 5  # throttled: a line per interval, not per message
