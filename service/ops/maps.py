"""Maps: list them with their versions, read one, upload a reference traversal as a new version, delete one.

The models store's files are the truth; each change is mirrored into the ``maps`` and
``map_versions`` rows (:func:`service.ops.versions.sync`) so jobs can reference versions.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from ..jobs import manage
from ..store.models_store import VersionInfo
from ..vpr.poses import Poses
from . import versions
from .context import OpsContext


@dataclass(frozen=True)
class MapState:
    """A map's versions (oldest first) as the store records them, and its newest ready one."""

    name: str
    versions: list[VersionInfo]
    ready_version: int | None


def read(ops: OpsContext, name: str) -> MapState:
    """One map (MapNotFound when there is none)."""
    found = ops.store.versions(name)
    ready = [v.version for v in found if v.ready]
    return MapState(name, found, max(ready) if ready else None)


def names(ops: OpsContext) -> list[str]:
    """The maps' names, sorted."""
    return ops.store.list_maps()


def list_all(ops: OpsContext) -> list[MapState]:
    """Every map, by name."""
    return [read(ops, name) for name in names(ops)]


def create_version(ops: OpsContext, name: str, images: Sequence[tuple[str, bytes]],
                   place_names: Sequence[str] | None = None, description: str = "", extends: int | None = None,
                   place_poses: Poses | None = None) -> VersionInfo:
    """A new version of map ``name`` (created if new) from validated reference images in route order,
    ``extends``: a ready version whose places come first; its row mirrored."""
    info = ops.store.create_version(name, images, place_names, description, extends, place_poses)
    versions.sync(ops.db, info)
    return info


def delete(ops: OpsContext, name: str) -> list[int]:
    """Delete a map and all its versions unless one is in use (VersionConflict naming the robot session,
    the job or the training); returns the versions deleted. A server's registry stops serving it."""
    deleted = manage.delete_map(ops.store, ops.db, name, sessions_on=ops.sessions_on, ttl_s=ops.session_ttl_s)
    if ops.registry is not None:
        ops.registry.evict(name)
    return deleted
