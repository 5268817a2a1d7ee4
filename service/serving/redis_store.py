"""Sessions shared by server replicas: a Redis store with leases, fencing tokens and signed fields.

Several replicas behind one load balancer serve one fleet; a robot whose replica dies reconnects to
another and must carry on with its sequence state (thesis ch. 5.1.3: A-MuSIC's history, active
subset and trigger statistics). Each session lives in Redis under three keys (``<h>`` a hash of
robot and map, as in the file store, so a robot id never becomes part of a key):

- ``<prefix>s:<h>`` a Redis hash, expiring ``ttl_ms`` after the last write (the session TTL: an
  idle robot's session goes by itself). A-MuSIC's state is mostly ring buffers of the last F+1
  frames' similarity vectors (``3 x 26 x N`` floats twice: 0.6 MB at 1000 places), of which one frame
  changes one slot per technique that scored it. So each **ring row** (technique, slot) is a field
  of its own, ``r<g>:<i>``, holding its frame id and that row of every ring array
  (``SICBank.state_arrays``); the field ``m`` holds the metadata, the small arrays and the layout
  (every array's type and shape, which arrays are rings). A write sends ``m`` and the rows whose
  frame changed since this holder's previous write, read straight from the live ring buffers
  (:meth:`RedisSessionStore.prepare`): O(new frame) at every map size, no copy or diff of the whole
  state. The first write under a new lease, after a reset or into a new session writes every field.
- **Signed.** Every field is ``HMAC-SHA256(secret, session key, field name, bytes)`` followed by its
  bytes; the secret is shared by the replicas (:func:`load_secret`), never stored in Redis. A field
  that does not verify (a forged owner, a row moved from another session), a row whose frame id is
  not the one the signed ``m`` records (an old row replayed), or a layout that does not fit makes the
  whole session unreadable: the robot starts afresh, the forger gains nothing. What remains possible
  to someone who can write to Redis is replaying a whole older state of the same session (or
  deleting it): the sequence goes back, the owner stays.
- **Bounded.** A stored session of more than ``max_bytes`` (or more fields than a session has) is
  refused inside Redis, unsent; the fields are read one by one, declared types numeric and declared
  shapes within ``max_bytes`` before anything is allocated; nothing is compressed, so nothing inflates.
- ``<prefix>l:<h>`` the **lease**: ``"<holder> <token>"``, set with ``SET NX PX`` semantics, so one
  replica at a time steps the session; it expires ``lease_ms`` after its last renewal, so a replica
  killed with SIGKILL gives the session up by itself within that time;
- ``<prefix>f:<h>`` the **fencing counter**: incremented on every new acquisition. A write carries
  the writer's token and is refused unless the counter still equals it (checked and written in one
  Lua script, atomically in Redis), so a replica that stalled past its lease and was replaced can
  never overwrite the newer holder's state: its write fails with :class:`LeaseLost` and its stream
  ends instead of answering from a stale sequence. Row writes go only onto the same token's own
  full write (the hash's ``fence`` field), so a reader always sees one writer's consistent state.

The lease is re-entrant for its holder (a second stream of the same robot on the same replica keeps
the token). A refused acquisition raises :class:`SessionBusy` after waiting up to ``wait_s`` for
the lease to expire (the previous holder may be dead). Cost per frame: one ``EVALSHA`` round trip
carrying the new rows (measured by ``benchmarks/session_store_cost.py``).
"""
from __future__ import annotations

import hashlib
import hmac
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from .session_store import ARRAY_KEY, MAX_MEMBERS, MAX_STATE_BYTES, SessionSnapshot, SessionStore, join, split
from .sessions import LeaseLost, SessionBusy, SessionStoreUnavailable

log = logging.getLogger("vprloc.sessions")
__all__ = ["LeaseLost", "RedisSessionStore", "SessionBusy", "SessionStoreUnavailable", "load_secret", "open_store"]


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

