"""The models store (versioned maps on disk) and the map registry (ready versions in memory).

- :mod:`service.store.models_store`: :class:`ModelsStore` — create a map version from uploaded
  images, train its techniques, read, verify, delete and recover versions; layout and guarantees
  are in that module's docstring. Its parts, one job each: ``manifest`` (a version's manifest),
  ``checks`` (upload checks), ``training`` (building and fitting techniques, progress), ``files``
  (durable writes, digests, locks), ``errors``.
- :mod:`service.store.registry`: :class:`MapRegistry` — lazy, thread-safe LRU loading of ready
  versions for serving, with atomic swaps to newer versions.
"""
from __future__ import annotations

from .models_store import (
    DEFAULT_TECHNIQUES,
    MAP_NAME_PATTERN,
    InvalidParameters,
    InvalidUpload,
    MapNotFound,
    ModelsStore,
    ProgressCallback,
    RecoveryReport,
    StoreError,
    TechniqueRecord,
    VersionConflict,
    VersionInfo,
    VersionNotFound,
    VersionNotReady,
)
from .registry import LoadedMap, MapRegistry

__all__ = [
    "DEFAULT_TECHNIQUES",
    "MAP_NAME_PATTERN",
    "InvalidParameters",
    "InvalidUpload",
    "LoadedMap",
    "MapNotFound",
    "MapRegistry",
    "ModelsStore",
    "ProgressCallback",
    "RecoveryReport",
    "StoreError",
    "TechniqueRecord",
    "VersionConflict",
    "VersionInfo",
    "VersionNotFound",
    "VersionNotReady",
]
