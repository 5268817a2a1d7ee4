"""Session registry: resume within the TTL, expiry, the cap, eviction, ownership, checkpoints."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from service.auth import Principal, Scope
from service.serving.session_store import FileSessionStore, SessionSnapshot, decode, encode
from service.serving.sessions import (
    SessionError,
    SessionNotFound,
    SessionOptions,
    SessionRegistry,
    scoped_robot_id,
    TooManySessions,
)

TECHS = ("a", "b")
KEY_A = Principal(key_id=1, prefix="AAAAAAAA", scope=Scope.ROBOT, name="robot key a")
KEY_B = Principal(key_id=2, prefix="BBBBBBBB", scope=Scope.ROBOT, name="robot key b")
OPERATOR = Principal(key_id=3, prefix="OOOOOOOO", scope=Scope.OPERATOR, name="operator")
ADMIN = Principal(key_id=4, prefix="DDDDDDDD", scope=Scope.ADMIN, name="admin")


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def open_(reg, robot="r1", caller=KEY_A, reset=False, hold=False, **kw):
    return reg.open(robot, "map", 1, 30, TECHS, SessionOptions(**kw), caller=caller, reset=reset, hold=hold)


def feed(session, n=5):
    rng = np.random.default_rng(0)
    for _ in range(n):
        wanted = session.method.wanted()
        session.method.step({t: rng.normal(size=30) for t in wanted})


def test_resume_within_ttl_and_expiry_after():
    clock = Clock()
    reg = SessionRegistry(ttl_s=10, max_sessions=4, clock=clock)
    s, resumed = open_(reg)
    assert not resumed
    clock.t += 5
    s2, resumed = open_(reg)
    assert resumed and s2 is s
    clock.t += 11
    s3, resumed = open_(reg)
    assert not resumed and s3 is not s


def test_reset_and_changed_options_start_a_new_sequence():
    reg = SessionRegistry()
    s, _ = open_(reg)
    s2, resumed = open_(reg, reset=True)
    assert not resumed and s2 is not s
    s3, resumed = open_(reg, techniques=("a",))
    assert not resumed


def test_new_map_version_starts_a_new_sequence():
    reg = SessionRegistry()
    s, _ = open_(reg)
    s2, resumed = reg.open("r1", "map", 2, 30, TECHS, SessionOptions(), caller=KEY_A)
    assert not resumed and s2.map_version == 2


def test_cap_evicts_the_longest_idle_then_refuses():
    clock = Clock()
    reg = SessionRegistry(ttl_s=100, max_sessions=2, clock=clock)
    a, _ = open_(reg, "a")
    a.last_seen = clock.t
    clock.t += 1
    b, _ = open_(reg, "b")
    b.last_seen = clock.t
    clock.t += 1
    open_(reg, "c")  # evicts a, the longest idle
    robots = {s.robot for s in reg.list()}
    assert robots == {"b", "c"}
    for s in reg.list():
        s.streams = 1  # both streaming: nothing can be evicted
    with pytest.raises(TooManySessions):
        open_(reg, "d")


def test_bad_options_are_rejected():
    reg = SessionRegistry()
    with pytest.raises(SessionError, match="no technique"):
        open_(reg, techniques=("zzz",))
    with pytest.raises(SessionError, match="unknown method"):
        open_(reg, method="magic")
    with pytest.raises(SessionError, match="budget"):
        open_(reg, latency_budget_ms=-1)
    with pytest.raises(SessionError, match="robot_id"):
        reg.open("", "map", 1, 30, TECHS, SessionOptions(), caller=KEY_A)


def test_checkpoint_and_restore_resume_the_sequence(tmp_path):
    reg = SessionRegistry(ttl_s=60, store=FileSessionStore(tmp_path))
    s, _ = open_(reg)
    feed(s, 6)
    s.frames = 6
    before = s.method.state_dict()
    assert reg.checkpoint() == 1
    assert reg.checkpoint() == 0  # nothing changed since
    fresh = SessionRegistry(ttl_s=60, store=FileSessionStore(tmp_path))
    assert fresh.restore() == 1
    s2, resumed = open_(fresh)
    assert resumed and s2.frames == 6 and s2.session_id == s.session_id
    assert s2.owner_key_id == KEY_A.key_id and s2.owner_prefix == KEY_A.prefix
    rng = np.random.default_rng(5)
    vectors = {t: rng.normal(size=30) for t in TECHS}
    assert s.method.wanted() == s2.method.wanted()
    r1 = s.method.step({t: vectors[t] for t in s.method.wanted()})
    r2 = s2.method.step({t: vectors[t] for t in s2.method.wanted()})
    assert (r1.match, r1.technique) == (r2.match, r2.technique)
    assert set(before) == set(s2.method.state_dict())


def test_only_changed_sessions_are_written_and_gone_ones_deleted(tmp_path):
    clock = Clock()
    store = FileSessionStore(tmp_path)
    reg = SessionRegistry(ttl_s=10, store=store, clock=clock)
    a, _ = open_(reg, "a")
    b, _ = open_(reg, "b")
    assert reg.checkpoint() == 2
    mtimes = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.session")}
    a.record({"latency_ms": 1.0})
    a.last_seen = clock.t
    assert reg.checkpoint() == 1  # only a changed
    assert store.path(scoped_robot_id(1, "b"), "map").stat().st_mtime_ns == \
        mtimes[store.path(scoped_robot_id(1, "b"), "map").name]
    clock.t += 11  # both expire
    assert reg.checkpoint() == 0
    assert list(tmp_path.glob("*.session")) == []


def test_checkpoint_budget_leaves_the_rest_for_the_next_tick(tmp_path):
    reg = SessionRegistry(ttl_s=60, store=FileSessionStore(tmp_path))
    for i in range(5):
        open_(reg, f"r{i}")
    assert reg.checkpoint(budget_s=0.0) == 1  # the first write starts, no other within the budget
    assert reg.checkpoint() == 4


def test_a_checkpoint_replaces_files_atomically_and_never_deletes_first(tmp_path):
    """While one thread checkpoints a changing session in a loop, another reads the folder: every
    read finds the session's file, whole and decodable."""
    store = FileSessionStore(tmp_path)
    reg = SessionRegistry(ttl_s=60, store=store)
    s, _ = open_(reg)
    reg.checkpoint()
    stop = threading.Event()
    errors: list[str] = []

    def writer():
        while not stop.is_set():
            feed(s, 1)
            s.record({"latency_ms": 1.0})
            reg.checkpoint()

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        for _ in range(300):
            files = list(tmp_path.glob("*.session"))
            if len(files) != 1:
                errors.append(f"{len(files)} files")
                continue
            try:
                decode(files[0].read_bytes())
            except (OSError, ValueError) as exc:
                errors.append(str(exc))
    finally:
        stop.set()
        thread.join()
    assert errors == []
    assert s.frames > 0 and store.path(scoped_robot_id(1, "r1"), "map").exists()


