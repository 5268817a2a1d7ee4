"""Where sessions' sequence state is kept between server runs: a small interface and the file store.

A :class:`SessionSnapshot` is everything a robot needs to resume: who owns the session (the API key
that opened it), which map version it runs on, its options, counters and the sequence object's
``state_dict`` (thesis ch. 5.1.3: A-MuSIC's history, active subset and trigger statistics).
:func:`encode` / :func:`decode` turn it into one self-contained byte string (an ``.npz`` archive:
the plain fields as JSON text, the arrays as arrays; never pickle, so a tampered file cannot run
code), so any store that can keep bytes under a key can hold sessions.

:class:`SessionStore` is the one interface the session registry keeps sessions through, whatever the
store: checkpoints (``save`` / ``delete`` of one session, ``load`` of all at start) and leases with
write-through (``acquire`` / ``renew`` / ``release``, ``fetch``, ``prepare`` / ``commit``).
:class:`FileSessionStore` (one server, the default) keeps one file per session in a folder and grants
every lease at once; :class:`~service.serving.redis_store.RedisSessionStore` (replicas) leases
sessions under fencing tokens; :class:`NoSessionStore` keeps nothing.

The file store's writes are atomic: the bytes go to a temporary file in the same folder, which is
flushed and fsynced, then renamed over the session's file (``os.replace``), and the folder is
fsynced after a batch (:meth:`FileSessionStore.sync`) so the renames themselves survive a power
cut. A crash at any moment leaves either the previous checkpoint or the new one, never a torn or
missing file; a session's file is only removed when the session itself is gone.
"""
from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import uuid
import zipfile
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("vprloc.sessions")

#: Format of an encoded snapshot; a file of another format is skipped (and logged) on load.
FORMAT = 1
_ARRAY = "__array__"
#: how a split state names one of its arrays: {ARRAY_KEY: name}
ARRAY_KEY = _ARRAY
_META = "meta"


@dataclass
class SessionSnapshot:
    """One session's resumable state, detached from the live objects (arrays are copies)."""

    robot_id: str
    map_id: str
    map_version: int
    session_id: str
    owner_key_id: int
    owner_prefix: str
    options: dict[str, Any]  # SessionOptions as plain fields (techniques a list)
    frames: int
    dropped: int
    last_seen: float
    state: dict[str, Any] = field(default_factory=dict)  # the sequence object's state_dict
    last: dict[str, Any] = field(default_factory=dict)  # the last stepped frame: seq, sent_at, answer

    @property
    def key(self) -> tuple[str, str]:
        return (self.robot_id, self.map_id)


def split(snapshot: SessionSnapshot) -> tuple[dict, dict[str, np.ndarray]]:
    """The snapshot as (JSON-able metadata, arrays by name); :func:`join` reverses it. Array names
    follow the state's structure, so two snapshots of one session name the same arrays alike."""
    arrays: dict[str, np.ndarray] = {}
    plain = _split_arrays(snapshot.state, arrays)
    meta = {"format": FORMAT, "robot_id": snapshot.robot_id, "map_id": snapshot.map_id,
            "map_version": snapshot.map_version, "session_id": snapshot.session_id,
            "owner_key_id": snapshot.owner_key_id, "owner_prefix": snapshot.owner_prefix,
            "options": snapshot.options, "frames": snapshot.frames, "dropped": snapshot.dropped,
            "last_seen": snapshot.last_seen, "state": plain, "last": snapshot.last}
    return meta, arrays


def pack(meta: dict, arrays: dict[str, np.ndarray]) -> bytes:
    """JSON metadata and arrays as one ``.npz`` archive in memory (no pickle)."""
    buffer = io.BytesIO()
    if _META in arrays:
        raise ValueError(f"{_META!r} is the metadata's name in a session archive, not an array's")
    members: dict[str, np.ndarray] = {_META: np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays}
    np.savez(buffer, **members)  # type: ignore[arg-type]  # numpy's stub types the keywords as savez's flags
    return buffer.getvalue()


