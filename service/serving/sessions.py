"""Per-robot localization sessions: one A-MuSIC object per (robot, map), with TTL, cap and resume.

A session holds the sequence state of one robot on one map version (thesis ch. 5.1.3: A-MuSIC's
history, active subset and trigger statistics) and the loaded map version it was opened on, so a
newer version being swapped in never changes an open session under its feet.

- **Resume.** A robot that reconnects within ``ttl_s`` of its last frame gets the same session back
  (``resumed=True``) and its sequence carries on. If the map's latest version changed meanwhile and the
  robot asked for the latest, the session restarts on the new version (place indices may differ).
- **Expiry and cap.** Idle sessions older than the TTL are dropped; at most ``max_sessions`` exist:
  opening one more first evicts expired ones, then the longest-idle session with no open stream, and
  fails with :class:`TooManySessions` when every session is streaming.
- **Persistence.** ``save(dir)`` / ``restore(dir)`` write and read every live session's state (JSON +
  ``.npz``, no pickle), so a restarted server resumes sessions of robots that reconnect within the TTL.
"""
from __future__ import annotations

import asyncio
import json
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..vpr.sequence.spec import build as build_method
from ..vpr.sequence.spec import parse as parse_method

METHODS = ("a_music", "music", "single")
#: parameter set of the sequence layer for live sessions (measured best; see service/vpr/sequence)
SEQUENCE_PRESET = "tuned"


class SessionError(Exception):
    """Base class; the message is shown to the client."""


class TooManySessions(SessionError):
    pass


class SessionNotFound(SessionError):
    pass


@dataclass
class SessionOptions:
    techniques: tuple[str, ...] = ()
    latency_budget_ms: float = 0.0
    method: str = "a_music"

    def validate(self, available: tuple[str, ...]) -> "SessionOptions":
        method = self.method or "a_music"
        if method not in METHODS:
            raise SessionError(f"unknown method '{method}' (one of {', '.join(METHODS)})")
        techniques = tuple(self.techniques) or available
        unknown = [t for t in techniques if t not in available]
        if unknown:
            raise SessionError(f"map has no technique {', '.join(unknown)} (it has {', '.join(available)})")
        if len(set(techniques)) != len(techniques):
            raise SessionError("a technique is listed twice in the session options")
        if not (self.latency_budget_ms >= 0 and np.isfinite(self.latency_budget_ms)):
            raise SessionError(f"latency budget must be >= 0 ms, got {self.latency_budget_ms}")
        return SessionOptions(techniques, float(self.latency_budget_ms), method)

    def method_spec(self) -> str:
        """The sequence method string (``service.vpr.sequence.spec``); sessions use the tuned preset."""
        t = ",".join(self.techniques)
        if self.method == "single":
            return self.techniques[0]
        if len(self.techniques) == 1:
            return f"sic({t};preset={SEQUENCE_PRESET})"
        if self.method == "music":
            return f"music({t};preset={SEQUENCE_PRESET})"
        budget = f";budget_ms={self.latency_budget_ms:g}" if self.latency_budget_ms > 0 else ""
        return f"a_music({t};preset={SEQUENCE_PRESET}{budget})"


@dataclass
class Session:
    """One robot on one map version."""

    session_id: str
    robot_id: str
    map_id: str
    map_version: int
    n_places: int
    options: SessionOptions
    method: Any  # the online sequence object (wanted / step / state_dict)
    created: float = field(default_factory=time.time)
    last_seen: float = field(default_factory=time.time)
    frames: int = 0
    dropped: int = 0
    streams: int = 0
    recent: deque = field(default_factory=lambda: deque(maxlen=20))
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)  # guards the sequence state
    busy: asyncio.Lock = field(default_factory=asyncio.Lock, repr=False)  # one frame at a time
    last_latency_ms: float = 0.0

    @property
    def key(self) -> tuple[str, str]:
        return (self.robot_id, self.map_id)

    def active(self) -> tuple[str, ...]:
        return tuple(getattr(self.method, "active", ()) or self.method.wanted())

    def record(self, answer: dict) -> None:
        self.frames += 1
        self.last_seen = time.time()
        self.last_latency_ms = answer.get("latency_ms", 0.0)
        self.recent.append(answer)

    def info(self) -> dict:
        return {
            "session_id": self.session_id, "robot_id": self.robot_id, "map_id": self.map_id,
            "map_version": self.map_version, "n_places": self.n_places, "techniques": list(self.options.techniques),
            "active": list(self.active()), "frames": self.frames, "dropped_frames": self.dropped,
            "method": self.options.method, "latency_budget_ms": self.options.latency_budget_ms,
            "last_seen": self.last_seen, "streams": self.streams, "last_latency_ms": self.last_latency_ms,
            "recent": list(self.recent)[-5:],
        }


def new_method(options: SessionOptions, n_places: int, costs: dict[str, float] | None = None):
    return build_method(parse_method(options.method_spec()), n_places=n_places, costs=costs or None)


