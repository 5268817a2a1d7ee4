"""Sessions shared by server replicas: a Redis store with leases and fencing tokens.

Several replicas behind one load balancer serve one fleet; a robot whose replica dies reconnects to
another and must carry on with its sequence state (thesis ch. 5.1.3: A-MuSIC's history, active
subset and trigger statistics). Each session lives in Redis under three keys (``<h>`` a hash of
robot and map, as in the file store, so a robot id never becomes part of a key):

- ``<prefix>s:<h>`` a hash ``{data: <encoded snapshot>, fence: <token of its writer>}`` and
  ``<prefix>d:<h>`` a list of **deltas** written since, both expiring ``ttl_ms`` after the last
  write (the session TTL: an idle robot's session goes by itself). A-MuSIC's state is mostly ring
  buffers of the last F frames' similarity vectors (``3 x 26 x N`` floats twice: 75 KB at 111
  places, 0.7 MB at 1000), of which one frame changes one slot; so a write is a delta against the
  previous write (the rows of each array whose bytes changed: about one slot's bytes) and every
  ``full_every``-th write (or the first under a new token) the whole snapshot, which clears the list.
  A reader applies the deltas to the snapshot in order, read in one transaction;
- ``<prefix>l:<h>`` the **lease**: ``"<holder> <token>"``, set with ``SET NX PX`` semantics, so one
  replica at a time steps the session; it expires ``lease_ms`` after its last renewal, so a replica
  killed with SIGKILL gives the session up by itself within that time;
- ``<prefix>f:<h>`` the **fencing counter**: incremented on every new acquisition. A write carries
  the writer's token and is refused unless the counter still equals it (checked and written in one
  Lua script, atomically in Redis), so a replica that stalled past its lease and was replaced can
  never overwrite the newer holder's state: its write fails with :class:`LeaseLost` and its stream
  ends instead of answering from a stale sequence.

The lease is re-entrant for its holder (a second stream of the same robot on the same replica keeps
the token). A refused acquisition raises :class:`SessionBusy` after waiting up to ``wait_s`` for
the lease to expire (the previous holder may be dead). Cost per frame: one ``EVALSHA`` round trip
carrying a delta (measured by ``benchmarks/session_store_cost.py``).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from .session_store import SessionSnapshot, SessionStore, join, pack, split, unpack
from .sessions import LeaseLost, SessionBusy, SessionStoreUnavailable

log = logging.getLogger("vprloc.sessions")
__all__ = ["LeaseLost", "RedisSessionStore", "SessionBusy", "SessionStoreUnavailable", "open_store"]


# KEYS: lease, fence. ARGV: holder, lease_ms. Returns {token, fresh}: fresh=1 on a new acquisition,
# or {0, 0} when another holder's lease is live.
_ACQUIRE = """
local cur = redis.call('GET', KEYS[1])
if cur then
  local sp = string.find(cur, ' ', 1, true)
  if string.sub(cur, 1, sp - 1) == ARGV[1] then
    redis.call('PEXPIRE', KEYS[1], ARGV[2])
    return {tonumber(string.sub(cur, sp + 1)), 0}
  end
  return {0, 0}
end
local token = redis.call('INCR', KEYS[2])
redis.call('SET', KEYS[1], ARGV[1] .. ' ' .. token, 'PX', ARGV[2])
return {token, 1}
"""

# KEYS: lease, fence, session, deltas. ARGV: holder, token, lease_ms, bytes, ttl_ms, mode, deltas_expected.
# Written only while the fence still equals the writer's token (nobody acquired since); the lease
# is renewed (re-set if it had lapsed without anyone taking it). mode 'full' replaces the snapshot
# and clears the deltas; mode 'delta' appends one, only onto this token's own snapshot with the
# expected number of deltas (else -1: write a full one). Returns 1, 0 when fenced off, or -1.
_SAVE = """
if tonumber(redis.call('GET', KEYS[2]) or '0') ~= tonumber(ARGV[2]) then return 0 end
local cur = redis.call('GET', KEYS[1])
local mine = ARGV[1] .. ' ' .. ARGV[2]
if cur and cur ~= mine then return 0 end
if ARGV[6] == 'delta' then
  if redis.call('HGET', KEYS[3], 'fence') ~= ARGV[2] or redis.call('LLEN', KEYS[4]) ~= tonumber(ARGV[7]) then
    return -1
  end
  redis.call('RPUSH', KEYS[4], ARGV[4])
else
  redis.call('HSET', KEYS[3], 'data', ARGV[4], 'fence', ARGV[2])
  redis.call('DEL', KEYS[4])
