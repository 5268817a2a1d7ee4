"""Per-key bounds against a real server: streams per key, idle streams, the session cap under races,
and one key flooding while another key's robots are served.
"""
from __future__ import annotations

import os
import queue
import threading
import time

import grpc
import pytest

from service.auth import key_prefix
from service.client import LocalizationClient
from service.config import Settings
from service.rpc.gen.vprloc.v1 import localization_pb2_grpc as pb_grpc
from tests.security import quick_map
from tests.support.server import RunningServer
from tests.support.waits import wait_for

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data")
    return data_dir, quick_map(data_dir)[:6]


def _open(client, robot, **kw):
    """A held-open stream, or the RpcError that refused it."""
    try:
        return client.session(robot, "route", **kw)
    except grpc.RpcError as err:
        return err


def _wait_for(condition, what="condition"):
    return wait_for(condition, f"waiting for {what}", interval=0.05)


def _close_all(streams):
    for s in streams:
        if not isinstance(s, grpc.RpcError):
            s.close()


def test_a_key_holds_at_most_max_streams_per_key(trained):
    data_dir, frames = trained
    with RunningServer(Settings(data_dir=data_dir, max_streams_per_key=3, stream_idle_s=0)) as srv:
        key_a, key_b = srv.create_key("robot"), srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, key_a) as a, LocalizationClient(srv.grpc_target, key_b) as b:
            held = [_open(a, f"a{i}") for i in range(3)]
            assert not any(isinstance(s, grpc.RpcError) for s in held)
            refused = _open(a, "a3")
            assert isinstance(refused, grpc.RpcError) and refused.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert "maximum of 3 open streams" in refused.details() and "\n" not in refused.details()
            with pytest.raises(grpc.RpcError) as once:  # LocalizeOnce counts against the same bound
                a.localize_once("a4", "route", frames[0])
            assert once.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            # another key is not affected
            with b.session("b0", "route") as s:
                assert "error" not in s.localize(frames[0])
            # a closed stream frees its slot
            held.pop().close()
            reopened = _wait_for(lambda: (lambda s: None if isinstance(s, grpc.RpcError) else s)(_open(a, "a3")),
                                 what="a freed slot")
            held.append(reopened)
            assert "error" not in reopened.localize(frames[1])
            _close_all(held)


def test_idle_streams_are_closed_and_free_their_slot(trained):
    data_dir, frames = trained
    settings = Settings(data_dir=data_dir, max_streams_per_key=2, stream_idle_s=1.0, session_ttl_s=120)
    with RunningServer(settings) as srv:
        key = srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, key) as c:
            # a stream that opens its session and then sends nothing
            silent = c.session("idle-1", "route", reset=True)
            t0 = time.monotonic()
            with pytest.raises(grpc.RpcError) as info:
                silent.receive()
            waited = time.monotonic() - t0
            assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            assert info.value.details().startswith("no frame for 1 s: stream closed")
            assert waited >= 0.9
            # a stream that never even sends OpenSession
            requests: queue.Queue = queue.Queue()
            stub = pb_grpc.LocalizationStub(c.channel)
            call = stub.Localize(iter(requests.get, None), metadata=c.metadata)
            with pytest.raises(grpc.RpcError) as info:
                next(call)
            assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            assert "no OpenSession for 1 s" in info.value.details()
            requests.put(None)
            # both slots are free again; the robot resumes its session
            with c.session("idle-1", "route", resume=True) as s, c.session("idle-2", "route") as s2:
                assert s.info["resumed"]
                # a stream that keeps sending is never idle, however long it lasts
                t0 = time.monotonic()
                while time.monotonic() - t0 < 3.5:
                    assert "error" not in s.localize(frames[0])
                    assert "error" not in s2.localize(frames[1])


RACERS = int(os.environ.get("VPRLOC_TEST_RACERS", "96"))