#: The most bytes a session's state may hold, whatever its encoding declares (checked before
#: anything is allocated or inflated). The largest real state: A-MuSIC over 6 techniques with whole
#: vectors at 20 000 places (above that SIC keeps candidate sets), two float32 ring buffers of
#: 6 x 26 x 20 000: 25 MB.
MAX_STATE_BYTES = 64 << 20
#: members of one archive at most (a snapshot has a few dozen)
MAX_MEMBERS = 4096


def unpack(data: bytes, max_bytes: int = MAX_STATE_BYTES) -> tuple[dict, dict[str, np.ndarray]]:
    """(metadata, arrays) of a :func:`pack` archive; ValueError for anything else.

    Read member by member, each checked before a byte of it is read: stored (``np.savez`` never
    compresses, so a deflated member is refused without inflating it), its declared size within what
    is left of ``max_bytes``, its ``.npy`` header a numeric type and a shape whose bytes are exactly
    the member's; no pickle.
    """
    try:
        arrays: dict[str, np.ndarray] = {}
        left = int(max_bytes)
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            members = archive.infolist()
            if len(members) > MAX_MEMBERS:
                raise ValueError(f"{len(members)} members")
            for info in members:
                if info.compress_type != zipfile.ZIP_STORED:
                    raise ValueError(f"member {info.filename} is compressed")
                if not info.filename.endswith(".npy") or info.file_size > left:
                    raise ValueError(f"member {info.filename} of {info.file_size} bytes")
                left -= info.file_size
                with archive.open(info) as f:
                    arrays[info.filename[:-4]] = _read_npy(f, info.file_size)
        meta = json.loads(arrays.pop(_META).tobytes().decode())
    except (OSError, KeyError, EOFError, UnicodeDecodeError, ValueError, zipfile.BadZipFile) as exc:
        raise ValueError(f"not a session snapshot ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict):
        raise ValueError("not a session snapshot (its metadata is not an object)")
    return meta, arrays


def _read_npy(f, size: int) -> np.ndarray:
    """One ``.npy`` member of ``size`` bytes: header checked (numeric, C or Fortran order, shape
    bytes == what the member holds) before its data is read."""
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f, max_header_size=4096)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f, max_header_size=4096)
    else:
        raise ValueError(f"npy version {version}")
    if dtype.kind not in "biuf" or dtype.hasobject:
        raise ValueError(f"array type {dtype}")
    count = 1
    for n in shape:
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"shape {shape}")
        count *= n
    header = f.tell()
    if header + count * dtype.itemsize != size:
        raise ValueError(f"shape {shape} of {dtype} does not fill its {size} bytes")
    a = np.empty(count, dtype=dtype)
    if a.nbytes and f.readinto(a.view(np.uint8).data) != a.nbytes:
        raise ValueError("truncated member")
    return a.reshape(shape[::-1]).T if fortran else a.reshape(shape)


def encode(snapshot: SessionSnapshot) -> bytes:
    """The snapshot as one ``.npz`` archive in memory (JSON metadata + arrays, no pickle)."""
    return pack(*split(snapshot))


def decode(data: bytes) -> SessionSnapshot:
    """The snapshot in ``data``; ValueError for anything that is not one (damaged, other format)."""
    return join(*unpack(data))