# KEYS: lease, fence, session. ARGV: holder, token, lease_ms, ttl_ms, mode, then field, value pairs.
# Written only while the fence still equals the writer's token (nobody acquired since); the lease
# is renewed (re-set if it had lapsed without anyone taking it). mode 'full' replaces the session's
# hash; mode 'rows' writes its fields onto it, only onto this token's own full write (else -1:
# write a full one). Returns 1, 0 when fenced off, or -1.
_SAVE = """
if tonumber(redis.call('GET', KEYS[2]) or '0') ~= tonumber(ARGV[2]) then return 0 end
local cur = redis.call('GET', KEYS[1])
local mine = ARGV[1] .. ' ' .. ARGV[2]
if cur and cur ~= mine then return 0 end
if ARGV[5] == 'rows' then
  if redis.call('HGET', KEYS[3], 'fence') ~= ARGV[2] then return -1 end
else
  redis.call('DEL', KEYS[3])
end
redis.call('HSET', KEYS[3], 'fence', ARGV[2], unpack(ARGV, 6))
redis.call('SET', KEYS[1], mine, 'PX', ARGV[3])
redis.call('PEXPIRE', KEYS[3], ARGV[4])
return 1
"""

# KEYS: session. ARGV: max_fields, max_bytes. The session's hash, or {-1} when it has more fields or
# bytes than a session can (nothing of it is sent, so a planted giant costs this server nothing).
_FETCH = """
local n = redis.call('HLEN', KEYS[1])
if n == 0 then return {} end
if n > tonumber(ARGV[1]) then return {-1} end
local total = 0
for _, f in ipairs(redis.call('HKEYS', KEYS[1])) do
  total = total + redis.call('HSTRLEN', KEYS[1], f) + string.len(f)
  if total > tonumber(ARGV[2]) then return {-1} end
end
return redis.call('HGETALL', KEYS[1])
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


_MAGIC = b"VPRS2"
_MAC = 32  # HMAC-SHA256
_FRAME_ID = np.dtype("<i8")


@dataclass
class _Layout:
    """Where a session's arrays go: ``small`` ones whole in the ``m`` field, ring buffers row by row.

    ``rings[g] = (frame_of, members)``: ``members`` are the arrays whose first two axes are those of
    the integer array ``frame_of`` (technique, slot); row ``i`` of the flattened first two axes of
    every member is stored in the field ``r<g>:<i>`` with the frame id ``frame_of.flat[i]``.
    """

    small: list[str]
    rings: list[tuple[str, list[str]]]
    signature: tuple  # the rings' arrays, types and shapes: rows go onto a write of the same signature
    #: where each ring is in the state: (keys from the state to its dict, the frame_of key, the members' keys)
    places: list[tuple[tuple, str, list[str]]]


@dataclass
class _Chain:
    """What this holder last wrote of one session: under which token and session epoch, in which
    layout, and each ring's ``frame_of`` then (its rows that differ now are the new ones)."""

    token: int
    epoch: int
    layout: _Layout
    frame_of: list[np.ndarray]


@dataclass
class PendingWrite:
    """The bytes of one write (:meth:`RedisSessionStore.prepare`), sent by :meth:`RedisSessionStore.commit`."""

    key: tuple[str, str]
    keys: list[str]
    token: int
    mode: str  # 'full' (the hash replaced) or 'rows' (fields written onto this token's own full write)
    fields: list[bytes]  # name, value, name, value ...
    chain: _Chain | None

    @property
    def nbytes(self) -> int:
        return sum(len(f) for f in self.fields[1::2])


def _rings(plain, arrays: dict[str, np.ndarray], out: list[tuple[str, list[str]]],
           places: list[tuple[tuple, str, list[str]]], at: tuple = ()) -> None:
    """Find the ring buffers of a split state (``SICBank.state_arrays``' layout): in a dict holding
    ``<p>frame_of`` (a 2-D integer array), every other array ``<p>*`` with the same first two axes.
    Only dicts and lists are walked into; ``places`` gets where each ring is (``at``: the keys that
    lead to ``plain``)."""
    if isinstance(plain, list):
        for i, v in enumerate(plain):
            if isinstance(v, (dict, list)):
                _rings(v, arrays, out, places, (*at, i))
        return
    if not isinstance(plain, dict) or set(plain) == {ARRAY_KEY}:
        return
    refs: dict[str, str] = {}
    inner = []
    for k, v in plain.items():
        if isinstance(v, dict):
            if len(v) == 1 and ARRAY_KEY in v:
                refs[k] = v[ARRAY_KEY]
            else:
                inner.append(k)
        elif isinstance(v, list):
            inner.append(k)
    for k, name in refs.items():
        fo = arrays[name]
        if not k.endswith("frame_of") or fo.ndim != 2 or fo.dtype.kind not in "iu" or fo.size == 0:
            continue
        p = k[: -len("frame_of")]
        keys = [kk for kk, m in refs.items() if kk != k and kk.startswith(p)
                and arrays[m].ndim >= 2 and arrays[m].shape[:2] == fo.shape]
        if keys:
            out.append((name, [refs[kk] for kk in keys]))
            places.append((at, k, keys))
    for k in inner:
        _rings(plain[k], arrays, out, places, (*at, k))


