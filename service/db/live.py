"""The robot sessions running servers hold, in the database: a delete through any door sees them.

A server publishes its live sessions (streaming, or idle within its session TTL) every few seconds
and whenever a robot opens one (:func:`publish`), and withdraws them when it stops (:func:`withdraw`).
Whoever deletes a map version — the local ``vprloc map delete`` on the data directory, any replica's
API — asks :func:`robots_on` and refuses while a robot is on it, as the server's own delete does with
its in-memory sessions. A server that died without withdrawing stops counting once its rows'
heartbeat is older than the freshness window (:data:`FRESH_S`).
"""
from __future__ import annotations

import os
import secrets
import socket
from collections.abc import Iterable
from datetime import datetime, timedelta, timezone

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session, sessionmaker

from .models import LiveSession, utcnow

#: Rows whose heartbeat is older than this many seconds belong to a server that is gone (generous: a
#: server on a loaded machine publishes late, and a refused delete is cheaper than a ghost map).
FRESH_S = 120.0


def server_id() -> str:
    """An id unique to this server process: ``host:pid:random``."""
    return f"{socket.gethostname()[:120]}:{os.getpid()}:{secrets.token_hex(4)}"


def publish(db: sessionmaker[Session], server: str, sessions: Iterable[tuple[str, str, int, float]],
            ttl_s: float) -> int:
    """Replace ``server``'s rows by ``sessions`` ((robot, map, version, last_seen epoch seconds) each);
    ``ttl_s``: the server's session TTL, which a refusal names."""
    now = utcnow()
    rows = {(robot, map_name): (version, last_seen) for robot, map_name, version, last_seen in sessions}
    with db() as session, session.begin():
        session.execute(delete(LiveSession).where(LiveSession.server_id == server))
        session.add_all(LiveSession(server_id=server, robot_id=robot, map_name=map_name, map_version=int(version),
                                    last_seen=datetime.fromtimestamp(last_seen, timezone.utc), ttl_s=float(ttl_s),
                                    heartbeat_at=now)
                        for (robot, map_name), (version, last_seen) in rows.items())
    return len(rows)


def session_ttl(db: sessionmaker[Session], map_name: str, fresh_s: float = FRESH_S) -> float | None:
    """The longest session TTL of the servers with a live session on ``map_name`` (None: none has one)."""
    since = utcnow() - timedelta(seconds=fresh_s)
    with db() as session:
        return session.scalar(select(func.max(LiveSession.ttl_s)).where(LiveSession.map_name == map_name,
                                                                          LiveSession.heartbeat_at >= since))


def withdraw(db: sessionmaker[Session], server: str) -> None:
    """Delete ``server``'s rows (it stops)."""
    with db() as session, session.begin():
        session.execute(delete(LiveSession).where(LiveSession.server_id == server))


def robots_on(db: sessionmaker[Session], map_name: str, version: int, fresh_s: float = FRESH_S,
              exclude_server: str | None = None) -> list[str]:
    """The robots with a live session on ``map_name`` v``version`` on any server that published within
    ``fresh_s`` seconds (``exclude_server``: one whose own sessions the caller already knows)."""
    since = utcnow() - timedelta(seconds=fresh_s)
    query = select(LiveSession.robot_id).where(LiveSession.map_name == map_name, LiveSession.map_version == version,
                                               LiveSession.heartbeat_at >= since)
    if exclude_server is not None:
        query = query.where(LiveSession.server_id != exclude_server)
    with db() as session:
        return sorted(set(session.scalars(query)))
