"""The models store's reading side: listing maps and versions, and a version's manifest, references,
place names and poses, and model files (:class:`StoreReader`, the base of
:class:`~service.store.models_store.ModelsStore`).

Readers take no lock: every file they read is either immutable or replaced atomically (see
:mod:`service.store.models_store` for the layout and the writers' guarantees). Error messages cut
the store's own location from the paths they name: they reach clients.
"""
from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ..vpr.artifacts import ModelFileError, load_technique, read_manifest
from ..vpr.images import EncodedImages, ImageInput, decode_image
from ..vpr.poses import Poses
from ..vpr.techniques import Technique
from . import place_poses
from .checks import MAP_NAME_PATTERN, check_map_name
from .errors import MapNotFound, StoreError, VersionNotFound, VersionNotReady
from .files import digest_of_digests, sha256_file
from .manifest import VersionInfo


class StoreReader:
    """Reads the versioned maps under ``root`` (creating its folders when missing)."""

    def __init__(self, root: str | os.PathLike[str] = "./models_store") -> None:
        self.root = Path(root)
        self._maps = self.root / "maps"
        self._locks = self.root / "locks"
        self._tmp = self.root / "tmp"
        for folder in (self._maps, self._locks, self._tmp):
            folder.mkdir(parents=True, exist_ok=True)

    # -- reading -------------------------------------------------------------------------------
    def list_maps(self) -> list[str]:
        """Names of the maps that have at least one version, sorted."""
        return sorted(
            p.name for p in self._maps.iterdir()
            if p.is_dir() and MAP_NAME_PATTERN.match(p.name) and any(self._version_dirs(p.name))
        )

    def versions(self, map_name: str) -> list[VersionInfo]:
        """Every version of the map, oldest first. A version whose manifest cannot be read is
        reported as ``failed`` with the reason, so one damaged version does not hide the others."""
        dirs = sorted(self._version_dirs(map_name))
        if not dirs:
            raise MapNotFound(f"no map named '{map_name}'")
        out = []
        for version, vdir in dirs:
            try:
                out.append(self._read_info(vdir))
            except StoreError as err:
                out.append(VersionInfo(
                    map=map_name, version=version, status="failed", n_places=0, techniques={},
                    references_sha256="", created_at="", ready_at=None, error=str(err), path=vdir,
                ))
        return out

    def version_info(self, map_name: str, version: int | None = None) -> VersionInfo:
        """The given version (any status), or with ``version=None`` the latest ready one."""
        if version is not None:
            return self._read_info(self._version_dir(map_name, version))
        infos = self.versions(map_name)
        ready = [v for v in infos if v.ready]
        if not ready:
            latest = infos[-1]
            raise VersionNotReady(
                f"map '{map_name}' has no ready version (latest: v{latest.version}, {latest.status})"
            )
        return ready[-1]

    def reference_paths(self, map_name: str, version: int) -> list[Path]:
        """The stored reference image files of a version, in route order."""
        refs = self._version_dir(map_name, version) / "references"
        return sorted((p for p in refs.iterdir() if p.is_file()), key=lambda p: p.name)

    def load_references(self, map_name: str, version: int, need: ImageInput | None = None,
                        start: int = 0) -> list[np.ndarray]:
        """The decoded reference images of a version, in route order, from place ``start``: as stored
        (grayscale or BGR uint8) or, with a technique's ``need`` (its ``input_spec()``), as that
        technique reads them in serving (:func:`service.vpr.images.decode_image`)."""
        return [decode_image(p.read_bytes(), what=self._shown(p), need=need)
                for p in self.reference_paths(map_name, version)[start:]]

    def encoded_references(self, map_name: str, version: int) -> EncodedImages:
        """The reference files of a version, kept encoded, each technique decoding them with its own
        need (:class:`service.vpr.images.EncodedImages`), as training and serving do."""
        return EncodedImages([(self._shown(p), p.read_bytes()) for p in self.reference_paths(map_name, version)])

    def place_names(self, map_name: str, version: int) -> list[str]:
        """One name per place, in route order."""
        path = self._version_dir(map_name, version) / "places.json"
        try:
            names = json.loads(path.read_text())["names"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise StoreError(self._shown(f"{path}: unreadable place names ({err})")) from err
        return [str(n) for n in names]

    def place_poses(self, map_name: str, version: int) -> Poses | None:
        """One pose per place, in route order, or None for a version whose places have no poses.
        The file must match the checksum the manifest records (:class:`StoreError` otherwise)."""
        info = self.version_info(map_name, version)
        if info.poses is None:
            return None
        return place_poses.read(info.path, info.poses, info.n_places, self._shown)

    def artifact_path(self, map_name: str, version: int, technique: str) -> Path:
        """Where a technique's model file lives (``<path>.safetensors`` + ``<path>.json``)."""
        return self._version_dir(map_name, version) / "artifacts" / technique

    def load_artifact(self, map_name: str, version: int, technique: str) -> Technique:
        """Load one trained technique of a ready version.

        The model file's own manifest must record the checksum the version manifest records (a
        file swapped for another, even a valid one, is refused); then
        :func:`~service.vpr.artifacts.load_technique` checks the bytes against it, the technique
        name and N. Raises :class:`VersionNotReady`, :class:`StoreError` for a technique the
        version lacks, or :class:`~service.vpr.artifacts.ModelFileError`.
        """
        info = self.version_info(map_name, version)
        if not info.ready:
            raise VersionNotReady(f"map '{map_name}' v{version} is {info.status}, not ready")
        record = info.techniques.get(technique)
        if record is None:
            raise StoreError(
                f"map '{map_name}' v{version} has no '{technique}' model "
                f"(it has: {', '.join(info.techniques) or 'none'})"
            )
        path = self.artifact_path(map_name, version, technique)
        file_manifest = read_manifest(path)
        if file_manifest["sha256"] != record.sha256 or file_manifest["bytes"] != record.bytes:
            raise ModelFileError(self._shown(
                f"{path}.safetensors: does not match the checksum recorded in {info.path / 'manifest.json'}"
            ))
        try:
            return load_technique(path, expect_technique=technique, expect_n_places=info.n_places)
        except ModelFileError as err:
            raise ModelFileError(self._shown(err)) from err

    def verify(self, map_name: str, version: int) -> list[str]:
        """Check a version's files against its manifest; returns the problems found (empty = intact).

        Checks the reference files (count and ``references_sha256``), the place names (count), and
        for every technique the manifest records: its model file's size and SHA-256, and that the
        model file's own manifest is present and records the same checksum.
        """
        info = self.version_info(map_name, version)
        problems: list[str] = []
        paths = self.reference_paths(map_name, version)
        if len(paths) != info.n_places:
            problems.append(f"{len(paths)} reference files, the manifest records {info.n_places}")
        if digest_of_digests([sha256_file(p) for p in paths]) != info.references_sha256:
            problems.append("the reference images do not match references_sha256")
        try:
            if len(self.place_names(map_name, version)) != info.n_places:
                problems.append(f"places.json does not hold {info.n_places} names")
        except StoreError as err:
            problems.append(str(err))
        try:
            self.place_poses(map_name, version)
        except StoreError as err:
            problems.append(str(err))
        for name, record in info.techniques.items():
            path = self.artifact_path(map_name, version, name)
            tensors = path.with_name(name + ".safetensors")
            if not tensors.is_file():
                problems.append(f"{name}: model file {tensors.name} is missing")
                continue
            if tensors.stat().st_size != record.bytes:
                problems.append(f"{name}: {tensors.stat().st_size} bytes, the manifest records {record.bytes}")
            elif sha256_file(tensors) != record.sha256:
                problems.append(f"{name}: checksum mismatch (the model file is corrupt)")
            try:
                if read_manifest(path)["sha256"] != record.sha256:
                    problems.append(f"{name}: {name}.json records another checksum than the version manifest")
            except ModelFileError as err:
                problems.append(self._shown(f"{name}: {err}"))
        if info.ready and not info.techniques:
            problems.append("ready but no technique recorded")
        return problems

    # -- internals -----------------------------------------------------------------------------
    def _version_dirs(self, map_name: str) -> Iterator[tuple[int, Path]]:
        """(version, folder) of every version of a map, in no particular order."""
        check_map_name(map_name, MapNotFound)
        map_dir = self._maps / map_name
        if not map_dir.is_dir():
            return
        for entry in map_dir.iterdir():
            m = re.fullmatch(r"v([1-9][0-9]*)", entry.name)
            if m and entry.is_dir():
                yield int(m.group(1)), entry

    def _version_dir(self, map_name: str, version: int) -> Path:
        """The folder of an existing version; MapNotFound / VersionNotFound otherwise."""
        check_map_name(map_name, MapNotFound)
        if not (self._maps / map_name).is_dir():
            raise MapNotFound(f"no map named '{map_name}'")
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise VersionNotFound(f"map '{map_name}' has no version {version!r} (versions are numbered from 1)")
        vdir = self._maps / map_name / f"v{version}"
        if not vdir.is_dir():
            raise VersionNotFound(f"map '{map_name}' has no version {version}")
        return vdir

    def _read_info(self, vdir: Path) -> VersionInfo:
        path = vdir / "manifest.json"
        try:
            return VersionInfo.from_manifest(json.loads(path.read_text()), vdir)
        except FileNotFoundError as err:
            if not vdir.is_dir():
                raise VersionNotFound(self._shown(f"{vdir}: no such version (deleted?)")) from err
            raise StoreError(self._shown(f"{path}: manifest is missing")) from err
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise StoreError(self._shown(f"{path}: unreadable manifest ({err})")) from err

    def _shown(self, text: object) -> str:
        """``text`` with the store's own location cut from the paths in it (``maps/m/v1/manifest.json``):
        error messages reach clients, and the server's folders are none of their business."""
        text = str(text)
        for prefix in sorted({f"{self.root.resolve()}{os.sep}", f"{self.root}{os.sep}"}, key=len, reverse=True):
            text = text.replace(prefix, "")
        return text
