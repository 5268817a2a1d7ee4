"""Session registry: resume within the TTL, expiry, the cap, eviction, persistence."""
from __future__ import annotations

import numpy as np
import pytest

from service.serving.sessions import SessionError, SessionOptions, SessionRegistry, TooManySessions

TECHS = ("a", "b")


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def open_(reg, robot="r1", **kw):
    return reg.open(robot, "map", 1, 30, TECHS, SessionOptions(**kw))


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
    s2, resumed = reg.open("r1", "map", 1, 30, TECHS, SessionOptions(), reset=True)
    assert not resumed and s2 is not s
    s3, resumed = open_(reg, techniques=("a",))
    assert not resumed


def test_new_map_version_starts_a_new_sequence():
    reg = SessionRegistry()
    s, _ = open_(reg)
    s2, resumed = reg.open("r1", "map", 2, 30, TECHS, SessionOptions())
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
    robots = {s.robot_id for s in reg.list()}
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
        reg.open("", "map", 1, 30, TECHS, SessionOptions())


def test_save_and_restore_resume_the_sequence(tmp_path):
    reg = SessionRegistry(ttl_s=60)
    s, _ = open_(reg)
    feed(s, 6)
    s.frames = 6
    before = s.method.state_dict()
    assert reg.save(tmp_path) == 1
    fresh = SessionRegistry(ttl_s=60)
    assert fresh.restore(tmp_path) == 1
    s2, resumed = open_(fresh)
    assert resumed and s2.frames == 6 and s2.session_id == s.session_id
    rng = np.random.default_rng(5)
    vectors = {t: rng.normal(size=30) for t in TECHS}
    assert s.method.wanted() == s2.method.wanted()
    r1 = s.method.step({t: vectors[t] for t in s.method.wanted()})
    r2 = s2.method.step({t: vectors[t] for t in s2.method.wanted()})
    assert (r1.match, r1.technique) == (r2.match, r2.technique)
    assert set(before) == set(s2.method.state_dict())


def test_damaged_saved_session_is_skipped(tmp_path):
    reg = SessionRegistry()
    open_(reg)
    reg.save(tmp_path)
    for p in tmp_path.glob("*.npz"):
        p.write_bytes(b"garbage")
    assert SessionRegistry().restore(tmp_path) == 0