def test_snapshot_round_trip_and_damaged_files_are_skipped(tmp_path):
    snap = SessionSnapshot("r", "m", 3, "sid", 7, "PPPPPPPP", {"techniques": ["a"], "latency_budget_ms": 0.0,
                           "method": "single"}, 4, 1, 123.0, {"x": np.arange(5), "n": [1, {"y": np.ones(2)}]})
    back = decode(encode(snap))
    assert (back.robot_id, back.owner_key_id, back.frames, back.last_seen) == ("r", 7, 4, 123.0)
    assert np.array_equal(back.state["x"], np.arange(5)) and np.array_equal(back.state["n"][1]["y"], np.ones(2))
    store = FileSessionStore(tmp_path)
    store.save(snap)
    (tmp_path / "junk.session").write_bytes(b"garbage")
    (tmp_path / ".cut.1234.tmp").write_bytes(b"half a write")
    assert [s.robot_id for s in store.load()] == ["r"]
    assert list(tmp_path.glob(".*.tmp"))  # loading has no side effect (a server may be writing)
    store.recover()  # at start, before loading
    assert not list(tmp_path.glob(".*.tmp"))
    with pytest.raises(ValueError):
        decode(b"garbage")


def test_damaged_saved_session_is_skipped(tmp_path):
    reg = SessionRegistry(store=FileSessionStore(tmp_path))
    open_(reg)
    reg.checkpoint()
    for p in tmp_path.glob("*.session"):
        p.write_bytes(b"garbage")
    assert SessionRegistry(store=FileSessionStore(tmp_path)).restore() == 0