def layout_of(meta: dict, arrays: dict[str, np.ndarray], known: _Layout | None = None) -> _Layout:
    """Which arrays of a split snapshot are ring buffers (stored row by row) and which go whole into
    the record. ``known``: this session's layout at its previous write, kept without a walk when the
    state still holds the same arrays at the same keys with the same types and shapes (a session's
    layout changes only with its structure: that is what a write-through pays per frame otherwise)."""
    for name, a in arrays.items():
        if a.dtype.kind not in "biuf":
            raise ValueError(f"session state array {name} is of type {a.dtype}, not numeric")
    if known is not None and _still(known, meta.get("state"), arrays):
        rings, places = known.rings, known.places
    else:
        rings, places = [], []
        _rings(meta.get("state"), arrays, rings, places)
    in_ring = {m for _, members in rings for m in members}
    small = [n for n in arrays if n not in in_ring]
    return _Layout(small, rings, _signature(rings, arrays), places)


def _signature(rings: list[tuple[str, list[str]]], arrays: dict[str, np.ndarray]) -> tuple:
    return tuple((fo, arrays[fo].shape, tuple((m, arrays[m].dtype.str, arrays[m].shape) for m in members))
                 for fo, members in rings)


def _still(layout: _Layout, state, arrays: dict[str, np.ndarray]) -> bool:
    """Whether ``state`` (split) has ``layout``'s rings where it had them: each ring's dict at the same
    keys, its ``frame_of`` and members under the same keys naming the same arrays, of the same
    types and shapes. Then the walk would find these rings again (it may find more: a new array
    under a ring's prefix stays whole in the record, which any reader reads)."""
    try:
        for (fo, members), (at, fo_key, keys) in zip(layout.rings, layout.places, strict=True):
            d = state
            for k in at:
                d = d[k]
            if d[fo_key] != {ARRAY_KEY: fo} or arrays[fo].dtype.kind not in "iu":
                return False
            if any(d[k] != {ARRAY_KEY: m} for k, m in zip(keys, members, strict=True)):
                return False
        return _signature(layout.rings, arrays) == layout.signature
    except (KeyError, IndexError, TypeError):
        return False


def _rows(a: np.ndarray) -> np.ndarray:
    """``a`` with its first two axes flattened, one row each (a view of the live buffer)."""
    return a.reshape(a.shape[0] * a.shape[1], -1)


class _WholeCommands:
    """Packs a command into one buffer, sent with one ``sendall``: redis-py's own packer sends every
    value over 6000 bytes (each ring row) as a piece of its own, and each piece's ``sendall``
    gives the GIL up and must take it back (behind the event loop's thread and the other writers)."""

    def __init__(self) -> None:
        self._pack: Callable[..., list] | None = None

    def bind(self, encode) -> None:
        """Use the client's own encoding of arguments (``Redis.get_encoder``)."""
        from redis.connection import PythonRespSerializer

        self._pack = PythonRespSerializer(6000, encode).pack

    def pack(self, *args) -> list[bytes]:
        assert self._pack is not None, "bind() the client's encoder first"
        return [b"".join(self._pack(*args))]