def test_concurrent_opens_never_overshoot_the_session_cap(trained):
    """The registry is full of 8 parked (idle) sessions; RACERS robots of two keys then open at once
    against the cap of 8: the parked ones are evicted, exactly 8 streams are held, each on a live
    session; the rest are refused; no held session was evicted (not even one just opened)."""
    data_dir, frames = trained
    settings = Settings(data_dir=data_dir, max_sessions=8, max_streams_per_key=64, stream_idle_s=0)
    with RunningServer(settings) as srv:
        keys = [srv.create_key("robot"), srv.create_key("robot")]
        clients = [LocalizationClient(srv.grpc_target, k) for k in keys]
        try:
            for i in range(8):  # the map is loaded and warm, and the registry full of idle sessions
                with clients[i % 2].session(f"parked-{i}", "route") as s:
                    s.localize(frames[0])
            assert len(srv.ctx.sessions) == 8
            barrier = threading.Barrier(RACERS)
            results: dict[int, object] = {}

            def one(i):
                barrier.wait()
                results[i] = _open(clients[i % 2], f"race-{i}")

            threads = [threading.Thread(target=one, args=(i,)) for i in range(RACERS)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            held = {i: s for i, s in results.items() if not isinstance(s, grpc.RpcError)}
            refused = [s for s in results.values() if isinstance(s, grpc.RpcError)]
            assert all(e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED for e in refused), \
                [(e.code(), e.details()) for e in refused]
            assert len(held) == 8, f"{len(held)} streams held against a cap of 8"
            assert len(srv.ctx.sessions) <= 8
            live = {s.robot: s for s in srv.ctx.sessions.list()}
            for i, s in held.items():
                assert f"race-{i}" in live, f"the session of held stream race-{i} was evicted"
                # each concurrent call saw its own key: the session is owned by the key that opened it
                assert live[f"race-{i}"].owner_prefix == key_prefix(keys[i % 2])
                assert "error" not in s.localize(frames[1])
            _close_all(held.values())
        finally:
            for c in clients:
                c.close()


def test_one_key_flooding_never_denies_another_keys_robots(trained):
    """Key A opens 30 streams that send nothing and then 30 one-shot sessions, while key B's robot
    streams: A gets 8 streams (its bound) and RESOURCE_EXHAUSTED beyond; A's one-shot sessions
    evict A's own idle sessions, never B's; B's robots are served throughout and a new B robot
    opens fine."""
    data_dir, frames = trained
    # max_frame_age_ms=0: B's frames are never answered STALE while A's 30 opens keep a loaded 2-core machine
    # busy (what is checked is that B is served, not how fast)
    settings = Settings(data_dir=data_dir, max_streams_per_key=8, max_sessions=12, stream_idle_s=0,
                        session_ttl_s=300, max_frame_age_ms=0)
    with RunningServer(settings) as srv:
        key_a, key_b = srv.create_key("robot"), srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, key_a) as a, LocalizationClient(srv.grpc_target, key_b) as b:
            with b.session("b-parked", "route", reset=True) as s:  # a B robot that parked (idle session)
                s.localize(frames[0])
                s.localize(frames[1])
            live = b.session("b-live", "route", reset=True)
            assert "error" not in live.localize(frames[0])
            flood = [None] * 30

            def open_one(i):
                flood[i] = _open(a, f"flood-{i}")

            threads = [threading.Thread(target=open_one, args=(i,)) for i in range(30)]
            for t in threads:
                t.start()
            answered_during = 0
            while any(t.is_alive() for t in threads):
                assert "error" not in live.localize(frames[2])
                answered_during += 1
            for t in threads:
                t.join()
            held = [s for s in flood if not isinstance(s, grpc.RpcError)]
            refused = [s for s in flood if isinstance(s, grpc.RpcError)]
            assert len(held) == 8 and len(refused) == 22
            assert {e.code() for e in refused} == {grpc.StatusCode.RESOURCE_EXHAUSTED}
            for i in range(30):  # one-shot sessions of key A: the cap is reached and A's own go first
                try:
                    a.localize_once(f"once-{i}", "route", frames[0])
                except grpc.RpcError as err:
                    assert err.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
                assert "error" not in live.localize(frames[3])
            assert b.get_session("b-parked", "route").frames == 2  # B's idle session was not evicted
            with b.session("b-new", "route", reset=True) as s:
                assert "error" not in s.localize(frames[4])
            assert "error" not in live.localize(frames[5])
            live.close()
            _close_all(held)
            print(f"\nB's robot answered {answered_during} frames while A opened 30 streams")
