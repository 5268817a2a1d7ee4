"""What a use case works on: :class:`OpsContext`.

A server builds one over its long-lived parts (:class:`service.app.ServiceContext`); the command
line's local mode builds one over the data directory and the database (no live sessions, no
loaded maps).
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy.orm import Session, sessionmaker

from ..serving.sessions import SessionRegistry
from ..store import MapRegistry, ModelsStore

#: ``sessions_on(map, version)`` -> the robot ids of live sessions on that version.
SessionsOn = Callable[[str, int], Sequence[str]]


def no_sessions(_map: str, _version: int) -> Sequence[str]:
    """No live sessions anywhere (a process that serves no robots and cannot see a server's)."""
    return ()


@dataclass
class OpsContext:
    """The models store, the database and the defaults the use cases apply.

    ``sessions_on``: the robots on a map version (a server: its own sessions and every other
    server's published ones, :meth:`service.app.ServiceContext.robots_on`); a delete refuses a
    version a robot streams against. ``registry``: a server's loaded maps, which a delete evicts.
    ``live``: a server's own robot sessions.
    ``session_ttl_s``: the idle-session lifetime a refused delete names.
    """

    store: ModelsStore
    db: sessionmaker[Session]
    data_dir: Path
    default_techniques: tuple[str, ...]
    max_attempts: int = 3
    timeout_s: int | None = None
    session_ttl_s: float | None = None
    sessions_on: SessionsOn = field(default=no_sessions)
    registry: MapRegistry | None = None
    live: SessionRegistry | None = None