def holder_id() -> str:
    """Who holds a lease: host, process and a random part (a restarted process is a new holder)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class RedisSessionStore(SessionStore):
    """The :class:`SessionStore` of replicas: sessions, leases and fencing tokens in one Redis.

    Args:
        url: ``redis://host:port/db`` (``rediss://`` for TLS), as ``--session-store`` takes it.
        prefix: key prefix (tests use a unique one each).
        lease_ms: a lease not renewed for this long expires (a dead replica's robots move after it).
        ttl_s: a session not written for this long expires (the session TTL).
        wait_s: how long :meth:`acquire` waits for another holder's lease to lapse.
        secret: the key every field is signed with (HMAC-SHA256), the same on every replica
            (``--session-store-secret`` or ``<data_dir>/session_store.key``: :func:`load_secret`);
            None: a random one, so this store reads only what it wrote itself.
        max_bytes: a stored session larger than this is refused unread (``MAX_STATE_BYTES``).
    """

    #: kept for the benchmarks' records: whole snapshots are written only on a new lease or epoch
    full_every = 0

    def __init__(self, url: str, *, prefix: str = "vprloc:", lease_ms: int = 3000, ttl_s: float = 300.0,
                 wait_s: float | None = None, holder: str | None = None, timeout_s: float = 2.0,
                 secret: bytes | None = None, max_bytes: int = MAX_STATE_BYTES):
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
        if secret is not None and len(secret) < 16:
            raise ValueError("the session store secret must be at least 16 bytes")
        self._secret = bytes(secret) if secret is not None else os.urandom(32)
        self.max_bytes = int(max_bytes)
        self._chains: dict[tuple[str, str], _Chain] = {}  # what this holder last wrote, per session
        self._chains_lock = threading.Lock()
        self._key_cache: dict[tuple[str, str], tuple[str, str, str]] = {}  # the three keys of each session
        #: the mode and bytes of this store's last write ('full' or 'rows'), for tests and benchmarks
        self.last_write: tuple[str, int] = ("", 0)
        self._errors = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)
        packer = _WholeCommands()
        self.redis = redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
                                          health_check_interval=30, command_packer=packer)
        packer.bind(self.redis.get_encoder().encode)
        self._acquire = self.redis.register_script(_ACQUIRE)
        self._save = self.redis.register_script(_SAVE)
        self._fetch = self.redis.register_script(_FETCH)
        self._renew = self.redis.register_script(_RENEW)
        self._release = self.redis.register_script(_RELEASE)

    # -- keys ------------------------------------------------------------------------------------
    def _hash(self, robot_id: str, map_id: str) -> str:
        return hashlib.sha256(json.dumps([robot_id, map_id]).encode()).hexdigest()[:32]

    def _keys(self, robot_id: str, map_id: str) -> tuple[str, str, str]:
        keys = self._key_cache.get((robot_id, map_id))
        if keys is None:
            h = self._hash(robot_id, map_id)
            keys = f"{self.prefix}l:{h}", f"{self.prefix}f:{h}", f"{self.prefix}s:{h}"
            if len(self._key_cache) >= 4096:  # robots come and go: a bound, not an eviction policy
                self._key_cache.clear()
            self._key_cache[(robot_id, map_id)] = keys
        return keys

    def _mac(self, session_key: str, field: bytes, body: bytes) -> bytes:
        """A field's signature: bound to this session's key and the field's name, so no field moves
        to another session or another row unnoticed."""
        return hmac.digest(self._secret, b"vprloc-session-2\0%s\0%s\0%s" % (session_key.encode(), field, body),
                           "sha256")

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
        lease, fence, _ = self._keys(robot_id, map_id)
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
        lease, fence, _ = self._keys(robot_id, map_id)
        return bool(self._call(self._renew, keys=[lease, fence], args=[self.holder, token, self.lease_ms]))

    def release(self, robot_id: str, map_id: str, token: int) -> None:
        lease = self._keys(robot_id, map_id)[0]
        with self._chains_lock:
            self._chains.pop((robot_id, map_id), None)
        self._call(self._release, keys=[lease], args=[self.holder, token])

    # -- sessions --------------------------------------------------------------------------------
    def fetch(self, robot_id: str, map_id: str) -> tuple[SessionSnapshot, int] | None:
        """The stored session and the token of its writer (None: none, or unreadable: too large,
        a signature that does not verify, a field that does not fit its declared layout)."""
        key = self._keys(robot_id, map_id)[2]
        n_fields = 2 + MAX_MEMBERS
        got = self._call(self._fetch, keys=[key], args=[n_fields, self.max_bytes])
        if not got:
            return None
        try:
            if got == [-1]:
                raise ValueError(f"more than {self.max_bytes} bytes or {n_fields} fields (not read)")
            fields = dict(zip(got[0::2], got[1::2]))
            return self._decode(key, fields, robot_id, map_id)
        except ValueError as exc:  # costs that robot its sequence history, nothing more
            log.warning("skipping the shared session of robot %s on %s: %s", robot_id, map_id, exc)
            return None

    def _decode(self, key: str, fields: dict[bytes, bytes], robot_id: str,
                map_id: str) -> tuple[SessionSnapshot, int]:
        """Every field checked before it is trusted: signature first, then declared types, shapes and
        sizes bounded (``max_bytes`` in all) before anything is allocated, then each row's length and
        frame id against the signed ``frame_of``."""
        m = fields.pop(b"m", None)
        fields.pop(b"fence", None)
        if m is None or len(m) < _MAC + len(_MAGIC) + 4:
            raise ValueError("no signed session record")
        body = m[_MAC:]
        if not hmac.compare_digest(m[:_MAC], self._mac(key, b"m", body)):
            raise ValueError("its signature does not verify (not written by a replica with this secret)")
        if not body.startswith(_MAGIC):
            raise ValueError("not a session record of this format")
        try:
            n = int.from_bytes(body[5:9], "big")
            header = json.loads(body[9:9 + n].decode())
            meta, token = header["meta"], int(header["token"])
            declared = [(str(name), np.dtype(dt), tuple(int(x) for x in shape)) for name, dt, shape in header["arrays"]]
            rings = [(str(fo), [str(x) for x in members]) for fo, members in header["rings"]]
        except (KeyError, TypeError, ValueError, UnicodeDecodeError) as exc:
            raise ValueError(f"a session header that does not parse ({type(exc).__name__})") from None
        if not isinstance(meta, dict) or meta.get("robot_id") != robot_id or meta.get("map_id") != map_id:
            raise ValueError("a record of another robot or map")
        total = 0
        for name, dt, shape in declared:
            if dt.kind not in "biuf" or dt.hasobject or any(x < 0 for x in shape):
                raise ValueError(f"array {name} of type {dt} and shape {shape}")
            total += int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            if total > self.max_bytes:
                raise ValueError(f"arrays declaring more than {self.max_bytes} bytes")
        kinds = {name: (dt, shape) for name, dt, shape in declared}
        in_ring = {m_ for _, members in rings for m_ in members}
        if len(kinds) != len(declared) or not in_ring <= kinds.keys():
            raise ValueError("a layout that does not fit its arrays")
        arrays: dict[str, np.ndarray] = {}
        offset = 9 + n
        for name, dt, shape in declared:
            if name in in_ring:
                continue
            size = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            if offset + size > len(body):
                raise ValueError("a truncated session record")
            arrays[name] = np.frombuffer(body, dtype=dt, count=size // dt.itemsize, offset=offset).reshape(shape).copy()
            offset += size
        if offset != len(body):
            raise ValueError("trailing bytes in a session record")
        for g, (fo_name, members) in enumerate(rings):
            fo = arrays.get(fo_name)
            if fo is None or fo.ndim != 2 or fo.dtype.kind not in "iu":
                raise ValueError("a ring without its frame index")
            rows = fo.shape[0] * fo.shape[1]
            buffers = []
            for name in members:
                dt, shape = kinds[name]
                if len(shape) < 2 or shape[:2] != fo.shape:
                    raise ValueError(f"ring array {name} of shape {shape}")
                arrays[name] = np.empty(shape, dtype=dt)
                buffers.append(arrays[name].reshape(rows, -1).view(np.uint8))
            row_bytes = _FRAME_ID.itemsize + sum(b.shape[1] for b in buffers)
            flat = fo.reshape(-1)
            for i in range(rows):
                field = b"r%d:%d" % (g, i)
                value = fields.pop(field, None)
                if value is None or len(value) != _MAC + row_bytes:
                    raise ValueError(f"row {field.decode()} missing or of the wrong size")
                row = value[_MAC:]
                if not hmac.compare_digest(value[:_MAC], self._mac(key, field, row)):
                    raise ValueError(f"row {field.decode()}: its signature does not verify")
                if int.from_bytes(row[:8], "little", signed=True) != int(flat[i]):
                    raise ValueError(f"row {field.decode()} holds another frame than the record says")
                at = _FRAME_ID.itemsize
                for b in buffers:
                    b[i] = np.frombuffer(row, dtype=np.uint8, count=b.shape[1], offset=at)
                    at += b.shape[1]
        if fields:
            raise ValueError(f"{len(fields)} fields that no record names")
        return join(meta, arrays), token

    def prepare(self, snapshot: SessionSnapshot, token: int, epoch: int | None = None) -> PendingWrite:
        """The bytes that store ``snapshot`` under ``token``, taken while the caller holds the
        session still (its arrays may be the live buffers: ``state_view``). Onto this holder's own
        last write under the same token, session ``epoch`` and layout only the ring rows whose frame
        changed are written (one row per technique that scored the frame: O(new frame), whatever
        the map's size) with the small arrays and metadata; otherwise (a new lease, a reset, a
        new session, ``epoch`` None) every field."""
        key = (snapshot.robot_id, snapshot.map_id)
        keys = list(self._keys(*key))
        session_key = keys[2]
        meta, arrays = split(snapshot)
        with self._chains_lock:
            chain = self._chains.pop(key, None)
        layout = layout_of(meta, arrays, chain.layout if chain is not None else None)
        rows_mode = (chain is not None and epoch is not None and chain.token == token and chain.epoch == epoch
                     and chain.layout.signature == layout.signature)
        fields: list[bytes] = []
        frame_of = []
        for g, (fo_name, members) in enumerate(layout.rings):
            flat = arrays[fo_name].reshape(-1)
            changed = (np.flatnonzero(flat != chain.frame_of[g]).tolist() if rows_mode and chain is not None
                       else range(len(flat)))
            if len(changed):
                ids = flat.astype(_FRAME_ID, copy=False)
                views = [_rows(arrays[m]) for m in members]  # once per write, not per row
                for i in changed:
                    row = b"".join([ids[i:i + 1].tobytes(), *[v[i].tobytes() for v in views]])
                    name = b"r%d:%d" % (g, i)
                    fields += [name, self._mac(session_key, name, row) + row]
            frame_of.append(flat.copy())
        header = json.dumps({"meta": meta, "token": int(token),
                             "arrays": [[n, a.dtype.str, list(a.shape)] for n, a in arrays.items()],
                             "rings": [[fo, members] for fo, members in layout.rings]}).encode()
        body = b"".join([_MAGIC, len(header).to_bytes(4, "big"), header,
                         *(np.ascontiguousarray(arrays[n]).tobytes() for n in layout.small)])
        fields += [b"m", self._mac(session_key, b"m", body) + body]
        chain_after = None if epoch is None else _Chain(int(token), int(epoch), layout, frame_of)
        return PendingWrite(key, keys, int(token), "rows" if rows_mode else "full", fields, chain_after)

    def commit(self, pending: PendingWrite) -> bool:
        """Send :meth:`prepare`'s write; False when a row write found no full write of this token
        under it (then prepare again: it writes every field), :class:`LeaseLost` when another holder
        acquired the session since."""
        result = self._call(self._save, keys=pending.keys,
                            args=[self.holder, pending.token, self.lease_ms, self.ttl_ms, pending.mode,
                                  *pending.fields])
        if result == -1:
            return False
        if result != 1:
            raise LeaseLost(f"robot '{pending.key[0]}' on map '{pending.key[1]}' was taken over by another "
                            "server replica; reconnect to resume")
        if pending.chain is not None:
            with self._chains_lock:
                self._chains[pending.key] = pending.chain
        self.last_write = (pending.mode, pending.nbytes)
        return True

    def write(self, snapshot: SessionSnapshot, token: int, epoch: int | None = None) -> None:
        """Store ``snapshot`` under the lease ``token`` (renewing it): :meth:`prepare` then
        :meth:`commit`; :class:`LeaseLost` if another holder acquired the session since."""
        if not self.commit(self.prepare(snapshot, token, epoch)):
            self.commit(self.prepare(snapshot, token, None))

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


def load_secret(data_dir: Path, configured: str | None = None) -> bytes:
    """The key session fields are signed with: ``configured`` (``--session-store-secret``, at least
    16 characters), else ``<data_dir>/session_store.key``, 32 random bytes created (mode 0600,
    atomically: replicas starting together on one data dir agree) on first use. Replicas with data
    dirs of their own must be given the same secret."""
    if configured:
        if len(configured.encode()) < 16:
            raise ValueError("the session store secret must be at least 16 characters")
        return configured.encode()
    path = Path(data_dir) / "session_store.key"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, os.urandom(32).hex().encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)  # fails when another replica created it first: theirs is kept
        except FileExistsError:
            pass
        finally:
            tmp.unlink(missing_ok=True)
    secret = path.read_bytes().strip()
    if len(secret) < 16:
        raise ValueError(f"{path.name} in the data dir holds no usable secret (delete it to make a new one)")
    return secret


def open_store(url: str, **kw) -> RedisSessionStore:
    """The shared store named by ``--session-store`` (checked: it must answer a PING)."""
    store = RedisSessionStore(url, **kw)
    if not store.ping():
        raise SessionStoreUnavailable(f"no Redis answers at {urlsplit(url).hostname}:{urlsplit(url).port or 6379}")
    return store
