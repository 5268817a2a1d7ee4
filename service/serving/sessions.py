"""Per-robot localization sessions: one A-MuSIC object per (robot, map), with TTL, cap and resume.

A session holds the sequence state of one robot on one map version (thesis ch. 5.1.3: A-MuSIC's
history, active subset and trigger statistics) and the loaded map version it was opened on, so a
newer version being swapped in never changes an open session under its feet.

- **Resume.** A robot that reconnects within ``ttl_s`` of its last frame gets the same session back
  (``resumed=True``) and its sequence carries on. If the map's latest version changed meanwhile and the
  robot asked for the latest, the session restarts on the new version (place indices may differ).
- **Ownership.** A session belongs to (API key, robot id): the registry and the stores name it
  :func:`scoped_robot_id`. A robot id names a robot *within* the key that speaks for it, so a key
  that opens ``fleet-7`` first gets a session of its own and the real owner's key opens, resumes,
  resets and reads its own as always: squatting is impossible. A session whose recorded owner is
  another key (a forged stored state) is :class:`SessionNotYours`. An admin key reads and resets
  the most recent session of a robot id under any key when it has none of its own.
- **Expiry and cap.** Idle sessions older than the TTL are dropped; at most ``max_sessions`` exist.
  Opening one more first expires old ones, then evicts one idle session (no open stream) of the key
  holding the most sessions, its longest-idle one, so a key opening sessions by the hundred
  evicts its own before anyone else's; it fails with :class:`TooManySessions` when every session
  is streaming. A stream *holds* its session from inside :meth:`SessionRegistry.open` (``hold=True``,
  under the registry's lock) until :meth:`SessionRegistry.release`: the cap is checked and the
  session counted in one step, and a session just opened is never evicted before its stream counts.
- **Persistence.** The registry keeps sessions through one interface,
  :class:`service.serving.session_store.SessionStore`, and never asks which store it is: a session
  the store grants under token 0 is checkpointed, one granted under a lease token is written through.
  :meth:`SessionRegistry.checkpoint` writes the sessions that changed since their last checkpoint
  (atomically, one session at a time, within a time budget) and removes those that are gone;
  :meth:`SessionRegistry.restore` reads them back at start, so a robot that reconnects within the
  TTL resumes from its last checkpoint, after a clean stop or a crash.
- **Replicas.** A store shared by several servers (:mod:`service.serving.redis_store`) restores
  nothing at start: a session is read when its robot opens it, under a **lease** (one replica at a
  time; it lapses ``lease_ms`` after the last frame, so a killed replica's robots move after that)
  and a **fencing token** >= 1; each frame's new state is written through before the frame is
  answered (:meth:`SessionRegistry.write_through`, every ``write_every`` frames), so another
  replica resumes from the last answered frame. A replica's local copy is used again only while
  the store says it wrote last; a write under a stale token is refused (:class:`LeaseLost`) and ends
  the stream. The last stream's end writes and gives the lease up at once.
"""
from __future__ import annotations

import asyncio
import itertools
import threading
import time
import uuid
import logging
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ..vpr.sequence.spec import build as build_method
from ..vpr.sequence.spec import parse as parse_method
from .session_store import NoSessionStore, SessionSnapshot, SessionStore, copy_state

if TYPE_CHECKING:
    from ..auth import Principal

log = logging.getLogger("vprloc.sessions")

METHODS = ("a_music", "music", "single")
_EPOCHS = itertools.count(1)


class SessionError(Exception):
    """Base class; the message is shown to the client."""


class TooManySessions(SessionError):
    pass


class SessionNotFound(SessionError):
    pass


class SessionNotYours(SessionError):
    """The session belongs to another API key (and the caller is not an admin)."""


class SessionBusy(SessionError):
    """Another server replica holds the robot's session (its lease is live); reconnect later or elsewhere."""


class LeaseLost(SessionError):
    """Another server replica took the session over: this replica's state of it is not written."""