class SessionRegistry:
    """Thread-safe map (robot_id, map_id) -> Session with TTL expiry and a cap."""

    def __init__(self, ttl_s: float = 300.0, max_sessions: int = 256, clock: Callable[[], float] = time.time):
        self.ttl_s = float(ttl_s)
        self.max_sessions = int(max_sessions)
        self._clock = clock
        self._lock = threading.Lock()
        self._sessions: dict[tuple[str, str], Session] = {}
        self._restored: dict[tuple[str, str], dict] = {}

    def __len__(self) -> int:
        return len(self._sessions)

    def open(
        self,
        robot_id: str,
        map_id: str,
        map_version: int,
        n_places: int,
        available: tuple[str, ...],
        options: SessionOptions,
        reset: bool = False,
        costs: dict[str, float] | None = None,
    ) -> tuple[Session, bool]:
        """The robot's session on this map version, resumed when possible; returns (session, resumed)."""
        if not robot_id or len(robot_id) > 128:
            raise SessionError("robot_id must be 1..128 characters")
        options = options.validate(available)
        key = (robot_id, map_id)
        now = self._clock()
        with self._lock:
            self._expire(now)
            current = self._sessions.get(key)
            if current and not reset and current.map_version == map_version and current.options == options:
                current.last_seen = now
                return current, True
            saved = self._restored.pop(key, None)
            if current is None and len(self._sessions) >= self.max_sessions:
                self._evict_one()
            method = new_method(options, n_places, costs)
            resumed = False
            if (saved and not reset and saved["map_version"] == map_version and saved["options"] == options.__dict__
                    and now - saved["last_seen"] <= self.ttl_s):
                method.load_state_dict(saved["state"])
                resumed = True
            session = Session(
                session_id=saved["session_id"] if resumed else uuid.uuid4().hex[:16], robot_id=robot_id,
                map_id=map_id, map_version=map_version, n_places=n_places, options=options, method=method,
                frames=saved["frames"] if resumed else 0, dropped=saved["dropped"] if resumed else 0,
            )
            session.last_seen = now
            self._sessions[key] = session
            return session, resumed

    def get(self, robot_id: str, map_id: str) -> Session:
        with self._lock:
            self._expire(self._clock())
            session = self._sessions.get((robot_id, map_id))
        if session is None:
            raise SessionNotFound(f"no live session for robot '{robot_id}' on map '{map_id}'")
        return session

    def reset(self, robot_id: str, map_id: str) -> Session:
        session = self.get(robot_id, map_id)
        with session.lock:
            session.method.reset()
            session.frames = 0
            session.dropped = 0
            session.recent.clear()
        return session

    def list(self) -> list[Session]:
        with self._lock:
            self._expire(self._clock())
            return list(self._sessions.values())

    def _expire(self, now: float) -> None:
        dead = [k for k, s in self._sessions.items() if s.streams == 0 and now - s.last_seen > self.ttl_s]
        for k in dead:
            del self._sessions[k]

    def _evict_one(self) -> None:
        idle = [s for s in self._sessions.values() if s.streams == 0]
        if not idle:
            raise TooManySessions(f"the server holds its maximum of {self.max_sessions} streaming sessions")
        victim = min(idle, key=lambda s: s.last_seen)
        del self._sessions[victim.key]

    # -- persistence across restarts -------------------------------------------------------------
    def save(self, folder: Path) -> int:
        """Write every session's sequence state to ``folder`` (one JSON + one .npz each)."""
        folder.mkdir(parents=True, exist_ok=True)
        for old in folder.glob("*"):
            old.unlink()
        count = 0
        for session in self.list():
            with session.lock:
                state = session.method.state_dict()
            arrays, plain = _split_arrays(state)
            stem = uuid.uuid4().hex
            np.savez(folder / f"{stem}.npz", **arrays)
            meta = {"robot_id": session.robot_id, "map_id": session.map_id, "map_version": session.map_version,
                    "session_id": session.session_id, "options": session.options.__dict__ | {
                        "techniques": list(session.options.techniques)},
                    "frames": session.frames, "dropped": session.dropped, "last_seen": session.last_seen,
                    "state": plain}
            (folder / f"{stem}.json").write_text(json.dumps(meta))
            count += 1
        return count

    def restore(self, folder: Path) -> int:
        """Read sessions saved by :meth:`save`; each resumes when its robot reconnects within the TTL."""
        count = 0
        for meta_path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
            try:
                meta = json.loads(meta_path.read_text())
                with np.load(meta_path.with_suffix(".npz"), allow_pickle=False) as npz:
                    arrays = {k: npz[k] for k in npz.files}
            except (OSError, ValueError):
                continue  # a damaged file only costs that robot its sequence history
            meta["state"] = _join_arrays(meta["state"], arrays)
            meta["options"]["techniques"] = tuple(meta["options"]["techniques"])
            self._restored[(meta["robot_id"], meta["map_id"])] = meta
            count += 1
        return count


_ARRAY = "__array__"


def _split_arrays(obj, arrays=None, prefix="a"):
    """Replace numpy arrays in a nested state by references, collecting them for np.savez."""
    arrays = {} if arrays is None else arrays
    if isinstance(obj, np.ndarray):
        name = f"{prefix}{len(arrays)}"
        arrays[name] = obj
        return arrays, {_ARRAY: name}
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            _, out[k] = _split_arrays(v, arrays, prefix)
        return arrays, out
    if isinstance(obj, (list, tuple)):
        return arrays, [_split_arrays(v, arrays, prefix)[1] for v in obj]
    if isinstance(obj, np.generic):
        return arrays, obj.item()
    return arrays, obj


def _join_arrays(obj, arrays):
    if isinstance(obj, dict):
        if set(obj) == {_ARRAY}:
            return arrays[obj[_ARRAY]]
        return {k: _join_arrays(v, arrays) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_join_arrays(v, arrays) for v in obj]
    return obj