def test_sessions_belong_to_key_and_robot_id():
    """A session belongs to (key, robot id): another key naming the robot gets its own (no squatting),
    cannot read or reset the owner's (NOT_FOUND), and an admin reads and resets it."""
    reg = SessionRegistry()
    s, _ = open_(reg, caller=KEY_A)
    for kw in ({}, {"reset": True}):
        other, resumed = open_(reg, caller=KEY_B, **kw)  # key b's own r1
        assert other is not s and other.owner_key_id == KEY_B.key_id
    mine, _ = open_(reg, caller=OPERATOR)
    assert mine is not s and mine.owner_key_id == OPERATOR.key_id
    with pytest.raises(SessionNotFound):
        reg.get("r1", "map", caller=ADMIN.__class__(key_id=9, prefix="Z", scope=Scope.ROBOT, name="z"))
    assert reg.get("r1", "map", caller=KEY_A) is s and reg.get("r1", "map", caller=KEY_B) is other
    assert s.robot == other.robot == "r1" and s.info()["robot_id"] == "r1"
    # an admin without a session of its own reads and resets the most recent one; the owner stays
    assert reg.get("r1", "map", caller=ADMIN).robot == "r1"
    s.record({"latency_ms": 1.0})
    reg.reset("r1", "map", caller=KEY_A)
    assert s.frames == 0
    s2, resumed = open_(reg, caller=KEY_A)
    assert resumed and s2 is s and s2.owner_key_id == KEY_A.key_id


def test_restored_sessions_keep_their_owner(tmp_path):
    reg = SessionRegistry(ttl_s=60, store=FileSessionStore(tmp_path))
    first, _ = open_(reg, caller=KEY_A)
    first.record({"latency_ms": 1.0})
    reg.checkpoint()
    fresh = SessionRegistry(ttl_s=60, store=FileSessionStore(tmp_path))
    fresh.restore()
    assert fresh.get("r1", "map", caller=KEY_A).frames == 1  # found before its robot reconnects
    with pytest.raises(SessionNotFound):
        fresh.get("r1", "map", caller=KEY_B)
    for kw in ({}, {"reset": True}):
        other, resumed = open_(fresh, caller=KEY_B, **kw)
        assert not resumed and other.owner_key_id == KEY_B.key_id
    s, resumed = open_(fresh, caller=KEY_A)
    assert resumed and s.owner_key_id == KEY_A.key_id and s.frames == 1


def test_a_held_session_is_never_evicted_and_eviction_takes_the_biggest_owner_first():
    clock = Clock()
    reg = SessionRegistry(ttl_s=100, max_sessions=3, clock=clock)
    held, _ = open_(reg, "held", caller=KEY_B, hold=True)  # oldest, but its stream is open
    clock.t += 1
    open_(reg, "b2", caller=KEY_B)
    clock.t += 1
    open_(reg, "a1", caller=KEY_A)
    clock.t += 1
    open_(reg, "a2", caller=KEY_A)  # key b holds the most: its idle b2 goes, not the older held one
    assert {s.robot for s in reg.list()} == {"held", "a1", "a2"}
    clock.t += 1
    open_(reg, "a3", caller=KEY_A)  # now key a holds the most: its longest idle a1 goes
    assert {s.robot for s in reg.list()} == {"held", "a2", "a3"}
    reg.release(held)
    assert held.streams == 0


def test_concurrent_opens_never_overshoot_the_cap():
    reg = SessionRegistry(ttl_s=100, max_sessions=8)
    results: list = []
    barrier = threading.Barrier(24)

    def one(i):
        barrier.wait()
        try:
            results.append(open_(reg, f"r{i}", caller=KEY_A if i % 2 else KEY_B, hold=True)[0])
        except TooManySessions:
            results.append(None)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(24)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    opened = [s for s in results if s is not None]
    assert len(opened) == 8 and len(reg) == 8
    assert {s.robot_id for s in opened} == {s.robot_id for s in reg.list()}