class SessionStoreUnavailable(SessionError):
    """The shared session store cannot be reached."""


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

    def method_spec(self, candidates: int | None = None) -> str:
        """The sequence method string (``service.vpr.sequence.spec``). Sessions use the sequence
        layer's defaults, the one parameter set every entry point shares (chosen on the tuning
        block, see ``service/vpr/sequence/sic.py`` and ``a_music.py``); ``candidates`` (the server's
        ``session_candidates``) overrides how many places SIC keeps per frame (default: by map size)."""
        t = ",".join(self.techniques)
        if self.method == "single":
            return self.techniques[0]
        keep = f";candidates={int(candidates)}" if candidates is not None else ""
        if len(self.techniques) == 1:
            return f"sic({t}{keep})"
        if self.method == "music":
            return f"music({t}{keep})"
        budget = f";budget_ms={self.latency_budget_ms:g}" if self.latency_budget_ms > 0 else ""
        return f"a_music({t}{budget}{keep})"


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
    owner_key_id: int = 0  # the API key that opened the session (service.auth.Principal.key_id)
    owner_prefix: str = ""
    changes: int = 1  # bumped whenever resumable state changes; compared with saved_changes
    saved_changes: int = 0  # the value of changes the last checkpoint wrote
    saved_at: float = 0.0
    saved_frames: int = 0  # frames counted at the last write-through
    write_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)  # one write-through at a time
    lease_token: int = 0  # with a shared store: the fencing token this replica holds the session under
    detached: bool = False  # a copy read from the shared store, not one of this replica's sessions
    last: dict = field(default_factory=dict)  # the last stepped frame {seq, sent_at, answer}: never stepped twice
    #: which sequence state this is: new for every Session object and on every reset, so a shared
    #: store writes whole what it cannot extend row by row (ring rows restart their frame ids)
    epoch: int = field(default_factory=lambda: next(_EPOCHS))

    @property
    def key(self) -> tuple[str, str]:
        return (self.robot_id, self.map_id)

    @property
    def robot(self) -> str:
        """The robot id as the robot sent it (``robot_id`` is the registry's name, key included)."""
        return plain_robot_id(self.robot_id)

    def active(self) -> tuple[str, ...]:
        return tuple(getattr(self.method, "active", ()) or self.method.wanted())

    def record(self, answer: dict) -> None:
        self.frames += 1
        self.last_seen = time.time()
        self.last_latency_ms = answer.get("latency_ms", 0.0)
        self.recent.append(answer)
        self.changes += 1

    def info(self) -> dict:
        return {
            "session_id": self.session_id, "robot_id": plain_robot_id(self.robot_id), "map_id": self.map_id,
            "map_version": self.map_version, "n_places": self.n_places, "techniques": list(self.options.techniques),
            "active": list(self.active()), "frames": self.frames, "dropped_frames": self.dropped,
            "method": self.options.method, "latency_budget_ms": self.options.latency_budget_ms,
            "last_seen": self.last_seen, "streams": self.streams, "last_latency_ms": self.last_latency_ms,
            "recent": list(self.recent)[-5:], "owner": self.owner_prefix, "estimate": self.estimate(),
        }

    def estimate(self) -> dict | None:
        """Where the robot is estimated to be: the matched place of its latest *reliable* answer (as the
        MCAP export's ``/vprloc/estimate``), else of its latest answer (``reliable`` false); None when
        the map's places have no poses or nothing was answered yet."""
        answers = [a for a in self.recent if a.get("pose")]
        if not answers:
            return None
        best = next((a for a in reversed(answers) if a.get("reliable")), answers[-1])
        return {"place_index": best.get("place_index"), "place_name": best.get("place_name"), "pose": best["pose"],
                "reliable": bool(best.get("reliable")), "seq": best.get("seq")}

    def view(self) -> SessionSnapshot:
        """The resumable state with the sequence object's live arrays (``state_view``, no copy):
        valid only while the caller holds :attr:`lock` (a shared store encoding the new rows)."""
        state_view = getattr(self.method, "state_view", None)
        return SessionSnapshot(
            robot_id=self.robot_id, map_id=self.map_id, map_version=self.map_version,
            session_id=self.session_id, owner_key_id=self.owner_key_id, owner_prefix=self.owner_prefix,
            options=_plain_options(self.options), frames=self.frames, dropped=self.dropped, last_seen=self.last_seen,
            state=state_view() if state_view is not None else self.method.state_dict(), last=dict(self.last))

    def snapshot(self) -> tuple[SessionSnapshot, int]:
        """The resumable state, copied under the session's lock (the live state moves on meanwhile),
        and the change count it reflects."""
        options = _plain_options(self.options)
        with self.lock:
            changes = self.changes
            return SessionSnapshot(
                robot_id=self.robot_id, map_id=self.map_id, map_version=self.map_version,
                session_id=self.session_id, owner_key_id=self.owner_key_id, owner_prefix=self.owner_prefix,
                options=options, frames=self.frames, dropped=self.dropped, last_seen=self.last_seen,
                state=copy_state(self.method.state_dict()), last=dict(self.last)), changes


