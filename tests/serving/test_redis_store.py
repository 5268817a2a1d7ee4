"""The shared session store against a real Redis (VPRLOC_TEST_REDIS_URL, default 127.0.0.1:6379 db 15, never
db 0): round trip, leases, fencing.

Each test uses a key prefix of its own and deletes its keys afterwards. Skipped, saying why, when no
Redis answers there.
"""
from __future__ import annotations

import threading
import tracemalloc
import zipfile
import io

import numpy as np
import pytest

from service.serving.redis_store import RedisSessionStore, open_store
from service.serving.session_store import SessionSnapshot
from service.serving.sessions import (
    scoped_robot_id,
    LeaseLost,
    SessionBusy,
    SessionNotFound,
    SessionRegistry,
    SessionStoreUnavailable,
)
from service.serving.sessions import SessionOptions
from tests.support.isolation import redis_key_prefix, test_redis_url
from tests.serving.test_sessions import KEY_A, KEY_B, feed, open_

TECHS3 = ("t1", "t2", "t3")

REDIS_URL = test_redis_url()  # VPRLOC_TEST_REDIS_URL, never db 0
SECRET = b"the replicas' shared test secret"


@pytest.fixture
def make_store():
    """``make_store(**kw)``: a store on one per-test prefix (each call a new holder, as a replica is)."""
    prefix = redis_key_prefix()
    stores = []

    def make(**kw):
        store = RedisSessionStore(REDIS_URL, prefix=prefix, **{"secret": SECRET, **kw})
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


def _stream(reg, session, frames, places, rng, write=True):
    """``frames`` frames of a robot along the route: A-MuSIC steps, the registry writes through."""
    for _ in range(frames):
        where = session.frames % places
        bump = np.exp(-0.5 * ((np.arange(places) - where) / 2.0) ** 2).astype(np.float32) * 3
        with session.lock:
            session.method.step({t: rng.standard_normal(places).astype(np.float32) + bump
                                 for t in session.method.wanted()})
        session.frames += 1
        session.changes += 1
        if write:
            reg.write_through(session)


@pytest.mark.parametrize("write_every", [1, 3])
def test_writes_are_the_new_ring_rows_and_read_back_bit_identical(make_store, write_every):
    """A-MuSIC at 1000 places: after a first whole write each write-through sends the metadata and one
    ring row per technique that scored the frame (read from the live buffers), never the whole state;
    a reader on another store rebuilds the state bit for bit, across resets and write_every > 1."""
    writer, reader = make_store(), make_store()
    reg = SessionRegistry(store=writer, write_every=write_every)
    session, _ = reg.open("r1", "map", 1, 1000, TECHS3, SessionOptions(), caller=KEY_A, hold=True)
    rng = np.random.default_rng(0)
    sizes = []
    for step in range(60):
        if step == 30:
            reg.reset("r1", "map", caller=KEY_A)  # ring frame ids start again: written whole once
        _stream(reg, session, 1, 1000, rng)
        if session.saved_frames == session.frames:
            sizes.append((step, *writer.last_write, len(session.active())))
            got, token = reader.fetch(session.robot_id, "map")  # the registry names it within its key
            assert token == session.lease_token and got.frames == session.frames
            _assert_same_state(got.state, session.method.state_dict())
    full = [n for _, mode, n, _ in sizes if mode == "full"]
    rows = [(n, active) for _, mode, n, active in sizes if mode == "rows"]
    assert len(full) <= 2 and len(rows) >= 60 // write_every - 3
    whole = max(full)
    assert whole > 1_900_000  # 3 x 81 rows (F = 80) of 1000 + 1002 float32 and the rest
    row_bytes = (1000 + 1002) * 4 + 16 + 8 + 32  # raw, wmax, mu, sd, frame id, signature
    for n, active in rows:  # the rows of the frames since the last write, plus metadata and small arrays
        assert n <= write_every * 3 * row_bytes + 20_000, (n, active)
    print(f"\nwhole {whole} bytes, row writes {min(n for n, _ in rows)}..{max(n for n, _ in rows)} bytes")
    reg.release(session)


def test_a_forged_owner_or_a_moved_row_is_refused(make_store):
    """Fields are signed with the replicas' secret: an owner edited in Redis, a row copied from another
    robot's session or an old row replayed make the stored session unreadable (the robot starts
    afresh, the forger's key gets nothing); a store with another secret reads nothing."""
    store = make_store()
    reg = SessionRegistry(store=store)
    R1, R2 = scoped_robot_id(KEY_A.key_id, "r1"), scoped_robot_id(KEY_A.key_id, "r2")  # the registry's names
    rng = np.random.default_rng(1)
    for robot in ("r1", "r2"):
        s, _ = reg.open(robot, "map", 1, 100, TECHS3, SessionOptions(), caller=KEY_A, hold=True)
        _stream(reg, s, 5, 100, rng)
        reg.release(s)
    key1, key2 = store._keys(R1, "map")[2], store._keys(R2, "map")[2]
    assert store.fetch(R1, "map") is not None
    assert make_store(secret=b"another deployment's secret").fetch(R1, "map") is None

    old_row = store.redis.hget(key1, "r0:3")
    store.redis.hset(key1, "r0:3", store.redis.hget(key2, "r0:3"))  # another robot's row, same slot
    assert store.fetch(R1, "map") is None
    store.redis.hset(key1, "r0:3", old_row)
    assert store.fetch(R1, "map") is not None
    s, _ = reg.open("r1", "map", 1, 100, TECHS3, SessionOptions(), caller=KEY_A, hold=True)
    stale = store.redis.hget(key1, "r0:5")
    _stream(reg, s, 81, 100, rng)  # every slot rewritten (F = 80)
    fresh = store.redis.hget(key1, "r0:5")
    store.redis.hset(key1, "r0:5", stale)  # a row this session really wrote, 81 frames ago
    assert store.fetch(R1, "map") is None
    store.redis.hset(key1, "r0:5", fresh)
    reg.release(s)
    assert store.fetch(R1, "map")[0].frames == 86

    m = store.redis.hget(key1, "m")
    forged = m.replace(b'"owner_key_id": 1', b'"owner_key_id": 2')
    assert forged != m
    store.redis.hset(key1, "m", forged)
    assert store.fetch(R1, "map") is None
    other = SessionRegistry(store=make_store(wait_s=0))
    taken, resumed = other.open("r1", "map", 1, 100, TECHS3, SessionOptions(), caller=KEY_B, hold=True)
    assert not resumed and taken.frames == 0  # a fresh session: nothing of key A's robot handed over
    other.release(taken)


