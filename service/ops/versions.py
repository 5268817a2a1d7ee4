"""Map versions: read one and its poses, delete one; the database's copy of the store.

The models store's files are the truth; :func:`sync` brings the version's ``maps`` /
``map_versions`` rows in step with them (:mod:`service.jobs.catalog`) after every change: an
upload, a training's start and end (the executor calls it through the hook it is given,
:func:`service.ops.jobs.make_executor`), a job queued on the version.
"""
from __future__ import annotations

from dataclasses import replace

from sqlalchemy.orm import Session, sessionmaker

from ..db.models import MapVersion
from ..jobs import catalog, manage
from ..store.models_store import StoreError, VersionInfo
from ..vpr.poses import Poses
from .context import OpsContext
from .errors import NotFound


def sync(db: sessionmaker[Session], info: VersionInfo) -> MapVersion:
    """Insert or update the rows of ``info``'s map and version to match the store; the version's row."""
    return catalog.sync_version(db, info)


def mirror(db: sessionmaker[Session], store, map_name: str, version: int, training: bool = False) -> None:
    """Bring a version's row in step with what the store holds now (nothing when the version is gone);
    ``training``: a worker starts training it (the row says ``training`` until the store says otherwise)."""
    try:
        info = store.version_info(map_name, int(version))
    except StoreError:
        return
    if training and info.status != "ready":
        info = replace(info, status="training", error=None)
    sync(db, info)


def latest_or(ops: OpsContext, map_name: str, version: int | None) -> VersionInfo:
    """The version asked for, or the map's newest one (any status) when ``version`` is None."""
    if version is None:
        return ops.store.versions(map_name)[-1]
    return ops.store.version_info(map_name, version)


def read(ops: OpsContext, map_name: str, version: int) -> VersionInfo:
    """One version, whatever its status (MapNotFound / VersionNotFound otherwise)."""
    return ops.store.version_info(map_name, version)


def poses(ops: OpsContext, map_name: str, version: int) -> Poses:
    """The poses of a version's places, in route order; :class:`NotFound` when its places have none."""
    found = ops.store.place_poses(map_name, version)
    if found is None:
        raise NotFound(f"map '{map_name}' v{version}: its places have no poses")
    return found


def delete(ops: OpsContext, map_name: str, version: int) -> None:
    """Delete one version (files, row; its jobs keep their history) unless it is in use: a live robot
    session, a queued or running job, a training outside the queue (VersionConflict naming it). A
    server's registry stops serving it."""
    manage.delete_version(ops.store, ops.db, map_name, version, sessions_on=ops.sessions_on, ttl_s=ops.session_ttl_s)
    if ops.registry is not None and ops.registry.current_version(map_name) == version:
        ops.registry.evict(map_name)
