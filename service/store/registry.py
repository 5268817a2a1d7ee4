"""The map registry: ready map versions loaded into memory on demand, for serving.

:class:`MapRegistry` keeps up to ``capacity`` loaded map versions (:class:`LoadedMap`), evicting
the least recently used. ``get(map)`` answers with the map's *current* version: the newest ready
version at the time it was first loaded, until :meth:`MapRegistry.refresh` swaps in a newer one.

Guarantees:

- **Nothing is mutated in place.** A :class:`LoadedMap` is frozen; a swap or an eviction only
  changes which object the registry hands out next. A session holding a LoadedMap keeps using it,
  whole and consistent, until it lets go.
- **A failed load never takes a working version down.** When the newest ready version cannot be
  loaded (corrupt or swapped model file, checksum mismatch, ...), the current version keeps serving,
  or, on a first load, the newest older ready version that loads does; the error is kept for
  :meth:`MapRegistry.last_error` and health reporting.
- **Loading one map does not block the others.** The registry's lock guards only its dictionaries
  and is never held while reading files; each map has its own load lock, so concurrent first
  requests for one map load it once, while requests for other maps (and for the map's already
  loaded current version) go on.

Deleting a map or version in the store does not reach the registry by itself: call
:meth:`MapRegistry.evict` (or :meth:`MapRegistry.refresh`) afterwards. Version numbers are never
reused (see :mod:`service.store.models_store`), so a cached ``(map, version)`` never goes stale.
"""
from __future__ import annotations

import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from ..vpr.poses import Poses
from ..vpr.techniques import Technique
from .models_store import ModelsStore, StoreError, VersionInfo, VersionNotReady


@dataclass(frozen=True)
class LoadedMap:
    """One map version in memory: its fitted techniques, place names and poses, read-only."""

    map: str
    version: int
    place_names: tuple[str, ...]
    techniques: Mapping[str, Technique]  # technique name -> fitted technique (a read-only mapping)
    info: VersionInfo
    load_seconds: float
    loaded_at: float  # time.time() when the load finished
    nbytes: int  # the fitted state of every technique
    poses: Poses | None = None  # one per place, when the version has poses

    @property
    def n_places(self) -> int:
        return len(self.place_names)

    def pose(self, place: int) -> dict | None:
        """The pose of a place as a dict (:meth:`service.vpr.poses.Poses.pose`); None without poses
        or for an index that is not a place."""
        if self.poses is None or not 0 <= place < len(self.poses):
            return None
        return self.poses.pose(place)


