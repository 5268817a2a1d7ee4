"""The database's mirror of the models store: ``maps`` and ``map_versions`` rows.

The store's files are the truth for artifacts (what a version holds, whether it is ready); the rows
mirror them so that jobs can reference a version and listings can join jobs to versions. Every
writer (the API after an upload or delete, a worker after training) calls :func:`sync_version`
with the store's :class:`~service.store.models_store.VersionInfo`, so the two agree after each step.
"""
from __future__ import annotations

from datetime import datetime

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from ..db.models import Map, MapVersion, MapVersionStatus
from ..store.models_store import VersionInfo


def _parse_time(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text.replace("Z", "+00:00"))


def sync_version(sessions: sessionmaker[Session], info: VersionInfo) -> MapVersion:
    """Insert or update the rows of ``info``'s map and version to match the store; returns the version row."""
    for attempt in range(2):  # a concurrent first upload of the same map may insert the Map row first
        try:
            with sessions() as session, session.begin():
                map_row = session.scalars(select(Map).where(Map.name == info.map)).one_or_none()
                if map_row is None:
                    map_row = Map(name=info.map, description="")
                    session.add(map_row)
                    session.flush()
                row = session.scalars(
                    select(MapVersion).where(MapVersion.map_id == map_row.id, MapVersion.version == info.version)
                ).one_or_none()
                if row is None:
                    row = MapVersion(map_id=map_row.id, version=info.version,
                                     created_at=_parse_time(info.created_at) or datetime.now().astimezone())
                    session.add(row)
                row.status = MapVersionStatus(info.status)
                row.n_places = info.n_places
                row.techniques = list(info.techniques)
                row.error = info.error
                row.ready_at = _parse_time(info.ready_at)
                row.artifact_path = f"maps/{info.map}/v{info.version}/artifacts" if info.ready else None
                session.flush()
                return row
        except IntegrityError:
            if attempt:
                raise
    raise AssertionError("unreachable")


def version_row_id(sessions: sessionmaker[Session], map_name: str, version: int) -> int | None:
    """The ``map_versions.id`` of a version, None when it has no row."""
    with sessions() as session:
        return session.scalar(
            select(MapVersion.id).join(Map).where(Map.name == map_name, MapVersion.version == version)
        )


def delete_version(sessions: sessionmaker[Session], map_name: str, version: int) -> None:
    """Remove a version's row (jobs keep their history with ``map_version_id`` NULL)."""
    row_id = version_row_id(sessions, map_name, version)
    if row_id is not None:
        with sessions() as session, session.begin():
            session.execute(delete(MapVersion).where(MapVersion.id == row_id))


def delete_map(sessions: sessionmaker[Session], map_name: str) -> None:
    """Remove a map's row and, by cascade, its versions' rows."""
    with sessions() as session, session.begin():
        session.execute(delete(Map).where(Map.name == map_name))
