"""The shared session store against a real Redis (VPRLOC_TEST_REDIS_URL, default 127.0.0.1:6379 db 15, never
db 0): round trip, leases, fencing.

Each test uses a key prefix of its own and deletes its keys afterwards. Skipped, saying why, when no
Redis answers there.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

from service.serving.redis_store import RedisSessionStore, open_store
from service.serving.session_store import SessionSnapshot
from service.serving.sessions import (
    LeaseLost,
    SessionBusy,
    SessionNotFound,
    SessionNotYours,
    SessionRegistry,
    SessionStoreUnavailable,
)
from tests.support.isolation import redis_key_prefix, test_redis_url
from tests.serving.test_sessions import KEY_A, KEY_B, feed, open_

REDIS_URL = test_redis_url()  # VPRLOC_TEST_REDIS_URL, never db 0


@pytest.fixture
def make_store():
    """``make_store(**kw)``: a store on one per-test prefix (each call a new holder, as a replica is)."""
    prefix = redis_key_prefix()
    stores = []

    def make(**kw):
        store = RedisSessionStore(REDIS_URL, prefix=prefix, **kw)
        if not store.ping():
            pytest.skip(f"no Redis at {REDIS_URL} (set VPRLOC_TEST_REDIS_URL)")
        stores.append(store)
        return store

    yield make
    if stores:
        stores[0].clear()
        assert not list(stores[0].redis.scan_iter(match=f"{prefix}*"))
    for store in stores:
        store.close()


def snapshot(robot="r1", frames=3, marker=1.0) -> SessionSnapshot:
    return SessionSnapshot(robot_id=robot, map_id="map", map_version=1, session_id="s1", owner_key_id=1,
                           owner_prefix="AAAAAAAA", options={"techniques": ["a", "b"], "latency_budget_ms": 0.0,
                                                             "method": "a_music"},
                           frames=frames, dropped=0, last_seen=1000.0,
                           state={"history": np.full((4, 3), marker, np.float32), "active": ["a"], "n": 7})


def test_round_trip_under_a_lease(make_store):
    store = make_store()
    token, fresh = store.acquire("r1", "map")
    assert fresh and token >= 1
    store.write(snapshot(marker=2.5), token)
    got, writer = store.fetch("r1", "map")
    assert writer == token and got.frames == 3 and got.state["active"] == ["a"] and got.state["n"] == 7
    np.testing.assert_array_equal(got.state["history"], np.full((4, 3), 2.5, np.float32))
    assert store.fetch("r2", "map") is None
    # re-entrant for its holder: the same token, not a new acquisition
    assert store.acquire("r1", "map") == (token, False)


def test_writes_are_deltas_between_whole_snapshots_and_read_back_exactly(make_store):
    """A ring buffer with one slot changing per write, as A-MuSIC's: each write is a delta of about
    one slot's bytes, every ``full_every``-th a whole snapshot; any reader sees the latest state."""
    writer, reader = make_store(full_every=4), make_store()
    token, _ = writer.acquire("r1", "map")
    ring = np.zeros((3, 26, 1000), np.float32)
    rng = np.random.default_rng(0)
    sent = []
    for frame in range(11):
        ring[:, frame % 26] = rng.standard_normal((3, 1000))
        snap = snapshot(frames=frame)
        snap.state = {"raw": ring.copy(), "frame_of": np.arange(26) + frame, "active": ["a"]}
        writer.write(snap, token)
        _, _, key, deltas = writer._keys("r1", "map")
        sent.append(sum(len(d) for d in writer.redis.lrange(deltas, -1, -1)) if frame % 4 else
                    len(writer.redis.hget(key, "data")))
        assert writer.redis.llen(deltas) == frame % 4
        got, _ = reader.fetch("r1", "map")
        assert got.frames == frame and got.state["active"] == ["a"]
        np.testing.assert_array_equal(got.state["raw"], ring)
        np.testing.assert_array_equal(got.state["frame_of"], np.arange(26) + frame)
    whole, delta = sent[0], max(sent[1:4])
    print(f"\nwhole snapshot {whole} bytes, delta {delta} bytes")
    assert delta < whole / 10  # one slot of 26 changed, plus the small arrays and the metadata


def test_a_second_holder_is_refused_the_lease(make_store):
    first, second = make_store(), make_store(wait_s=0)
    token, _ = first.acquire("r1", "map")
    assert second.try_acquire("r1", "map") is None
    with pytest.raises(SessionBusy):
        second.acquire("r1", "map")
    first.release("r1", "map", token)
    got, fresh = second.acquire("r1", "map")
    assert fresh and got == token + 1


def test_an_expired_lease_lets_another_holder_take_over_and_fences_the_old_one(make_store):
    first = make_store(lease_ms=300)
    second = make_store(lease_ms=300, wait_s=10)
    old, _ = first.acquire("r1", "map")
    first.write(snapshot(frames=3, marker=1.0), old)
    new, fresh = second.acquire("r1", "map")  # waits until the first holder's lease lapses (no renewal)
    assert fresh and new == old + 1
    with pytest.raises(LeaseLost):  # the stalled writer's token is stale: refused, nothing written
        first.write(snapshot(frames=99, marker=9.0), old)
    assert not first.renew("r1", "map", old)
    got, writer = second.fetch("r1", "map")
    assert writer == old and got.frames == 3  # still the first holder's last good write
    second.write(snapshot(frames=4, marker=4.0), new)
    assert second.fetch("r1", "map")[0].frames == 4
    first.release("r1", "map", old)  # releasing with a stale token leaves the new holder's lease alone
    assert first.try_acquire("r1", "map") is None