def join(meta: dict, arrays: dict[str, np.ndarray]) -> SessionSnapshot:
    """The snapshot of :func:`split`'s parts; ValueError when they do not make one."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else "?"
        raise ValueError(f"session snapshot of an unknown format {found} (this server reads {FORMAT})")
    try:
        return SessionSnapshot(
            robot_id=str(meta["robot_id"]), map_id=str(meta["map_id"]), map_version=int(meta["map_version"]),
            session_id=str(meta["session_id"]), owner_key_id=int(meta["owner_key_id"]),
            owner_prefix=str(meta["owner_prefix"]), options=dict(meta["options"]), frames=int(meta["frames"]),
            dropped=int(meta["dropped"]), last_seen=float(meta["last_seen"]),
            state=_join_arrays(meta["state"], arrays), last=dict(meta.get("last") or {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"session snapshot lacks a field ({exc})") from None


class SessionStore(ABC):
    """Where a :class:`~service.serving.sessions.SessionRegistry` keeps its sessions, one snapshot per
    (robot_id, map_id). The registry calls the same methods whatever the store; which store a server
    uses is chosen in one place (``ServiceContext._session_store``). Two implementations:

    - :class:`FileSessionStore` (one server): the registry checkpoints the changed sessions every few
      seconds (:meth:`save`) and reads them back at start (:meth:`load`). It grants every session at
      once under token 0 (:meth:`acquire`: no other server writes it, nothing to fence) and
      :meth:`fetch` has nothing the registry does not hold already.
    - :class:`~service.serving.redis_store.RedisSessionStore` (replicas): a session is leased to one
      replica under a fencing token >= 1, read when its robot opens it (:meth:`fetch`) and written
      through under that token before each answer (:meth:`prepare`, :meth:`commit`); :meth:`load`
      reads nothing and :meth:`save` is refused (every write carries a token).

    The registry writes a session held under a token >= 1 through (and renews its lease while it
    streams), and checkpoints a session held under token 0. Each write must be atomic: a reader (or a
    restart after a crash) sees the previous snapshot or the new one, never a mix.
    """

    #: how long a lease lasts after its last renewal, in ms (0: this store grants no leases)
    lease_ms: int = 0

    # -- checkpoints: sessions held under token 0 -------------------------------------------------
    @abstractmethod
    def save(self, snapshot: SessionSnapshot) -> None:
        """Store ``snapshot``, replacing the one of the same robot and map."""

    @abstractmethod
    def delete(self, robot_id: str, map_id: str) -> None:
        """Forget the robot's snapshot on this map (nothing if there is none)."""

    @abstractmethod
    def load(self) -> Iterator[SessionSnapshot]:
        """Every stored snapshot to restore at start; unreadable ones are skipped (and logged), never raised."""

    def sync(self) -> None:
        """Make the saves and deletes so far durable (called after each batch)."""

    def recover(self) -> None:
        """Clear what a crash mid-write left behind (called once at start, before :meth:`load`)."""

    # -- leases and write-through: sessions held under a token >= 1 -------------------------------
    @abstractmethod
    def acquire(self, robot_id: str, map_id: str) -> tuple[int, bool]:
        """Hold the robot's session: (token, fresh), fresh when this call took it (give it back with
        :meth:`release`); :class:`~service.serving.sessions.SessionBusy` when another holder keeps it."""

    @abstractmethod
    def renew(self, robot_id: str, map_id: str, token: int) -> bool:
        """Extend the lease held under ``token``; False when another holder took it."""

    @abstractmethod
    def release(self, robot_id: str, map_id: str, token: int) -> None:
        """Give the lease held under ``token`` up (nothing when it is no longer held)."""

    @abstractmethod
    def fetch(self, robot_id: str, map_id: str) -> tuple[SessionSnapshot, int] | None:
        """The stored session another holder may have written since, and its writer's token; None
        when there is none (or it is unreadable)."""

    @abstractmethod
    def prepare(self, snapshot: SessionSnapshot, token: int, epoch: int | None = None) -> Any:
        """What stores ``snapshot`` under ``token``, taken while the caller holds the session still
        (its arrays may be the live buffers); ``epoch`` names the session's sequence state."""

    @abstractmethod
    def commit(self, pending: Any) -> bool:
        """Write :meth:`prepare`'s result; False when it must be prepared again with ``epoch`` None,
        :class:`~service.serving.sessions.LeaseLost` when another holder took the session since."""


class _Unleased:
    """The lease side of a store no other server writes: every session is granted at once under
    token 0, and nothing is stored that the registry does not hold already."""

    def acquire(self, robot_id: str, map_id: str) -> tuple[int, bool]:
        return 0, False

    def renew(self, robot_id: str, map_id: str, token: int) -> bool:
        return True

    def release(self, robot_id: str, map_id: str, token: int) -> None:
        return None

    def fetch(self, robot_id: str, map_id: str) -> tuple[SessionSnapshot, int] | None:
        return None


