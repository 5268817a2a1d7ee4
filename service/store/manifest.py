"""A map version's manifest (``manifest.json``): its status, checksums and timings, and how it is
read and written. The layout of a version is in :mod:`service.store.models_store`."""
from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

MANIFEST_FORMAT = "vprloc-map-version"
MANIFEST_VERSION = 1

Status = Literal["created", "training", "ready", "failed", "cancelled"]


@dataclass(frozen=True)
class TechniqueRecord:
    """One trained technique of a version, as the manifest records it."""

    params: Mapping[str, Any]  # the fitted technique's own (complete) constructor parameters
    sha256: str  # of artifacts/<technique>.safetensors
    bytes: int  # size of that file
    fit_seconds: float
    resident_bytes: int | None = None  # what the loaded technique holds in memory (Technique.resident_bytes)


@dataclass(frozen=True)
class VersionInfo:
    """The manifest of one map version, plus where it lives."""

    map: str
    version: int
    status: Status
    n_places: int
    techniques: Mapping[str, TechniqueRecord]
    references_sha256: str
    created_at: str  # ISO 8601, UTC
    ready_at: str | None
    error: str | None
    path: Path
    trainer: Mapping[str, Any] | None = None  # {"pid", "host", "started_at"} of the last training
    description: str = ""  # free text given at creation
    extends: int | None = None  # the version whose places this one starts with (ModelsStore.create_version)
    #: the places' poses in ``poses.json``: {"kind", "frame_id", "orientation": bool, "sha256"}; None: no poses
    poses: Mapping[str, Any] | None = None

    @property
    def ready(self) -> bool:
        return self.status == "ready"

    @property
    def has_poses(self) -> bool:
        """Whether each place has a pose (:meth:`ModelsStore.place_poses`)."""
        return self.poses is not None

    def to_manifest(self) -> dict[str, Any]:
        return {
            "format": MANIFEST_FORMAT,
            "format_version": MANIFEST_VERSION,
            "map": self.map,
            "version": self.version,
            "status": self.status,
            "n_places": self.n_places,
            "techniques": {
                name: {"params": dict(r.params), "sha256": r.sha256, "bytes": r.bytes, "fit_seconds": r.fit_seconds,
                       **({"resident_bytes": r.resident_bytes} if r.resident_bytes is not None else {})}
                for name, r in self.techniques.items()
            },
            "references_sha256": self.references_sha256,
            "created_at": self.created_at,
            "ready_at": self.ready_at,
            "error": self.error,
            "trainer": dict(self.trainer) if self.trainer is not None else None,
            "description": self.description,
            **({"extends": self.extends} if self.extends is not None else {}),
            **({"poses": dict(self.poses)} if self.poses is not None else {}),
        }

    @classmethod
    def from_manifest(cls, data: Mapping[str, Any], path: Path) -> VersionInfo:
        """Parse a manifest; ValueError/KeyError/TypeError when it is malformed."""
        if data.get("format", MANIFEST_FORMAT) != MANIFEST_FORMAT:
            raise ValueError(f"not a map version manifest (format {data.get('format')!r})")
        if data.get("format_version", MANIFEST_VERSION) != MANIFEST_VERSION:
            raise ValueError(f"manifest format version {data.get('format_version')} is not supported")
        status = data["status"]
        if status not in ("created", "training", "ready", "failed", "cancelled"):
            raise ValueError(f"unknown status {status!r}")
        techniques = {
            str(name): TechniqueRecord(
                params=dict(r["params"]), sha256=str(r["sha256"]), bytes=int(r["bytes"]),
                fit_seconds=float(r["fit_seconds"]),
                resident_bytes=int(r["resident_bytes"]) if r.get("resident_bytes") is not None else None,
            )
            for name, r in dict(data.get("techniques") or {}).items()
        }
        return cls(
            map=str(data["map"]), version=int(data["version"]), status=status, n_places=int(data["n_places"]),
            techniques=techniques, references_sha256=str(data["references_sha256"]),
            created_at=str(data["created_at"]), ready_at=data.get("ready_at"), error=data.get("error"),
            path=path, trainer=data.get("trainer"), description=str(data.get("description") or ""),
            extends=int(data["extends"]) if data.get("extends") is not None else None,
            poses=_poses_record(data.get("poses")),
        )


def _poses_record(record: Any) -> dict[str, Any] | None:
    """The manifest's ``poses`` entry, checked (absent in versions made before places had poses)."""
    if record is None:
        return None
    if not isinstance(record, Mapping) or not isinstance(record.get("sha256"), str):
        raise ValueError(f"malformed poses record {record!r}")
    return {"kind": str(record["kind"]), "frame_id": str(record.get("frame_id") or ""),
            "orientation": bool(record.get("orientation")), "sha256": record["sha256"]}


@dataclass
class RecoveryReport:
    """What :meth:`ModelsStore.recover` did."""

    failed: list[tuple[str, int]] = field(default_factory=list)  # versions marked failed
    removed: list[Path] = field(default_factory=list)  # leftover staging folders and files removed


def manifest_bytes(info: VersionInfo) -> bytes:
    return (json.dumps(info.to_manifest(), indent=2, sort_keys=True) + "\n").encode()