def test_a_stale_token_is_refused_even_after_the_lease_lapsed_unclaimed(make_store):
    """A write is fenced on the counter, not only on the lease key: token 1 after token 2 was issued
    and released never writes."""
    first, second = make_store(lease_ms=200), make_store(lease_ms=200, wait_s=5)
    old, _ = first.acquire("r1", "map")
    new, _ = second.acquire("r1", "map")
    second.release("r1", "map", new)
    with pytest.raises(LeaseLost):
        first.write(snapshot(), old)
    assert second.fetch("r1", "map") is None


def test_registries_on_one_store_resume_each_others_sessions(make_store):
    """Two replicas' registries: one streams a robot, the other is refused while it does, then resumes
    the sequence exactly where the first left it once the stream ended."""
    one = SessionRegistry(store=make_store())
    two = SessionRegistry(store=make_store(wait_s=0))
    session, resumed = open_(one, hold=True)
    assert not resumed and session.lease_token
    feed(session, 6)
    session.frames = 6
    assert one.write_through(session)
    with pytest.raises(SessionBusy):  # never two replicas stepping one robot at once
        open_(two, hold=True)
    state = session.method.state_dict()
    one.release(session)  # the last stream's end gives the lease up
    moved, resumed = open_(two, hold=True)
    assert resumed and moved.frames == 6 and moved.session_id == session.session_id
    assert moved.lease_token > session.lease_token
    _assert_same_state(moved.method.state_dict(), state)
    with pytest.raises(LeaseLost):  # the first replica's copy is fenced off
        session.frames += 1
        one.write_through(session, force=True)
    feed(moved, 2)
    moved.frames = 8
    two.write_through(moved)
    two.release(moved)
    back, resumed = open_(one, hold=True)  # the first replica's local copy is stale: the store's wins
    assert resumed and back.frames == 8 and back is not session
    one.release(back)


def test_any_replica_reads_and_resets_the_stored_session(make_store):
    """GetSession / ResetSession on a replica that does not hold the robot: read from the store; the
    reset is written under a lease of its own (refused while another replica streams the robot)."""
    one, two = SessionRegistry(store=make_store()), SessionRegistry(store=make_store(wait_s=0))
    session, _ = open_(one, hold=True)
    feed(session, 5)
    session.frames = 5
    one.write_through(session)
    seen = two.get("r1", "map", caller=KEY_A)
    assert seen.detached and seen.frames == 5 and seen.session_id == session.session_id
    assert seen.active() == session.active()
    with pytest.raises(SessionNotYours):
        two.get("r1", "map", caller=KEY_B)
    with pytest.raises(SessionBusy):  # replica one is streaming it
        two.reset("r1", "map", caller=KEY_A)
    one.release(session)
    two.reset("r1", "map", caller=KEY_A)
    back, resumed = open_(one, hold=True)  # the reset written by replica two wins over one's copy
    assert resumed and back.frames == 0
    one.release(back)
    with pytest.raises(SessionNotFound):
        two.get("nobody", "map", caller=KEY_A)


def test_ownership_holds_across_replicas_and_a_refusal_gives_the_lease_back(make_store):
    one, two = SessionRegistry(store=make_store()), SessionRegistry(store=make_store(wait_s=0))
    session, _ = open_(one, hold=True, caller=KEY_A)
    session.frames = 1
    one.release(session)
    with pytest.raises(SessionNotYours):
        open_(two, hold=True, caller=KEY_B)
    open_(one, hold=True, caller=KEY_A)  # the refused open did not keep the lease


def test_concurrent_opens_on_two_replicas_leave_one_holder(make_store):
    regs = [SessionRegistry(store=make_store(wait_s=0)) for _ in range(2)]
    start = threading.Barrier(2)
    won, refused = [], []

    def run(reg):
        start.wait()
        try:
            won.append(open_(reg, hold=True)[0])
        except SessionBusy:
            refused.append(reg)

    threads = [threading.Thread(target=run, args=(reg,)) for reg in regs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(won) == 1 and len(refused) == 1


def test_the_store_url_and_an_absent_redis_are_refused(tmp_path):
    with pytest.raises(ValueError, match="redis://"):
        RedisSessionStore("http://127.0.0.1:6379/0")
    with pytest.raises(SessionStoreUnavailable):
        open_store("redis://127.0.0.1:1/0", timeout_s=0.5)
    store = RedisSessionStore("redis://127.0.0.1:1/0", timeout_s=0.5)
    with pytest.raises(SessionStoreUnavailable):
        store.try_acquire("r1", "map")


def test_unfenced_saves_are_refused(make_store):
    with pytest.raises(NotImplementedError):
        make_store().save(snapshot())


def _assert_same_state(a, b):
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _assert_same_state(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same_state(x, y)
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b)
    else:
        assert a == b or (np.isnan(a) and np.isnan(b))