class NoSessionStore(_Unleased, SessionStore):
    """Keeps nothing: the registry of a server or tool that does not persist sessions."""

    def save(self, snapshot: SessionSnapshot) -> None:
        return None

    def delete(self, robot_id: str, map_id: str) -> None:
        return None

    def load(self) -> Iterator[SessionSnapshot]:
        return iter(())

    def prepare(self, snapshot: SessionSnapshot, token: int, epoch: int | None = None) -> Any:
        return None

    def commit(self, pending: Any) -> bool:
        return True


class FileSessionStore(_Unleased, SessionStore):
    """One ``<hash>.session`` file per robot and map in ``folder`` (created on first save).

    The file name is a hash of (robot_id, map_id): robot ids may hold any character, and the name
    must not be chosen by the client.
    """

    SUFFIX = ".session"

    def __init__(self, folder: Path | str):
        self.folder = Path(folder)

    def path(self, robot_id: str, map_id: str) -> Path:
        digest = hashlib.sha256(json.dumps([robot_id, map_id]).encode()).hexdigest()[:32]
        return self.folder / f"{digest}{self.SUFFIX}"

    def save(self, snapshot: SessionSnapshot) -> None:
        self.commit(self.prepare(snapshot, 0))

    def prepare(self, snapshot: SessionSnapshot, token: int, epoch: int | None = None) -> tuple[Path, bytes]:
        """The session's file and its bytes (encoded now: the snapshot may hold the live arrays)."""
        return self.path(snapshot.robot_id, snapshot.map_id), encode(snapshot)

    def commit(self, pending: tuple[Path, bytes]) -> bool:
        """Write the file atomically (a temporary file, fsynced, renamed over it)."""
        final, data = pending
        self.folder.mkdir(parents=True, exist_ok=True)
        tmp = final.with_name(f".{final.stem}.{uuid.uuid4().hex[:8]}.tmp")
        try:
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return True

    def delete(self, robot_id: str, map_id: str) -> None:
        self.path(robot_id, map_id).unlink(missing_ok=True)

    def recover(self) -> None:
        for leftover in self.folder.glob(".*.tmp") if self.folder.is_dir() else ():
            leftover.unlink(missing_ok=True)  # a write cut short: the previous file is intact

    def load(self) -> Iterator[SessionSnapshot]:
        if not self.folder.is_dir():
            return
        for path in sorted(self.folder.glob(f"*{self.SUFFIX}")):
            try:
                yield decode(path.read_bytes())
            except (OSError, ValueError) as exc:  # costs that robot its sequence history, nothing more
                log.warning("skipping saved session %s: %s", path.name, exc)

    def sync(self) -> None:
        if not self.folder.is_dir():
            return
        fd = os.open(self.folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def copy_state(obj):
    """A deep copy of a nested state (dicts, lists, numpy arrays): a snapshot taken under the
    session's lock stays what it was while the live state moves on."""
    if isinstance(obj, np.ndarray):
        return obj.copy()
    if isinstance(obj, dict):
        return {k: copy_state(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [copy_state(v) for v in obj]
    return obj


#: values :func:`_split_arrays` keeps as they are (exact types: a numpy scalar is a float subclass)
_PLAIN = frozenset({str, int, float, bool, type(None)})


def _split_arrays(obj, arrays: dict[str, np.ndarray]):
    """``obj`` with numpy arrays replaced by references to entries of ``arrays``. Plain values are
    kept without a call of their own (a write-through splits a session's state on every frame)."""
    kind = type(obj)
    if kind is dict:
        return {k: v if type(v) in _PLAIN else _split_arrays(v, arrays) for k, v in obj.items()}
    if kind is list or kind is tuple:
        return [v if type(v) in _PLAIN else _split_arrays(v, arrays) for v in obj]
    if isinstance(obj, np.ndarray):
        name = f"a{len(arrays)}"
        arrays[name] = obj
        return {_ARRAY: name}
    if isinstance(obj, dict):
        return {k: _split_arrays(v, arrays) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_split_arrays(v, arrays) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def _join_arrays(obj, arrays: dict[str, np.ndarray]):
    if isinstance(obj, dict):
        if set(obj) == {_ARRAY}:
            return arrays[obj[_ARRAY]]
        return {k: _join_arrays(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join_arrays(v, arrays) for v in obj]
    return obj