end
redis.call('SET', KEYS[1], mine, 'PX', ARGV[3])
redis.call('PEXPIRE', KEYS[3], ARGV[5])
redis.call('PEXPIRE', KEYS[4], ARGV[5])
return 1
"""

# KEYS: lease, fence. ARGV: holder, token, lease_ms. Renews a lease still ours; 1 or 0.
_RENEW = """
if tonumber(redis.call('GET', KEYS[2]) or '0') ~= tonumber(ARGV[2]) then return 0 end
local cur = redis.call('GET', KEYS[1])
local mine = ARGV[1] .. ' ' .. ARGV[2]
if cur and cur ~= mine then return 0 end
redis.call('SET', KEYS[1], mine, 'PX', ARGV[3])
return 1
"""

# KEYS: lease. ARGV: holder, token. Deletes the lease only when it is still ours.
_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] .. ' ' .. ARGV[2] then return redis.call('DEL', KEYS[1]) end
return 0
"""


@dataclass
class _Chain:
    token: int
    arrays: dict  # the arrays of the last write (copies: the snapshot owns them)
    deltas: int  # deltas written since the last whole snapshot


_UINT = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}
_DELTA_MAGIC = b"VPRD1"


def frame_arrays(head: dict, arrays: dict[str, np.ndarray]) -> bytes:
    """A delta's bytes: magic, a length-prefixed JSON header (the metadata and each array's name,
    type, shape), then the arrays' raw bytes. Lighter than an ``.npz`` (a zip member per array),
    which matters at one write per frame; numeric types only, so it can hold no code either."""
    index = []
    for name, a in arrays.items():
        if a.dtype.kind not in "biuf":
            raise ValueError(f"session state array {name} is of type {a.dtype}, not numeric")
        index.append([name, a.dtype.str, list(a.shape)])
    header = json.dumps({"head": head, "arrays": index}).encode()
    body = b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())
    return _DELTA_MAGIC + len(header).to_bytes(4, "big") + header + body


