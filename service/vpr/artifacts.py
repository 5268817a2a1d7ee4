"""Model files of fitted techniques: safetensors arrays plus a JSON manifest. Never pickle. The
DrosoNet family stores its 8-bit weights as the thesis quantises them (ch. 3.1.1).

A model saved at ``path`` (a name without extension) is two files:

- ``path.safetensors``: the technique's arrays (``Technique.arrays()``);
- ``path.json``: the manifest ``{"format": "vprloc-technique", "format_version", "technique",
  "technique_version", "params", "n_places", "arrays": {name: {"dtype", "shape"}},
  "sha256", "bytes"}`` where ``sha256``/``bytes`` describe the safetensors file.

Both are written to temporary names and renamed into place (the manifest last), so a crash never
leaves a manifest pointing at a half-written file. Loading checks, in order: the manifest parses and
is ours, the technique is the one expected, N is the one expected, the tensor file has the recorded
size and checksum, every array has the recorded dtype and shape. Each failure raises
:class:`ModelFileError` with a message that says which.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from .techniques.base import Technique

MANIFEST_FORMAT = "vprloc-technique"
MANIFEST_VERSION = 1


class ModelFileError(ValueError):
    """A model file that cannot be loaded: corrupt, truncated, or for another technique or map."""


def _paths(path: str | os.PathLike) -> tuple[Path, Path]:
    p = Path(path)
    if p.suffix in (".json", ".safetensors"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def _atomic_write(target: Path, data: bytes) -> None:
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, target)


def save_technique(technique: Technique, path: str | os.PathLike) -> dict[str, Any]:
    """Write a fitted technique to ``path.safetensors`` + ``path.json``; returns the manifest."""
    tensors_path, manifest_path = _paths(path)
    tensors_path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.ascontiguousarray(v) for k, v in technique.arrays().items()}
    blob = st_save(arrays)
    manifest = {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "technique": technique.name,
        "technique_version": technique.format_version,
        "params": technique.params(),
        "n_places": technique.n_places,
        "arrays": {k: {"dtype": str(v.dtype), "shape": list(v.shape)} for k, v in arrays.items()},
        "sha256": hashlib.sha256(blob).hexdigest(),
        "bytes": len(blob),
    }
    _atomic_write(tensors_path, blob)
    _atomic_write(manifest_path, json.dumps(manifest, indent=2, sort_keys=True).encode())
    return manifest


def read_manifest(path: str | os.PathLike) -> dict[str, Any]:
    """Parse and sanity-check a model manifest."""
    _, manifest_path = _paths(path)
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError as exc:
        raise ModelFileError(f"{manifest_path}: no such model manifest") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{manifest_path}: manifest is not valid JSON ({exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise ModelFileError(f"{manifest_path}: not a vprloc technique manifest")
    if manifest.get("format_version") != MANIFEST_VERSION:
        raise ModelFileError(
            f"{manifest_path}: manifest format version {manifest.get('format_version')} is not supported "
            f"(this build reads {MANIFEST_VERSION})"
        )
    for key in ("technique", "params", "n_places", "arrays", "sha256", "bytes"):
        if key not in manifest:
            raise ModelFileError(f"{manifest_path}: manifest lacks '{key}'")
    return manifest


def load_technique(
    path: str | os.PathLike,
    expect_technique: str | None = None,
    expect_n_places: int | None = None,
) -> Technique:
    """Load a model written by :func:`save_technique`, verifying everything the manifest records."""
    from .techniques import technique_class  # late: the registry imports every technique module

    tensors_path, manifest_path = _paths(path)
    manifest = read_manifest(path)
    name = manifest["technique"]
    if expect_technique is not None and name != expect_technique:
        raise ModelFileError(f"{manifest_path}: is a '{name}' model, expected '{expect_technique}'")
    n_places = manifest["n_places"]
    if not isinstance(n_places, int) or n_places < 1:
        raise ModelFileError(f"{manifest_path}: invalid n_places {n_places!r}")
    if expect_n_places is not None and n_places != expect_n_places:
        raise ModelFileError(f"{manifest_path}: model is for N={n_places} places, expected N={expect_n_places}")
    try:
        cls = technique_class(name)
    except KeyError as exc:
        raise ModelFileError(f"{manifest_path}: unknown technique '{name}'") from exc
    if manifest.get("technique_version") != cls.format_version:
        raise ModelFileError(
            f"{manifest_path}: '{name}' model version {manifest.get('technique_version')} "
            f"is not supported (this build reads {cls.format_version})"
        )
    try:
        blob = tensors_path.read_bytes()
    except FileNotFoundError as exc:
        raise ModelFileError(f"{tensors_path}: model tensor file is missing") from exc
    if len(blob) != manifest["bytes"]:
        raise ModelFileError(
            f"{tensors_path}: {len(blob)} bytes, the manifest records {manifest['bytes']} (truncated or replaced)"
        )
    if hashlib.sha256(blob).hexdigest() != manifest["sha256"]:
        raise ModelFileError(f"{tensors_path}: checksum mismatch (the file is corrupt)")
    try:
        arrays = st_load(blob)
    except Exception as exc:  # safetensors raises its own error types
        raise ModelFileError(f"{tensors_path}: not a readable safetensors file ({exc})") from exc
    for key, meta in manifest["arrays"].items():
        arr = arrays.get(key)
        if arr is None or str(arr.dtype) != meta["dtype"] or list(arr.shape) != meta["shape"]:
            raise ModelFileError(f"{tensors_path}: array '{key}' does not match the manifest")
    try:
        return cls.from_state(manifest["params"], arrays, n_places)
    except (TypeError, ValueError) as exc:
        raise ModelFileError(f"{manifest_path}: cannot rebuild '{name}': {exc}") from exc