def new_method(options: SessionOptions, n_places: int, costs: dict[str, float] | None = None,
               candidates: int | None = None):
    return build_method(parse_method(options.method_spec(candidates)), n_places=n_places, costs=costs or None)




def _is_admin(caller: "Principal") -> bool:
    return caller.allows("admin")


def scoped_robot_id(key_id: int, robot_id: str) -> str:
    """The registry's and the stores' name of a robot: its id within the API key that speaks for it
    (``"<key id>:<robot id>"``). Two keys naming the same robot id have two sessions, so no key can
    take, block or read another key's robot by naming it first."""
    return f"{int(key_id)}:{robot_id}"


def plain_robot_id(scoped: str) -> str:
    """The robot id as its robot sent it (what clients see) from :func:`scoped_robot_id`'s name."""
    head, sep, rest = scoped.partition(":")
    return rest if sep and head.isdigit() else scoped


class SessionRegistry:
    """Thread-safe map (robot_id, map_id) -> Session with owners, TTL expiry, a cap and checkpoints.

    Args:
        ttl_s: an idle session (no open stream) lives this long after its last frame.
        max_sessions: live sessions at most.
        clock: wall-clock seconds (tests pass a fake one).
        store: the :class:`~service.serving.session_store.SessionStore` sessions are kept in (None:
            nowhere). A session it grants under token 0 is checkpointed (:meth:`checkpoint`) and
            restored at start (:meth:`restore`); one granted under a lease token >= 1 (a store shared
            by replicas) is read on open and written through (:meth:`write_through`).
        write_every: frames between two write-throughs of a leased session (1: every frame).
    """

    def __init__(self, ttl_s: float = 300.0, max_sessions: int = 256, clock: Callable[[], float] = time.time,
                 store: SessionStore | None = None, write_every: int = 1, candidates: int | None = None):
        self.ttl_s = float(ttl_s)
        #: places SIC keeps per frame and technique in these sessions (None: by map size, sic.py)
        self.candidates = candidates
        self.max_sessions = int(max_sessions)
        self.store: SessionStore = store if store is not None else NoSessionStore()
        self.write_every = max(1, int(write_every))
        #: threads for the store's calls on open (a lease may wait out a dead replica's: several at once)
        self.io = ThreadPoolExecutor(8, thread_name_prefix="session-store")
        #: threads for the per-frame write-throughs, apart from ``io``: opens waiting out dead replicas'
        #: leases (up to ``wait_s`` each) never hold the threads the streaming robots' writes need.
        #: Eight: at 64 robots x 5 Hz on a loaded 2-core machine 1, 2 and 8 threads gave p50 278 / 253
        #: / 182 ms added (benchmarks/session_store_cost.py, 1000 places; the store's CPU per write is
        #: what bounds it there, and more threads overlap more round trips)
        self.writes = ThreadPoolExecutor(8, thread_name_prefix="session-write")
        self._clock = clock
        self._lock = threading.Lock()
        self._sessions: dict[tuple[str, str], Session] = {}
        self._restored: dict[tuple[str, str], SessionSnapshot] = {}
        self._gone: set[tuple[str, str]] = set()  # sessions whose stored snapshot is to be deleted
        self._checkpoint_lock = threading.Lock()  # one checkpoint at a time
        #: called (from any thread) after a session is opened or resumed: the server publishes its sessions
        self.on_open: Callable[[], None] | None = None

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
        *,
        caller: "Principal",
        reset: bool = False,
        costs: dict[str, float] | None = None,
        hold: bool = False,
    ) -> tuple[Session, bool]:
        """The robot's session on this map version, resumed when possible; returns (session, resumed).

        ``caller`` is the verified key: a session (live or restored) of another key raises
        :class:`SessionNotYours` unless the caller is an admin. With ``hold`` the session counts one
        more open stream before the lock is released (undo with :meth:`release`).
        """
        if not robot_id or len(robot_id) > 128:
            raise SessionError("robot_id must be 1..128 characters")
        options = options.validate(available)
        robot_id = scoped_robot_id(caller.key_id, robot_id)
        key = (robot_id, map_id)
        # Take the lease (a shared store may wait for a dead replica's to lapse), then read the stored
        # state unless this replica's copy is the newest (it holds the token the store was written with).
        token, fresh = self.store.acquire(robot_id, map_id)
        try:
            with self._lock:
                current = self._sessions.get(key)
            claim = _Claim(token)
            if current is None or current.lease_token != token:
                got = self.store.fetch(robot_id, map_id)
                if got is not None and (current is None or got[1] != current.lease_token):
                    claim.saved, claim.stale = got[0], current is not None
            return self._opened(self._open(key, map_version, n_places, options, caller, reset, costs, hold, claim))
        except BaseException:
            if fresh:
                self.store.release(robot_id, map_id, token)
            raise

    def _opened(self, result: tuple[Session, bool]) -> tuple[Session, bool]:
        if self.on_open is not None:
            self.on_open()
        return result

    def _open(self, key, map_version, n_places, options, caller, reset, costs, hold, claim: "_Claim"):
        robot_id, map_id = key
        now = self._clock()
        with self._lock:
            self._expire(now)
            current = self._sessions.get(key)
            saved = claim.saved if claim.saved is not None else self._restored.get(key)
            if claim.stale:  # another replica stepped it since: theirs wins
                current = None
            holder = current or saved
            if holder is not None and holder.owner_key_id != caller.key_id and not _is_admin(caller):
                raise SessionNotYours(
                    f"robot '{robot_id}' on map '{map_id}' has a session of another API key; key "
                    f"{caller.prefix or '-'} may not open, resume or reset it")
            owner = (holder.owner_key_id, holder.owner_prefix) if holder is not None else (caller.key_id, caller.prefix)
            if current and not reset and current.map_version == map_version and current.options == options:
                current.last_seen = now
                current.lease_token = claim.token
                if hold:
                    current.streams += 1
                return current, True
            method = new_method(options, n_places, costs, self.candidates)
            if key not in self._sessions and len(self._sessions) >= self.max_sessions:
                self._evict_one()
            self._restored.pop(key, None)
            resumed = False
            if (saved and not reset and saved.map_version == map_version
                    and saved.options == _plain_options(options)):
                try:
                    method.load_state_dict(saved.state)
                    resumed = True
                except (ValueError, KeyError, TypeError) as exc:  # e.g. the sequence layer's parameters changed
                    log.warning("saved session of robot %s on %s does not load (%s); starting afresh",
                                robot_id, map_id, exc)
                    method = new_method(options, n_places, costs, self.candidates)
            base = saved if resumed else None  # the snapshot it resumes from
            session = Session(
                session_id=base.session_id if base else uuid.uuid4().hex[:16], robot_id=robot_id,
                map_id=map_id, map_version=map_version, n_places=n_places, options=options, method=method,
                frames=base.frames if base else 0, dropped=base.dropped if base else 0,
                owner_key_id=owner[0], owner_prefix=owner[1],
            )
            if base is not None:
                session.last = dict(base.last)
            session.last_seen = now
            if claim.token:  # leased: what the store holds now is the written state
                session.lease_token = claim.token
                session.saved_changes = session.changes if resumed else 0
                session.saved_frames = session.frames
            if hold:
                session.streams = 1
            self._sessions[key] = session
            return session, resumed

    def release(self, session: Session) -> None:
        """One stream of ``session`` ended (the other half of ``open(..., hold=True)``). For a leased
        session the last stream's end writes what is not written yet and gives the lease up, so the
        robot's next stream may open on any replica at once."""
        with self._lock:
            session.streams = max(0, session.streams - 1)
            last = session.streams == 0
        if last and session.lease_token:
            try:
                if session.changes != session.saved_changes:
                    self.write_through(session, force=True)
                self.store.release(session.robot_id, session.map_id, session.lease_token)
            except SessionError as exc:  # taken over, or the store is down: nothing more to give up
                log.info("releasing robot %s on %s: %s", session.robot_id, session.map_id, exc)

    def write_through(self, session: Session, force: bool = False) -> bool:
        """Write a leased session under its token when ``write_every`` frames went unwritten (or
        ``force``); :class:`LeaseLost` when another replica took it over. False for a session not
        held under a lease (checkpointed instead)."""
        if not session.lease_token:
            return False
        if not force and session.frames - session.saved_frames < self.write_every:
            return False
        with session.write_lock:  # encode and write in one step: writes reach the store in order
            for epoch in (session.epoch, None):  # None: a full write, when rows found nothing to go onto
                with session.lock:  # the new rows are read from the live ring buffers, held still
                    changes, frames = session.changes, session.frames
                    pending = self.store.prepare(session.view(), session.lease_token, epoch)
                if self.store.commit(pending):
                    break
            session.saved_changes, session.saved_at, session.saved_frames = changes, time.monotonic(), frames
        return True

    def get(self, robot_id: str, map_id: str, *, caller: "Principal") -> Session:
        """The caller's key's session of the robot (live, or restored after a restart and not yet
        resumed: then a detached copy); SessionNotFound when there is none. An admin key without
        one of its own gets the most recent session of that robot id under any key."""
        plain = robot_id
        robot_id = scoped_robot_id(caller.key_id, plain)
        with self._lock:
            self._expire(self._clock())
            session = self._sessions.get((robot_id, map_id))
            saved = self._restored.get((robot_id, map_id)) if session is None else None
            if session is None and saved is None and _is_admin(caller):
                others = [s for s in self._sessions.values()
                          if s.map_id == map_id and plain_robot_id(s.robot_id) == plain]
                if others:
                    session = max(others, key=lambda s: s.last_seen)
                    robot_id = session.robot_id
        if session is None and saved is not None:
            session = self._detached(saved)
        if session is None or session.streams == 0:
            session = self._stored(robot_id, map_id, session)  # whichever replica stepped it last
        if session is None:
            raise SessionNotFound(f"no live session for robot '{plain}' on map '{map_id}' under key "
                                  f"{caller.prefix or '-'}")
        if session.owner_key_id != caller.key_id and not _is_admin(caller):
            raise SessionNotYours(f"robot '{robot_id}' on map '{map_id}' has a session of another API key; "
                                  f"key {caller.prefix or '-'} may not read or reset it")
        return session

    def _stored(self, robot_id: str, map_id: str, local: Session | None) -> Session | None:
        """``local`` if the store holds nothing newer (this replica wrote the stored state last), else a
        detached copy of the stored session (not registered here; ``detached``), or None when there is none."""
        got = self.store.fetch(robot_id, map_id)
        if got is None:
            return local
        snapshot, fence = got
        if local is not None and fence == local.lease_token:
            return local
        return self._detached(snapshot) or local

    def _detached(self, snapshot: SessionSnapshot) -> Session | None:
        """A session built from a snapshot, for reading (not registered; ``detached``); None when
        the snapshot does not load."""
        robot_id, map_id = snapshot.robot_id, snapshot.map_id
        options = SessionOptions(tuple(snapshot.options["techniques"]), float(snapshot.options["latency_budget_ms"]),
                                 str(snapshot.options["method"]))
        n_places = int(snapshot.state.get("n_places", 0))
        try:
            method = new_method(options, n_places, candidates=self.candidates)
            method.load_state_dict(snapshot.state)
        except (ValueError, KeyError, TypeError) as exc:  # e.g. the sequence layer's parameters changed
            log.warning("the stored session of robot %s on %s does not load (%s)", robot_id, map_id, exc)
            return None
        session = Session(session_id=snapshot.session_id, robot_id=robot_id, map_id=map_id,
                          map_version=snapshot.map_version, n_places=n_places, options=options, method=method,
                          frames=snapshot.frames, dropped=snapshot.dropped, owner_key_id=snapshot.owner_key_id,
                          owner_prefix=snapshot.owner_prefix, last_seen=snapshot.last_seen)
        session.detached = True
        return session

    def reset(self, robot_id: str, map_id: str, *, caller: "Principal") -> Session:
        """Restart the robot's sequence. A session no stream holds is reset under a lease of its own
        (with a shared store: :class:`SessionBusy` while another replica streams it)."""
        session = self.get(robot_id, map_id, caller=caller)
        robot_id = session.robot_id  # the registry's name of it
        if session.detached:  # restored or read, not resumed yet: its saved snapshot goes, its robot starts afresh
            with self._lock:
                if self._restored.pop((robot_id, map_id), None) is not None:
                    self._gone.add((robot_id, map_id))
        token, fresh = 0, False
        if session.streams == 0:
            token, fresh = self.store.acquire(robot_id, map_id)
            session.lease_token = token
        try:
            with session.lock:
                session.method.reset()
                session.epoch = next(_EPOCHS)
                session.frames = 0
                session.saved_frames = 0
                session.dropped = 0
                session.recent.clear()
                session.changes += 1
            if token:
                self.write_through(session, force=True)
        finally:
            if fresh:
                self.store.release(robot_id, map_id, token)
        return session

    def list(self) -> list[Session]:
        with self._lock:
            self._expire(self._clock())
            return list(self._sessions.values())

    def _expire(self, now: float) -> None:
        dead = [k for k, s in self._sessions.items() if s.streams == 0 and now - s.last_seen > self.ttl_s]
        for k in dead:
            del self._sessions[k]
        old = [k for k, snap in self._restored.items() if now - snap.last_seen > self.ttl_s]
        for k in old:
            del self._restored[k]
        self._gone.update(dead, old)

    def _evict_one(self) -> None:
        idle = [s for s in self._sessions.values() if s.streams == 0]
        if not idle:
            raise TooManySessions(f"the server holds its maximum of {self.max_sessions} streaming sessions")
        per_owner = Counter(s.owner_key_id for s in self._sessions.values())
        victim = min(idle, key=lambda s: (-per_owner[s.owner_key_id], s.last_seen))
        del self._sessions[victim.key]
        self._gone.add(victim.key)
        log.info("evicted the idle session of robot %s on %s (key %s holds %d sessions)", victim.robot_id,
                 victim.map_id, victim.owner_prefix or "-", per_owner[victim.owner_key_id])

    # -- persistence across restarts -------------------------------------------------------------
    def checkpoint(self, budget_s: float | None = None) -> int:
        """Write every session changed since its last checkpoint to the store (longest-unsaved
        first), delete the snapshots of sessions that are gone, and renew the lease of every
        streaming leased session (writing it through when it changed, so a robot that pauses keeps
        its session here); returns how many were written.

        Runs in a thread of its own (the server's checkpoint task): it holds the registry's lock
        only to pick the sessions and each session's lock only to copy its state. With
        ``budget_s`` no new checkpoint write starts after that many seconds; the rest wait for the
        next call (leases are renewed whatever the budget: they must not lapse).
        """
        with self._checkpoint_lock:
            t0 = time.monotonic()
            with self._lock:
                self._expire(self._clock())
                gone = [k for k in self._gone if k not in self._sessions and k not in self._restored]
                self._gone.clear()
                held = [s for s in self._sessions.values() if s.lease_token and s.streams > 0]
                dirty = sorted((s for s in self._sessions.values()
                                if not s.lease_token and s.changes != s.saved_changes), key=lambda s: s.saved_at)
            written = self._renew_leases(held)
            for robot_id, map_id in gone:
                self.store.delete(robot_id, map_id)
            saved = 0
            for session in dirty:
                if saved and budget_s is not None and time.monotonic() - t0 > budget_s:
                    break  # at least one per call, so every session is written eventually
                snapshot, changes = session.snapshot()
                self.store.save(snapshot)
                session.saved_changes, session.saved_at = changes, time.monotonic()
                saved += 1
            if gone or saved:
                self.store.sync()
            return written + saved

    def _renew_leases(self, held: "Iterable[Session]") -> int:
        """Renew the leases of ``held`` (writing those that changed); returns how many were written."""
        written = 0
        for session in held:
            try:
                if session.changes != session.saved_changes:
                    written += self.write_through(session, force=True)
                elif not self.store.renew(session.robot_id, session.map_id, session.lease_token):
                    log.info("robot %s on %s was taken over by another replica", session.robot_id, session.map_id)
            except SessionError as exc:  # taken over (its next frame ends the stream), or the store is down
                log.info("renewing robot %s on %s: %s", session.robot_id, session.map_id, exc)
        return written

    def restore(self) -> int:
        """Read the store's snapshots (those within the TTL; older ones are deleted); each resumes
        when its robot reconnects under its owner's key (or an admin's) with the same options."""
        now = self._clock()
        count = 0
        self.store.recover()
        with self._lock:
            for snapshot in self.store.load():
                if now - snapshot.last_seen > self.ttl_s:
                    self._gone.add(snapshot.key)
                    continue
                self._restored[snapshot.key] = snapshot
                count += 1
        return count


@dataclass
class _Claim:
    """What :meth:`SessionRegistry.open` learnt from the store before opening: the lease token it
    holds the session under (0: not leased), the stored state another replica wrote since (if any),
    and whether that makes this replica's own copy stale."""

    token: int
    saved: SessionSnapshot | None = None
    stale: bool = False


def _plain_options(options: SessionOptions) -> dict:
    return {"techniques": list(options.techniques), "latency_budget_ms": options.latency_budget_ms,
            "method": options.method}
