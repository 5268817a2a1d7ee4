"""The poses of a version's places (``poses.json``), how they are checked, written and read back.

A version may carry one pose per place (:class:`service.vpr.poses.Poses`: a position and
orientation in a frame, or latitude/longitude). They are stored in ``poses.json`` beside
``places.json``; the manifest records their kind, frame, whether they have orientations and the
file's SHA-256 (``VersionInfo.poses``), so a swapped or damaged file is refused when read. A
version made without poses (or before places had poses) has neither the file nor the record.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from ..vpr.poses import Poses, PosesError
from .errors import InvalidUpload, StoreError

POSES_FILE = "poses.json"


def checked(poses: object, n_places: int, what: str = "poses") -> Poses | None:
    """``poses`` if it is None or a :class:`Poses` of one pose per place; :class:`InvalidUpload` otherwise."""
    if poses is None:
        return None
    if not isinstance(poses, Poses):
        raise InvalidUpload(f"{what} must be a Poses, got {type(poses).__name__}")
    if len(poses) != n_places:
        raise InvalidUpload(f"{len(poses)} {what} for {n_places} images: give exactly one pose per image")
    return poses


def extended(base: Poses | None, new: Poses | None, base_version: int, n_new: int) -> Poses | None:
    """The poses of a version that extends ``base_version``: the base's then the new places' (both
    or neither: a map's places all have poses or none has)."""
    if base is None and new is None:
        return None
    if base is None:
        raise InvalidUpload(f"v{base_version}'s places have no poses: the new places cannot have any")
    if new is None:
        raise InvalidUpload(f"v{base_version}'s places have poses: give the new places' poses too")
    checked(new, n_new, "poses of the new places")
    try:
        return base.concat(new)
    except PosesError as err:
        raise InvalidUpload(f"the new places' poses do not fit v{base_version}'s: {err}") from None


def encode(poses: Poses) -> tuple[bytes, dict[str, Any]]:
    """The file's bytes and the manifest's record of them."""
    data = (json.dumps(poses.to_json(), separators=(",", ":")) + "\n").encode()
    record = {"kind": poses.kind, "frame_id": poses.frame_id, "orientation": poses.has_orientation,
              "sha256": hashlib.sha256(data).hexdigest()}
    return data, record


def read(vdir: Path, record: dict[str, Any] | Any, n_places: int, shown=str) -> Poses:
    """The poses in ``vdir/poses.json``, checked against the manifest's ``record`` and the place
    count; :class:`StoreError` (``shown`` cuts the store's location from the message) otherwise."""
    path = vdir / POSES_FILE
    try:
        data = path.read_bytes()
    except OSError as err:
        raise StoreError(shown(f"{path}: the manifest records poses but they cannot be read ({err.strerror})")) from err
    if hashlib.sha256(data).hexdigest() != record["sha256"]:
        raise StoreError(shown(f"{path}: does not match the checksum recorded in the manifest"))
    try:
        poses = Poses.from_json(json.loads(data))
    except (ValueError, PosesError) as err:
        raise StoreError(shown(f"{path}: unreadable poses ({err})")) from err
    if len(poses) != n_places:
        raise StoreError(shown(f"{path}: {len(poses)} poses for {n_places} places"))
    return poses