def unframe_arrays(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """The (head, arrays) of :func:`frame_arrays`; ValueError for anything else."""
    try:
        if not data.startswith(_DELTA_MAGIC):
            raise ValueError("no delta header")
        n = int.from_bytes(data[5:9], "big")
        header = json.loads(data[9:9 + n].decode())
        offset, arrays = 9 + n, {}
        for name, dtype, shape in header["arrays"]:
            dt = np.dtype(dtype)
            if dt.kind not in "biuf":
                raise ValueError(f"array type {dtype}")
            count = int(np.prod(shape, dtype=np.int64))
            size = count * dt.itemsize
            if offset + size > len(data):
                raise ValueError("truncated")
            arrays[str(name)] = np.frombuffer(data, dtype=dt, count=count, offset=offset).reshape(shape)
            offset += size
        if offset != len(data):
            raise ValueError("trailing bytes")
        return header["head"], arrays
    except (KeyError, TypeError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"not a session delta ({type(exc).__name__})") from None


def _rows(a: np.ndarray) -> np.ndarray:
    """``a`` as a 2-D array of rows along its last axis."""
    return np.ascontiguousarray(a).reshape(-1, a.shape[-1])


def make_delta(meta: dict, arrays: dict[str, np.ndarray], previous: dict[str, np.ndarray]) -> bytes | None:
    """``arrays`` as a delta against ``previous``: an array of two or more axes with the shape and type
    of its previous self goes as the rows (along the last axis) whose bytes changed and their
    indices, so a ring buffer's new slot costs its own bytes; any other array goes whole. None when
    the arrays' names differ (then a whole snapshot is written)."""
    if arrays.keys() != previous.keys():
        return None
    parts = {}
    for name, new in arrays.items():
        old = previous[name]
        if new.ndim < 2 or new.shape != old.shape or new.dtype != old.dtype or new.size == 0:
            parts[f"f{name}"] = new
            continue
        a, b = _rows(new), _rows(old)
        same_size = _UINT.get(a.dtype.itemsize, np.uint8)  # compared as bits: NaN == NaN, -0.0 != 0.0
        changed = np.flatnonzero(np.any(a.view(same_size) != b.view(same_size), axis=1))
        parts[f"i{name}"] = changed.astype(np.int32)
        parts[f"v{name}"] = a[changed]
    return frame_arrays({"delta": 1, "meta": meta}, parts)


def apply_delta(arrays: dict[str, np.ndarray], delta: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """The (metadata, arrays) after one :func:`make_delta`; ValueError when it does not fit."""
    head, parts = unframe_arrays(delta)
    names = {k[1:] for k in parts if k[0] in "fi"}
    if head.get("delta") != 1 or names != arrays.keys():
        raise ValueError("a session delta that does not fit its snapshot")
    out = {}
    for name in names:
        if f"f{name}" in parts:
            out[name] = parts[f"f{name}"]
            continue
        old, index, rows = arrays[name], parts[f"i{name}"], parts.get(f"v{name}")
        table = _rows(old).copy()
        if (rows is None or rows.dtype != old.dtype or rows.shape != (len(index), table.shape[1])
                or (len(index) and (index.min() < 0 or index.max() >= len(table)))):
            raise ValueError("a session delta that does not fit its snapshot")
        table[index] = rows
        out[name] = table.reshape(old.shape)
    return head["meta"], out


def holder_id() -> str:
    """Who holds a lease: host, process and a random part (a restarted process is a new holder)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class RedisSessionStore(SessionStore):
    """The :class:`SessionStore` of replicas: snapshots, leases and fencing tokens in one Redis.

    Args:
        url: ``redis://host:port/db`` (``rediss://`` for TLS), as ``--session-store`` takes it.
        prefix: key prefix (tests use a unique one each).
        lease_ms: a lease not renewed for this long expires (a dead replica's robots move after it).
        ttl_s: a snapshot not written for this long expires (the session TTL).
        wait_s: how long :meth:`acquire` waits for another holder's lease to lapse.
    """

    shared = True

    def __init__(self, url: str, *, prefix: str = "vprloc:", lease_ms: int = 3000, ttl_s: float = 300.0,
                 wait_s: float | None = None, holder: str | None = None, timeout_s: float = 2.0,
                 full_every: int = 32):
        import redis

        parts = urlsplit(url)
        if parts.scheme not in ("redis", "rediss", "unix"):
            raise ValueError(f"session store URL must be redis://, rediss:// or unix://, got '{parts.scheme}://'")
        self.url = url
        self.prefix = prefix
        self.lease_ms = int(lease_ms)
        self.ttl_ms = int(ttl_s * 1000)
        self.wait_s = self.lease_ms / 1000 + 0.5 if wait_s is None else float(wait_s)
        self.holder = holder or holder_id()
        self.full_every = max(1, int(full_every))  # 1: every write a whole snapshot
        self._chains: dict[tuple[str, str], _Chain] = {}  # what this holder last wrote, per session
        self._chains_lock = threading.Lock()
        self._errors = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)
        self.redis = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
                                          health_check_interval=30)
        self._acquire = self.redis.register_script(_ACQUIRE)
        self._save = self.redis.register_script(_SAVE)
        self._renew = self.redis.register_script(_RENEW)
        self._release = self.redis.register_script(_RELEASE)

    # -- keys ------------------------------------------------------------------------------------
    def _hash(self, robot_id: str, map_id: str) -> str:
        return hashlib.sha256(json.dumps([robot_id, map_id]).encode()).hexdigest()[:32]

    def _keys(self, robot_id: str, map_id: str) -> tuple[str, str, str, str]:
        h = self._hash(robot_id, map_id)
        return f"{self.prefix}l:{h}", f"{self.prefix}f:{h}", f"{self.prefix}s:{h}", f"{self.prefix}d:{h}"

    def _call(self, fn, *args, **kw):
        try:
            return fn(*args, **kw)
        except self._errors as exc:
            raise SessionStoreUnavailable(f"the shared session store does not answer ({type(exc).__name__})") \
                from None

    def ping(self) -> bool:
        try:
            return bool(self.redis.ping())
        except self._errors:
            return False

    # -- leases ----------------------------------------------------------------------------------
    def try_acquire(self, robot_id: str, map_id: str) -> tuple[int, bool] | None:
        """(token, fresh) when this holder now holds the lease, None when another one does."""
        lease, fence, _, _ = self._keys(robot_id, map_id)
        token, fresh = self._call(self._acquire, keys=[lease, fence], args=[self.holder, self.lease_ms])
        return (int(token), bool(fresh)) if token else None

    def acquire(self, robot_id: str, map_id: str) -> tuple[int, bool]:
        """Take the robot's lease, waiting up to ``wait_s`` for another holder's to lapse;
        :class:`SessionBusy` if it does not."""
        deadline = time.monotonic() + self.wait_s
        delay = 0.02
        while True:
            got = self.try_acquire(robot_id, map_id)
            if got is not None:
                return got
            if time.monotonic() >= deadline:
                raise SessionBusy(f"robot '{robot_id}' on map '{map_id}' is streaming through another server "
                                  "replica; reconnect once that stream has ended")
            time.sleep(delay)
            delay = min(delay * 2, 0.2)

    def renew(self, robot_id: str, map_id: str, token: int) -> bool:
        lease, fence, _, _ = self._keys(robot_id, map_id)
        return bool(self._call(self._renew, keys=[lease, fence], args=[self.holder, token, self.lease_ms]))

    def release(self, robot_id: str, map_id: str, token: int) -> None:
        lease = self._keys(robot_id, map_id)[0]
        with self._chains_lock:
            self._chains.pop((robot_id, map_id), None)
        self._call(self._release, keys=[lease], args=[self.holder, token])

    # -- snapshots -------------------------------------------------------------------------------
    def fetch(self, robot_id: str, map_id: str) -> tuple[SessionSnapshot, int] | None:
        """The stored snapshot (its deltas applied) and the token of its writer (None: none, or
        unreadable). Snapshot and deltas are read in one transaction."""
        _, _, key, deltas_key = self._keys(robot_id, map_id)

        def read():
            pipe = self.redis.pipeline(transaction=True)
            pipe.hmget(key, ["data", "fence"])
            pipe.lrange(deltas_key, 0, -1)
            return pipe.execute()

        (data, fence), deltas = self._call(read)
        if data is None:
            return None
        try:
            meta, arrays = unpack(data)
            for delta in deltas:
                meta, arrays = apply_delta(arrays, delta)
            return join(meta, arrays), int(fence or 0)
        except ValueError as exc:  # costs that robot its sequence history, nothing more
            log.warning("skipping the shared session of robot %s on %s: %s", robot_id, map_id, exc)
            return None

    def write(self, snapshot: SessionSnapshot, token: int) -> None:
        """Store ``snapshot`` under the lease ``token`` (renewing it): a delta against this holder's
        previous write, or every ``full_every``-th time the whole snapshot; :class:`LeaseLost` if
        another holder acquired the session since."""
        key = (snapshot.robot_id, snapshot.map_id)
        keys = list(self._keys(*key))
        meta, arrays = split(snapshot)
        with self._chains_lock:
            chain = self._chains.pop(key, None)
        result = -1
        if chain is not None and chain.token == token and chain.deltas + 1 < self.full_every:
            delta = make_delta(meta, arrays, chain.arrays)
            if delta is not None:
                result = self._call(self._save, keys=keys, args=[self.holder, token, self.lease_ms, delta,
                                                                 self.ttl_ms, "delta", chain.deltas])
                deltas = chain.deltas + 1
        if result == -1:  # no chain to extend (first write, new token, full_every reached, shapes changed)
            result = self._call(self._save, keys=keys, args=[self.holder, token, self.lease_ms, pack(meta, arrays),
                                                             self.ttl_ms, "full", 0])
            deltas = 0
        if result != 1:
            raise LeaseLost(f"robot '{snapshot.robot_id}' on map '{snapshot.map_id}' was taken over by another "
                            "server replica; reconnect to resume")
        with self._chains_lock:
            self._chains[key] = _Chain(token, arrays, deltas)

    # -- SessionStore ------------------------------------------------------------------------------
    def save(self, snapshot: SessionSnapshot) -> None:
        """Unfenced writes are refused: replicas write through :meth:`write` with their token."""
        raise NotImplementedError("RedisSessionStore writes need a lease token: use write()")

    def delete(self, robot_id: str, map_id: str) -> None:
        """Nothing: a snapshot expires by its own TTL, and a replica never deletes another's session."""

    def load(self) -> Iterator[SessionSnapshot]:
        """Nothing at start: each session is read when its robot opens it (:meth:`fetch`)."""
        return iter(())

    def clear(self) -> int:
        """Delete every key under the prefix (tests and benchmarks); returns how many."""
        n = 0
        for key in self.redis.scan_iter(match=f"{self.prefix}*", count=500):
            n += self.redis.delete(key)
        return n

    def close(self) -> None:
        self.redis.close()


def open_store(url: str, **kw) -> RedisSessionStore:
    """The shared store named by ``--session-store`` (checked: it must answer a PING)."""
    store = RedisSessionStore(url, **kw)
    if not store.ping():
        raise SessionStoreUnavailable(f"no Redis answers at {urlsplit(url).hostname}:{urlsplit(url).port or 6379}")
    return store
