"""The models store: maps made of immutable, numbered versions on disk.

A *map* is a named reference traversal; each upload of it is a new *version* holding the original
reference images, one name per place and, once trained, one model file per technique::

    <root>/maps/<map>/v<version>/
        references/000000.<ext>    the uploaded reference images, original bytes, route order
        places.json                {"names": [...]}, one name per place
        poses.json                 one pose per place, when the version has poses (see .place_poses)
        artifacts/<technique>.safetensors + <technique>.json   (format of service.vpr.artifacts)
        manifest.json              status, checksums and timings (see VersionInfo)
        .lock                      flock held by the process training this version
    <root>/locks/<map>.lock        flock that serialises version allocation and deletion in a map
    <root>/locks/<map>.last        the last version number issued for the map
    <root>/tmp/                    staging areas (same filesystem as maps/, so renames are atomic)

A version goes ``created -> training -> ready``, ``-> failed`` or, when the training is cancelled
(its progress callback raises), ``-> cancelled``; a failed or cancelled version may be trained
again; a ready version never changes.

Guarantees (POSIX filesystem with rename and flock; Linux local disks and NFSv4 qualify):

- **Whole or nothing.** ``create_version`` decodes every image before it writes a byte, stages the
  version under ``tmp/`` and renames it into ``maps/<map>/v<N>``; a reader never sees a partial
  version. ``train_version`` stages the model files in ``artifacts.tmp-<pid>-<rand>/``, fsyncs
  them and renames the folder to ``artifacts/`` before the manifest says ``ready``; a failed or
  cancelled training leaves no ``artifacts/``.
- **Atomic manifest.** ``manifest.json`` is replaced by write-to-temporary + fsync + ``os.replace``:
  readers see the old or the new manifest, never a mix.
- **Distinct, never reused version numbers.** The next number is ``max(existing, last issued) + 1``,
  chosen under the map's flock, so concurrent creators (threads or processes) get distinct
  versions, and a number freed by a deletion is not issued again: ``(map, version)`` always names
  the same content, which lets caches such as :class:`~service.store.registry.MapRegistry` key on it.
- **Crash recovery.** The trainer holds the version's ``.lock`` for the whole training, and a
  creator holds the lock of its staging folder; a lock nobody holds means its owner died.
  ``recover()`` (call it at start-up) marks such ``training`` versions ``failed`` and removes their
  staging leftovers, without touching work a live process still holds.

Readers take no lock: every file they read is either immutable or replaced atomically.

The parts: :mod:`.reader` (the reading side, :class:`~.reader.StoreReader`), :mod:`.manifest` (the
manifest), :mod:`.checks` (upload checks), :mod:`.training` (building and fitting techniques,
progress), :mod:`.files` (durable writes, digests, locks) and :mod:`.errors`; this module is the
store itself and its writers.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import secrets
import shutil
import socket
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..vpr.artifacts import save_technique
from ..vpr.images import ImageError, ImageInput, decode_image
from ..vpr.poses import Poses
from . import place_poses
from ..vpr.techniques import DEFAULT_TECHNIQUES, Technique
from .checks import (
    MAP_NAME_PATTERN,
    MAX_DESCRIPTION,
    MIN_PLACES,
    check_map_name,
    check_place_names,
    check_upload_item,
    extension,
)
from .errors import (
    InvalidParameters,
    InvalidUpload,
    MapNotFound,
    StoreError,
    VersionConflict,
    VersionNotFound,
    VersionNotReady,
)
from .files import (
    atomic_write,
    digest_of_digests,
    fsync_dir,
    fsync_tree,
    now,
    remove_empty_dir,
    try_flock,
    write_file,
)
from .manifest import (
    MANIFEST_FORMAT,
    MANIFEST_VERSION,
    RecoveryReport,
    Status,
    TechniqueRecord,
    VersionInfo,
    manifest_bytes,
)
from .reader import StoreReader
from .training import (
    COMMIT_SHARE,
    REFERENCES_SHARE,
    FitFunction,
    ProgressCallback,
    ProgressReporter,
    build_techniques,
    describe,
    fit_here,
    technique_progress,
)

__all__ = [
    "DEFAULT_TECHNIQUES", "MAP_NAME_PATTERN", "MANIFEST_FORMAT", "MANIFEST_VERSION", "FitFunction",
    "InvalidParameters", "InvalidUpload", "MapNotFound", "ModelsStore", "ProgressCallback", "RecoveryReport",
    "Status", "StoreError", "TechniqueRecord", "VersionConflict", "VersionInfo", "VersionNotFound",
    "VersionNotReady",
]


def _from_the_first(tech: Technique) -> int:
    """A technique trained from scratch reads every reference."""
    return 0


class ModelsStore(StoreReader):
    """Versioned maps on disk under ``root`` (see the module docstring for layout and guarantees):
    creating, training, extending, deleting and recovering versions; the reading side is
    :class:`~service.store.reader.StoreReader`'s."""

    # -- creating ------------------------------------------------------------------------------
    def create_version(
        self,
        map_name: str,
        images: Sequence[tuple[str, bytes]],
        place_names: Sequence[str] | None = None,
        description: str = "",
        extends: int | None = None,
        poses: Poses | None = None,
    ) -> VersionInfo:
        """Store a new version of ``map_name`` from ``(filename, bytes)`` pairs in route order.

        Every image is decoded and checked first; any problem raises :class:`InvalidUpload` naming
        the file, and nothing is stored. ``place_names`` defaults to the file names; ``description``
        is free text kept in the manifest; ``poses``: one pose per image (:meth:`place_poses`).
        Returns the new version, status ``created``.

        ``extends``: a ready version of the same map whose places come first (its reference files
        and names, then ``images`` as places ``n .. n + len(images) - 1``). Training such a version
        appends the new places to the base's models where a technique can (see :meth:`train_version`).
        The base's places and the new ones both have poses, or neither has.
        """
        check_map_name(map_name, InvalidUpload)
        if extends is not None:
            base = self.version_info(map_name, int(extends))
            if not base.ready:
                raise VersionNotReady(f"map '{map_name}' v{base.version} is {base.status}, not ready: cannot extend it")
            if isinstance(images, (str, bytes)) or not isinstance(images, Sequence) or len(images) < 1:
                raise InvalidUpload("extending a map needs at least one new reference image")
            new_names = [check_upload_item(i, item)[0] for i, item in enumerate(images)] \
                if place_names is None else list(place_names)
            poses = place_poses.extended(self.place_poses(map_name, base.version), poses, base.version, len(images))
            images = [(p.name, p.read_bytes()) for p in self.reference_paths(map_name, base.version)] + list(images)
            place_names = self.place_names(map_name, base.version) + new_names
            description = description or f"v{base.version} + {len(new_names)} places"
        if not isinstance(description, str) or len(description) > MAX_DESCRIPTION:
            raise InvalidUpload(f"description must be a string of at most {MAX_DESCRIPTION} characters")
        if isinstance(images, (str, bytes)) or not isinstance(images, Sequence):
            raise InvalidUpload("images must be a sequence of (filename, bytes) pairs")
        if len(images) < MIN_PLACES:
            raise InvalidUpload(f"a map needs at least {MIN_PLACES} reference images, got {len(images)}")
        files: list[tuple[str, bytes]] = []
        digests: list[str] = []
        for i, item in enumerate(images):
            filename, data = check_upload_item(i, item)
            try:
                decode_image(data, what=f"image {i} ({filename!r})")
            except ImageError as err:
                raise InvalidUpload(str(err)) from err
            files.append((filename, data))
            digests.append(hashlib.sha256(data).hexdigest())
        names = check_place_names([f for f, _ in files] if place_names is None else place_names, len(files))
        poses = place_poses.checked(poses, len(files))

        staging, lock_fd = self._new_staging(map_name)
        try:
            refs = staging / "references"
            refs.mkdir()
            digits = max(6, len(str(len(files) - 1)))
            for i, (filename, data) in enumerate(files):
                write_file(refs / f"{i:0{digits}d}{extension(filename, data)}", data)
            fsync_dir(refs)
            write_file(staging / "places.json", json.dumps({"names": names}, indent=1).encode())
            poses_record = None
            if poses is not None:
                poses_data, poses_record = place_poses.encode(poses)
                write_file(staging / place_poses.POSES_FILE, poses_data)
            with self._map_lock(map_name):
                version = self._next_version(map_name)
                final = self._maps / map_name / f"v{version}"
                info = VersionInfo(
                    map=map_name, version=version, status="created", n_places=len(files), techniques={},
                    references_sha256=digest_of_digests(digests), created_at=now(), ready_at=None,
                    error=None, path=final, description=description,
                    extends=None if extends is None else int(extends), poses=poses_record,
                )
                write_file(staging / "manifest.json", manifest_bytes(info))
                fsync_dir(staging)
                final.parent.mkdir(exist_ok=True)
                self._record_last_version(map_name, version)  # first: a failed rename only skips a number
                os.rename(staging, final)  # the target cannot exist: numbers are allocated under the lock
                fsync_dir(final.parent)
            return info
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        finally:
            os.close(lock_fd)

    def _new_staging(self, map_name: str) -> tuple[Path, int]:
        """A fresh staging folder ``tmp/create-...`` and the descriptor of the flock held on its
        ``.lock``. The folder is set up under a dot-name and renamed, so recover() never sees a
        ``create-`` folder whose lock was not yet taken."""
        name = f"create-{map_name}-{os.getpid()}-{secrets.token_hex(4)}"
        hidden = self._tmp / f".{name}"
        hidden.mkdir()
        lock_fd = try_flock(hidden / ".lock")
        assert lock_fd is not None  # a folder we have just made is ours alone
        os.rename(hidden, self._tmp / name)
        return self._tmp / name, lock_fd

    # -- training ------------------------------------------------------------------------------
    def train_version(
        self,
        map_name: str,
        version: int,
        techniques: Sequence[str] = DEFAULT_TECHNIQUES,
        params: Mapping[str, Mapping[str, Any]] | None = None,
        progress: ProgressCallback | None = None,
        seed: int = 0,
        fit: FitFunction | None = None,
    ) -> VersionInfo:
        """Fit ``techniques`` on the version's references, store their model files, mark it ready.

        ``params`` gives constructor parameters per technique, e.g. ``{"region_drosonet":
        {"epochs": 40, "lr": 0.005}}``; ``seed`` goes to every technique that takes one and is not
        given one in ``params``. While running the status is ``training``. On any exception,
        the version is marked ``failed`` with the error — or ``cancelled`` with its reason when
        ``progress`` raised it (a cancellation) —, no ``artifacts/`` is left, and the exception
        propagates unchanged. A ready version, or one another process is training, raises
        :class:`VersionConflict`; a failed or cancelled one may be trained again. ``fit`` replaces how each
        technique is fitted (see :data:`FitFunction`); everything else, saving included, is unchanged.
        """
        unfitted = build_techniques(techniques, params, seed)
        vdir = self._version_dir(map_name, version)
        lock_fd = try_flock(vdir / ".lock")
        if lock_fd is None:
            raise VersionConflict(f"map '{map_name}' v{version} is being trained by another process")
        try:
            info = self._read_info(vdir)
            if info.status == "ready":
                raise VersionConflict(f"map '{map_name}' v{version} is ready; a ready version is immutable")
            self._clear_artifacts(vdir)  # leftovers of a training that died (we hold the lock)
            info = replace(
                info, status="training", techniques={}, ready_at=None, error=None,
                trainer={"pid": os.getpid(), "host": socket.gethostname(), "started_at": now()},
            )
            self._write_info(info)
            report = ProgressReporter(progress)
            staging = vdir / f"artifacts.tmp-{os.getpid()}-{secrets.token_hex(4)}"
            try:
                fit = fit or fit_here
                first: Callable[[Technique], int] = _from_the_first
                if info.extends is not None:
                    fit, first = self._extension_fit(info, fit)
                records = self._fit_all(info, unfitted, staging, report, fit, first)
                report(1.0 - COMMIT_SHARE, "commit", "publishing the model files")
                fsync_tree(staging)
                os.rename(staging, vdir / "artifacts")
                fsync_dir(vdir)
                info = replace(info, status="ready", techniques=records, ready_at=now(), error=None)
                self._write_info(info)
            except BaseException as exc:
                shutil.rmtree(staging, ignore_errors=True)
                status: Status
                if report.raised(exc):  # the progress callback stopped it: cancelled, with its reason
                    status, error = "cancelled", str(exc) or None
                else:
                    status, error = "failed", describe(exc)
                try:
                    self._clear_artifacts(vdir)
                    self._write_info(replace(info, status=status, techniques={}, ready_at=None, error=error))
                except OSError:
                    pass  # the lock is released below: recover() will mark it failed
                raise
            try:
                report(1.0, "ready", f"{len(records)} technique(s) trained")
            except Exception:
                pass  # a cancellation arriving now is too late: the version is ready
            return info
        finally:
            os.close(lock_fd)

    def extend_version(
        self,
        map_name: str,
        images: Sequence[tuple[str, bytes]],
        base_version: int | None = None,
        place_names: Sequence[str] | None = None,
        progress: ProgressCallback | None = None,
        poses: Poses | None = None,
    ) -> VersionInfo:
        """A new, ready version of ``map_name``: the places of ``base_version`` (default: the newest
        ready one) followed by ``images`` (place names default to the file names and continue the
        base's list), trained with the base's techniques and parameters (:meth:`create_version` with
        ``extends``, then :meth:`train_version`). The base version is not touched; serving swaps to
        the new one as to any new version."""
        if base_version is None:
            ready = [v for v in self.versions(map_name) if v.ready]
            if not ready:
                raise VersionNotReady(f"map '{map_name}' has no ready version to extend")
            base_version = ready[-1].version
        base = self.version_info(map_name, base_version)
        created = self.create_version(map_name, images, place_names=place_names, extends=base.version, poses=poses)
        # indices_sha is re-derived from the seed (and checked when a model loads), so it is not passed
        params = {name: {k: v for k, v in r.params.items() if k != "indices_sha"}
                  for name, r in base.techniques.items()}
        return self.train_version(map_name, created.version, techniques=tuple(base.techniques), params=params,
                                  progress=progress)

    def _extension_fit(self, info: VersionInfo, fit: FitFunction) -> tuple[FitFunction, Callable[[Technique], int]]:
        """How a version that extends another fits each technique, and the first reference each
        needs. One whose map is a descriptor per place (``appendable``) and that the base trained
        with the same parameters loads the base's model and appends the new places: equal to
        fitting on all of them, and only the new references are decoded. Any other technique is
        fitted by ``fit`` on all places, and its progress says so: RegionDrosoNet has one output
        column per place, and training only the new ones did not come close to a full training
        (``benchmarks/region_drosonet_extend.py``)."""
        assert info.extends is not None
        base = self.version_info(info.map, info.extends)
        new = info.n_places - base.n_places

        def appends(tech: Technique) -> bool:
            record = base.techniques.get(tech.name)
            return bool(tech.appendable and base.ready and record is not None and dict(record.params) == tech.params())

        def first(tech: Technique) -> int:
            return base.n_places if appends(tech) else 0

        def extension_fit(tech: Technique, references: Sequence[np.ndarray], progress) -> None:
            if not appends(tech):
                why = ("its map is trained per place" if not tech.appendable
                       else f"v{base.version} has no {tech.name} fitted with these parameters")
                progress(0.0, f"{tech.name} cannot append places ({why}): trained again on all {info.n_places}")
                fit(tech, references, progress)
                return
            progress(0.0, f"{tech.name}: appending {new} places to v{base.version}'s {base.n_places}")
            # the new references only (``first``)
            tech.extend_from(self.load_artifact(info.map, base.version, tech.name), references, progress=progress)

        return extension_fit, first

    def _fit_all(
        self, info: VersionInfo, unfitted: dict[str, Technique], staging: Path, report: ProgressReporter,
        fit: FitFunction, first: Callable[[Technique], int],
    ) -> dict[str, TechniqueRecord]:
        report(0.0, "references", f"decoding {info.n_places} reference images")
        # Each technique is fitted on the references decoded as it reads frames in serving (its own
        # input_spec), from the first one it needs (``first``: all but when it appends to a base
        # version); techniques with the same declaration and start share one decoded list.
        decoded: dict[tuple[ImageInput, int], list[np.ndarray]] = {}
        keys = {name: (tech.input_spec(), first(tech)) for name, tech in unfitted.items()}
        for key in keys.values():
            if key not in decoded:
                decoded[key] = self.load_references(info.map, info.version, key[0], start=key[1])
                if len(decoded[key]) != info.n_places - key[1]:
                    raise StoreError(f"map '{info.map}' v{info.version}: {len(decoded[key]) + key[1]} reference "
                                     f"files, the manifest records {info.n_places}")
        staging.mkdir()
        weights = [tech.fit_weight for tech in unfitted.values()]
        span = 1.0 - REFERENCES_SHARE - COMMIT_SHARE
        start = REFERENCES_SHARE
        records: dict[str, TechniqueRecord] = {}
        for name, weight in zip(list(unfitted), weights, strict=True):
            tech = unfitted.pop(name)  # dropped once saved: only one fitted technique in memory at a time
            share = span * weight / sum(weights)
            stage = f"fit:{name}"
            report(start, stage, f"fitting {name} on {info.n_places} places")
            t0 = time.perf_counter()
            fit(tech, decoded[keys[name]], technique_progress(report, stage, start, share))
            fit_seconds = time.perf_counter() - t0
            saved = save_technique(tech, staging / name)
            records[name] = TechniqueRecord(
                params=tech.params(), sha256=saved["sha256"], bytes=saved["bytes"], fit_seconds=round(fit_seconds, 3),
                resident_bytes=tech.resident_bytes(),
            )
            start += share
            report(start, stage, f"{name} fitted in {fit_seconds:.1f} s ({saved['bytes']} bytes)")
        return records

    # -- deleting ------------------------------------------------------------------------------
    def delete_version(self, map_name: str, version: int) -> None:
        """Remove one version (VersionConflict while it is being trained). Its number is not reused."""
        with self._map_lock(map_name):
            vdir = self._version_dir(map_name, version)
            lock_fd = try_flock(vdir / ".lock")
            if lock_fd is None:
                raise VersionConflict(f"map '{map_name}' v{version} is being trained; cancel the training first")
            try:
                doomed = self._tmp / f"deleted-{map_name}-v{version}-{secrets.token_hex(4)}"
                os.rename(vdir, doomed)  # disappears atomically for readers
            finally:
                os.close(lock_fd)
            remove_empty_dir(self._maps / map_name)
        shutil.rmtree(doomed, ignore_errors=True)

    def delete_map(self, map_name: str) -> None:
        """Remove a map and all its versions (VersionConflict while one is being trained). Its
        version numbers are not reused should a map of the same name be created again."""
        with self._map_lock(map_name):
            dirs = list(self._version_dirs(map_name))
            if not dirs:
                raise MapNotFound(f"no map named '{map_name}'")
            fds: list[int] = []
            try:
                for version, vdir in dirs:
                    fd = try_flock(vdir / ".lock")
                    if fd is None:
                        raise VersionConflict(
                            f"map '{map_name}' v{version} is being trained; cancel the training first"
                        )
                    fds.append(fd)
                doomed = self._tmp / f"deleted-{map_name}-{secrets.token_hex(4)}"
                os.rename(self._maps / map_name, doomed)
            finally:
                for fd in fds:
                    os.close(fd)
        shutil.rmtree(doomed, ignore_errors=True)

    def cancel_stopped_training(self, map_name: str, version: int, reason: str) -> bool:
        """Mark ``cancelled`` (with ``reason``) a version whose training was cancelled and then stopped by
        force (its worker never reached an epoch boundary within the grace period): call after the
        trainer is dead, before :meth:`recover` would call it ``failed``. True if the version said
        ``training``; False when it is gone, being trained by a live process, or already ended."""
        try:
            vdir = self._version_dir(map_name, version)
        except StoreError:
            return False
        lock_fd = try_flock(vdir / ".lock")
        if lock_fd is None:
            return False  # a live trainer holds it
        try:
            info = self._read_info(vdir)
            if info.status != "training":
                return False
            self._clear_artifacts(vdir)
            self._write_info(replace(info, status="cancelled", techniques={}, ready_at=None, error=reason))
            return True
        finally:
            os.close(lock_fd)

    # -- recovery ------------------------------------------------------------------------------
    def recover(self) -> RecoveryReport:
        """Clean up after processes that died: call at start-up (safe while other processes work).

        Versions left ``training`` whose lock nobody holds are marked ``failed``; staging folders
        of dead creators and trainers, half-deleted versions and stray manifest temporaries are
        removed. Anything a live process holds a lock on is left alone.
        """
        report = RecoveryReport()
        for entry in sorted(self._tmp.iterdir()):
            if entry.name.startswith("create-"):
                fd = try_flock(entry / ".lock")
                if fd is None:
                    continue  # its creator is still writing
                shutil.rmtree(entry, ignore_errors=True)
                os.close(fd)
                report.removed.append(entry)
            elif entry.name.startswith("deleted-"):
                shutil.rmtree(entry, ignore_errors=True)
                report.removed.append(entry)
        for map_dir in sorted(p for p in self._maps.iterdir() if p.is_dir() and MAP_NAME_PATTERN.match(p.name)):
            for version, vdir in sorted(self._version_dirs(map_dir.name)):
                fd = try_flock(vdir / ".lock")
                if fd is None:
                    continue  # being trained right now
                try:
                    try:
                        info: VersionInfo | None = self._read_info(vdir)
                    except StoreError:
                        info = None  # reported as failed by versions(); left for an operator to look at
                    # artifacts/ counts only once the manifest says ready (a trainer that died
                    # between publishing it and writing the manifest leaves it behind)
                    keep = info is None or info.status == "ready"
                    report.removed.extend(self._clear_artifacts(vdir, keep_published=keep))
                    if info is not None and info.status == "training":
                        self._write_info(replace(
                            info, status="failed", techniques={}, ready_at=None,
                            error="training interrupted: the training process died",
                        ))
                        report.failed.append((map_dir.name, version))
                finally:
                    os.close(fd)
            with self._map_lock(map_dir.name):
                remove_empty_dir(map_dir)
        return report

    # -- internals -----------------------------------------------------------------------------
    def _write_info(self, info: VersionInfo) -> None:
        atomic_write(info.path / "manifest.json", manifest_bytes(info))

    def _clear_artifacts(self, vdir: Path, keep_published: bool = False) -> list[Path]:
        """Remove artifact staging folders and manifest temporaries (and, unless
        ``keep_published``, ``artifacts/`` itself); the caller holds the version lock."""
        removed = []
        for entry in vdir.iterdir():
            stray = entry.name.startswith("artifacts.tmp-") or (
                entry.name.startswith(".manifest.json.") and entry.name.endswith(".tmp")
            )
            if stray or (entry.name == "artifacts" and not keep_published):
                if entry.name == "artifacts":  # vanish atomically, then delete
                    moved = vdir / f"artifacts.tmp-stale-{secrets.token_hex(4)}"
                    os.rename(entry, moved)
                    entry = moved
                if entry.is_dir():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink(missing_ok=True)
                removed.append(entry)
        return removed

    @contextmanager
    def _map_lock(self, map_name: str) -> Iterator[None]:
        """Exclusive flock serialising version allocation and deletion within one map."""
        fd = os.open(self._locks / f"{map_name}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing releases the flock

    def _next_version(self, map_name: str) -> int:
        """max(existing, last issued) + 1; call under the map lock."""
        last = 0
        try:
            last = int((self._locks / f"{map_name}.last").read_text().strip() or 0)
        except (FileNotFoundError, ValueError):
            pass
        existing = max((v for v, _ in self._version_dirs(map_name)), default=0)
        return max(last, existing) + 1

    def _record_last_version(self, map_name: str, version: int) -> None:
        atomic_write(self._locks / f"{map_name}.last", f"{version}\n".encode())