class MapRegistry:
    """Thread-safe, lazily loading LRU cache of ready map versions (see the module docstring)."""

    def __init__(self, store: ModelsStore, capacity: int = 4) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.store = store
        self.capacity = capacity
        self._lock = threading.Lock()  # guards the four dictionaries below, never held during I/O
        self._cache: OrderedDict[tuple[str, int], LoadedMap] = OrderedDict()  # LRU order, oldest first
        self._current: dict[str, int] = {}  # map -> the version get(map) answers with
        self._errors: dict[str, str] = {}
        self._load_locks: weakref.WeakValueDictionary[str, threading.Lock] = weakref.WeakValueDictionary()
        self._gone: dict[str, str] = {}  # map -> why it is no longer served (deleted from the store)

    # -- serving -------------------------------------------------------------------------------
    def get(self, map_name: str, version: int | None = None) -> LoadedMap:
        """The map's current version (``version=None``) or exactly ``version``, loading if needed.

        Raises the store's errors: MapNotFound, VersionNotFound, VersionNotReady; or the load's
        error (e.g. ModelFileError) when no candidate version loads.
        """
        hit = self._cached(map_name, version)
        if hit is not None:
            return hit
        with self._load_lock(map_name):
            hit = self._cached(map_name, version)  # another thread may have loaded it meanwhile
            if hit is not None:
                return hit
            if version is not None:
                info = self.store.version_info(map_name, version)
                if not info.ready:
                    raise VersionNotReady(f"map '{map_name}' v{version} is {info.status}, not ready")
                loaded = self._load_or_record(info)
                self._insert(loaded, make_current=False)
                return loaded
            loaded = self._load_newest(map_name, newer_than=None)
            self._insert(loaded, make_current=True)
            return loaded

    def refresh(self, map_name: str) -> LoadedMap:
        """Swap in the map's newest ready version if it is not the current one; returns the
        current version afterwards.

        When the newest version fails to load, the current one keeps serving (and is returned) and
        the error is kept for :meth:`last_error`. Versions newer than the current one are tried
        newest first; the first that loads becomes current. When the map has no ready version any
        more (deleted), it is evicted and the store's error raised.
        """
        with self._load_lock(map_name):
            try:
                newest = self.store.version_info(map_name)
            except StoreError:
                self.evict(map_name)
                raise
            with self._lock:
                current_version = self._current.get(map_name)
                current = self._cache.get((map_name, current_version)) if current_version is not None else None
            if current is not None and current.version == newest.version:
                self._clear_error(map_name)
                return current
            # A current version newer than the newest ready one was deleted: start over from scratch.
            floor = current.version if current is not None and current.version < newest.version else None
            try:
                loaded = self._load_newest(map_name, newer_than=floor)
            except Exception:
                if current is not None:
                    return current  # the error is recorded; the old version keeps serving
                raise
            self._insert(loaded, make_current=True)
            return loaded

    def evict(self, map_name: str) -> None:
        """Forget every loaded version of a map (holders keep theirs); e.g. after deleting it."""
        with self._lock:
            for key in [k for k in self._cache if k[0] == map_name]:
                del self._cache[key]
            self._current.pop(map_name, None)
            self._errors.pop(map_name, None)

    def forget(self, map_name: str, why: str) -> None:
        """The map vanished from the store (deleted behind this server's back): evict it and remember
        why, so that open streams on it end (:meth:`gone`) instead of serving a ghost. A later load of
        a map of that name (re-created) clears the mark."""
        self.evict(map_name)
        with self._lock:
            self._gone[map_name] = why

    def gone(self, map_name: str) -> str | None:
        """Why the map is no longer served (see :meth:`forget`), or None."""
        with self._lock:
            return self._gone.get(map_name)

    # -- health and metrics --------------------------------------------------------------------
    def loaded(self) -> list[LoadedMap]:
        """Every loaded map version, least recently used first."""
        with self._lock:
            return list(self._cache.values())

    def current_version(self, map_name: str) -> int | None:
        """The version ``get(map_name)`` answers with without loading, or None."""
        with self._lock:
            return self._current.get(map_name)

    def ready(self, map_name: str) -> bool:
        """Whether the map has a loaded current version, i.e. ``get(map_name)`` answers at once.
        Reads no file, so health checks can call it freely."""
        return self.current_version(map_name) is not None

    def last_error(self, map_name: str) -> str | None:
        """Why the map's newest ready version last failed to load; None after a successful load of it."""
        with self._lock:
            return self._errors.get(map_name)

    # -- internals -----------------------------------------------------------------------------
    def _cached(self, map_name: str, version: int | None) -> LoadedMap | None:
        with self._lock:
            if version is None:
                version = self._current.get(map_name)
                if version is None:
                    return None
            hit = self._cache.get((map_name, version))
            if hit is not None:
                self._cache.move_to_end((map_name, version))
            return hit

    def _load_lock(self, map_name: str) -> threading.Lock:
        """The map's load lock: one per map while anyone uses it (weakly held, so the names of
        maps nobody asks for any more do not accumulate)."""
        with self._lock:
            lock = self._load_locks.get(map_name)
            if lock is None:
                lock = threading.Lock()
                self._load_locks[map_name] = lock
            return lock

    def _load_newest(self, map_name: str, newer_than: int | None) -> LoadedMap:
        """Load the newest ready version that loads, trying only versions newer than
        ``newer_than`` (all when None); re-raises the newest one's error when none loads."""
        candidates = [v for v in self.store.versions(map_name) if v.ready]
        if newer_than is not None:
            candidates = [v for v in candidates if v.version > newer_than]
        if not candidates:
            raise VersionNotReady(f"map '{map_name}' has no ready version")
        first_error: Exception | None = None
        for info in reversed(candidates):
            hit = self._cached(map_name, info.version)  # e.g. loaded before by an explicit get
            if hit is not None:
                if first_error is None:
                    self._clear_error(map_name)
                return hit
            try:
                loaded = self._load_or_record(info, record=first_error is None)
            except Exception as err:
                first_error = first_error or err
                continue
            if first_error is None:
                self._clear_error(map_name)
            return loaded
        assert first_error is not None
        raise first_error

    def _load_or_record(self, info: VersionInfo, record: bool = True) -> LoadedMap:
        """Load ``info``; on failure keep the error for last_error (if ``record``) and re-raise."""
        try:
            return self._load(info)
        except Exception as err:
            if record:
                with self._lock:
                    self._errors[info.map] = f"v{info.version}: {err}"
            raise

    def _load(self, info: VersionInfo) -> LoadedMap:
        t0 = time.perf_counter()
        names = tuple(self.store.place_names(info.map, info.version))
        if len(names) != info.n_places:
            raise StoreError(f"map '{info.map}' v{info.version}: {len(names)} place names for {info.n_places} places")
        techniques = {
            name: self.store.load_artifact(info.map, info.version, name) for name in info.techniques
        }
        poses = self.store.place_poses(info.map, info.version)
        return LoadedMap(
            map=info.map, version=info.version, place_names=names, techniques=MappingProxyType(techniques),
            info=info, load_seconds=time.perf_counter() - t0, loaded_at=time.time(),
            nbytes=sum(t.nbytes() for t in techniques.values()), poses=poses,
        )

    def _insert(self, loaded: LoadedMap, make_current: bool) -> None:
        """Add a loaded version (and make it current: the atomic swap), then evict down to capacity."""
        key = (loaded.map, loaded.version)
        with self._lock:
            self._gone.pop(loaded.map, None)  # served again (re-created)
            if make_current:
                previous = self._current.get(loaded.map)
                self._current[loaded.map] = loaded.version
                if previous is not None and previous != loaded.version:
                    self._cache.pop((loaded.map, previous), None)  # superseded; holders keep theirs
            self._cache[key] = loaded
            self._cache.move_to_end(key)
            while len(self._cache) > self.capacity:
                (old_map, old_version), _ = self._cache.popitem(last=False)
                if self._current.get(old_map) == old_version:
                    del self._current[old_map]

    def _clear_error(self, map_name: str) -> None:
        with self._lock:
            self._errors.pop(map_name, None)