def _deflate_bomb(size: int) -> bytes:
    """An ``.npz``-shaped zip of about 1 MB whose one member inflates to ``size`` bytes of zeros."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as z:
        with z.open("meta.npy", "w", force_zip64=True) as f:
            chunk = bytes(16 << 20)
            for _ in range(size // len(chunk)):
                f.write(chunk)
    return buffer.getvalue()


def test_planted_giants_are_refused_without_being_read_or_inflated(make_store, tmp_path):
    """A 1 GiB deflated member in a 1 MiB blob (issue 22, 6), refused without inflating wherever it is
    planted: in Redis (a field of its own, or the record), in a file checkpoint; a stored session over
    the store's size bound is refused inside Redis, unsent; a record declaring 1 GiB of arrays (signed,
    as by a replica with a bug) is refused before anything is allocated."""
    from service.serving.session_store import FileSessionStore, SessionSnapshot, encode, pack, unpack

    bomb = _deflate_bomb(1 << 30)
    assert len(bomb) < 2 << 20
    store = make_store(max_bytes=4 << 20)
    reg = SessionRegistry(store=store)
    s, _ = reg.open("r1", "map", 1, 100, TECHS3, SessionOptions(), caller=KEY_A, hold=True)
    _stream(reg, s, 3, 100, np.random.default_rng(2))
    reg.release(s)
    key = store._keys("r1", "map")[2]
    files = FileSessionStore(tmp_path)
    files.folder.mkdir(exist_ok=True)
    (tmp_path / f"{'0' * 32}.session").write_bytes(bomb)
    tracemalloc.start()
    try:
        store.redis.hset(key, "m", bomb)
        assert store.fetch("r1", "map") is None
        store.redis.hset(key, "m", store._mac(key, b"m", bomb) + bomb)  # even signed
        assert store.fetch("r1", "map") is None
        with pytest.raises(ValueError, match="compressed"):
            unpack(bomb)
        assert list(files.load()) == []
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 << 20, f"{peak / 2**20:.0f} MiB allocated reading the bomb"

    store.redis.hset(key, "m", bytes(5 << 20))  # over max_bytes: Redis refuses to send it
    assert store.fetch("r1", "map") is None
    snap = SessionSnapshot(robot_id="r1", map_id="map", map_version=1, session_id="s", owner_key_id=1,
                           owner_prefix="AAAAAAAA", options={}, frames=0, dropped=0, last_seen=0.0,
                           state={"sic_frame_of": np.zeros((1, 2), np.int64),
                                  "sic_raw": np.zeros((1, 2, 4), np.float32)})
    pending = store.prepare(snap, 1)
    fields = dict(zip(pending.fields[0::2], pending.fields[1::2]))
    body = fields[b"m"][32:].replace(b"[1, 2, 4]", b"[1, 2, 134217728]")
    store.redis.delete(key)
    store.redis.hset(key, mapping={b"m": store._mac(key, b"m", body) + body,
                                   **{k: v for k, v in fields.items() if k != b"m"}})
    tracemalloc.start()
    try:
        assert store.fetch("r1", "map") is None
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20
    # and a real snapshot still reads back through the hardened archive reader
    assert unpack(encode(snap))[0]["robot_id"] == "r1"
    assert unpack(pack({"format": 1}, {"x": np.arange(3)}))[1]["x"].tolist() == [0, 1, 2]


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
    with pytest.raises(SessionNotFound):  # another key's r1 is another session (none here)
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


def test_a_robot_id_is_per_key_across_replicas(make_store):
    """Key B naming key A's robot on another replica gets a session (and a lease) of its own: A's
    session is neither resumed by B nor blocked by B's stream."""
    one, two = SessionRegistry(store=make_store()), SessionRegistry(store=make_store(wait_s=0))
    session, _ = open_(one, hold=True, caller=KEY_A)
    session.frames = 1
    one.release(session)
    other, resumed = open_(two, hold=True, caller=KEY_B)
    assert not resumed and other.owner_key_id == KEY_B.key_id and other.session_id != session.session_id
    again, resumed = open_(one, hold=True, caller=KEY_A)  # B's lease is on B's own session
    assert again.owner_key_id == KEY_A.key_id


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
