"""Poses of places and frames: where each image was taken, interpolated in time, measured along the path.

The thesis matches images to places (ch. 1, ch. 2.1.6: a place is an index into the map); a robot
also needs to know *where* that place is. A :class:`Poses` holds one pose per place (or per query
frame), in one of two kinds:

* ``"xyz"``: a position (x, y, z) in metres in a named frame (``frame_id``, e.g. ``map`` or ``odom``,
  as in ROS's ``geometry_msgs/Pose``), optionally with an orientation as a unit quaternion
  (x, y, z, w);
* ``"geo"``: a geographic position (latitude and longitude in degrees, WGS 84, altitude in metres),
  as in ``sensor_msgs/NavSatFix``; its frame is :data:`GEO_FRAME`. It carries no orientation.

Conventions stated once: arrays are float64; ``position`` is (N, 3) (x, y, z or latitude, longitude,
altitude); ``orientation`` is (N, 4) (x, y, z, w) or None for the whole set (never for some rows
only). Distances between xyz poses are Euclidean in 3D; between geo poses the haversine
great-circle distance on the mean Earth sphere (:data:`EARTH_RADIUS_M`), altitude ignored.

:func:`interpolate` gives the poses at other time stamps (each image's, from a pose topic's): linear
in position, spherical-linear (slerp) in orientation; :func:`path_length` the distance travelled
along a set of poses; :func:`read_poses_csv` one pose per image from a CSV file beside an image
folder.
"""
from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

PoseKind = Literal["xyz", "geo"]
KINDS: tuple[str, ...] = ("xyz", "geo")
GEO_FRAME = "wgs84"
EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius (IUGG)
MAX_FRAME_ID = 128
FloatArray = NDArray[np.float64]


class PosesError(ValueError):
    """Poses that cannot be used (malformed, mixed kinds, unreadable CSV, ...); the message says why."""


@dataclass(frozen=True, eq=False)
class Poses:
    """One pose per place or frame (see the module docstring for the two kinds and the conventions)."""

    kind: PoseKind
    position: FloatArray
    orientation: FloatArray | None = None
    frame_id: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise PosesError(f"pose kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        position = np.array(self.position, dtype=np.float64, copy=True).reshape(-1, 3) \
            if np.size(self.position) else np.zeros((0, 3))
        if not np.isfinite(position).all():
            row = int(np.flatnonzero(~np.isfinite(position).all(axis=1))[0])
            raise PosesError(f"pose {row}: position is not finite ({position[row].tolist()})")
        frame_id = str(self.frame_id or "")
        if len(frame_id) > MAX_FRAME_ID or any(ord(c) < 32 for c in frame_id):
            raise PosesError(f"frame id: at most {MAX_FRAME_ID} printable characters, got {frame_id[:40]!r}")
        orientation = None
        if self.kind == "geo":
            frame_id = GEO_FRAME
            if self.orientation is not None:
                raise PosesError("geographic poses (latitude, longitude) carry no orientation")
            bad = (np.abs(position[:, 0]) > 90) | (np.abs(position[:, 1]) > 180)
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                raise PosesError(f"pose {row}: latitude {position[row, 0]} / longitude {position[row, 1]} "
                                 "out of range (-90..90, -180..180)")
        elif self.orientation is not None:
            orientation = np.array(self.orientation, dtype=np.float64, copy=True).reshape(-1, 4)
            if len(orientation) != len(position):
                raise PosesError(f"{len(orientation)} orientations for {len(position)} positions")
            norm = np.linalg.norm(orientation, axis=1)
            if not (np.isfinite(norm).all() and (norm > 1e-9).all()):
                row = int(np.flatnonzero(~(np.isfinite(norm) & (norm > 1e-9)))[0])
                raise PosesError(f"pose {row}: orientation {orientation[row].tolist()} is not a quaternion")
            orientation = orientation / norm[:, None]
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "orientation", orientation)
        object.__setattr__(self, "frame_id", frame_id)

    def __len__(self) -> int:
        return len(self.position)

    @property
    def has_orientation(self) -> bool:
        return self.orientation is not None

    def take(self, indices: ArrayLike | slice) -> Poses:
        """The poses at ``indices`` (an integer index array, a boolean mask or a slice), same kind and frame."""
        idx = indices if isinstance(indices, slice) else np.asarray(indices)
        return Poses(self.kind, self.position[idx],
                     None if self.orientation is None else self.orientation[idx], self.frame_id)

    def concat(self, other: Poses) -> Poses:
        """These poses followed by ``other``'s; both must be of one kind and frame, with or without
        orientations alike."""
        check_comparable(self, other, "the base's places", "the new places")
        if self.has_orientation != other.has_orientation:
            raise PosesError("one set of poses has orientations and the other has none")
        orientation = None if self.orientation is None or other.orientation is None else \
            np.concatenate([self.orientation, other.orientation])
        return Poses(self.kind, np.concatenate([self.position, other.position]), orientation, self.frame_id)

    def pose(self, i: int) -> dict[str, Any]:
        """Pose ``i`` as a plain dict: ``{"frame_id", "position": {"x", "y", "z"}[, "orientation":
        {"x", "y", "z", "w"}]}`` or ``{"frame_id": "wgs84", "latitude", "longitude", "altitude"}``."""
        p = self.position[i]
        if self.kind == "geo":
            return {"frame_id": self.frame_id, "latitude": float(p[0]), "longitude": float(p[1]),
                    "altitude": float(p[2])}
        out: dict[str, Any] = {"frame_id": self.frame_id,
                               "position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}}
        if self.orientation is not None:
            q = self.orientation[i]
            out["orientation"] = {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}
        return out

    def describe(self) -> dict[str, Any]:
        """What the poses are, without the values: ``{"kind", "frame_id", "orientation", "n"}``."""
        return {"kind": self.kind, "frame_id": self.frame_id, "orientation": self.has_orientation, "n": len(self)}

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (:meth:`from_json` reads it back exactly: floats round-trip through repr)."""
        return {"kind": self.kind, "frame_id": self.frame_id, "position": self.position.tolist(),
                "orientation": None if self.orientation is None else self.orientation.tolist()}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Poses:
        if not isinstance(data, Mapping) or "kind" not in data or "position" not in data:
            raise PosesError("poses must be an object with 'kind' and 'position'")
        try:
            return cls(str(data["kind"]), np.asarray(data["position"], dtype=np.float64),  # type: ignore[arg-type]
                       None if data.get("orientation") is None else np.asarray(data["orientation"], dtype=np.float64),
                       str(data.get("frame_id") or ""))
        except (TypeError, ValueError) as err:
            if isinstance(err, PosesError):
                raise
            raise PosesError(f"malformed poses ({err})") from err


def check_comparable(a: Poses, b: Poses, what_a: str = "the reference poses", what_b: str = "the query poses") -> None:
    """Raise :class:`PosesError` unless ``a`` and ``b`` are of one kind and one frame (an empty frame id
    matches any)."""
    if a.kind != b.kind:
        raise PosesError(f"{what_a} are {a.kind} and {what_b} {b.kind}: they cannot be compared")
    if a.frame_id and b.frame_id and a.frame_id != b.frame_id:
        raise PosesError(f"{what_a} are in frame '{a.frame_id}' and {what_b} in '{b.frame_id}': "
                         "they cannot be compared")


# ----------------------------------------------------------------------------- distances

def haversine_m(lat1: ArrayLike, lon1: ArrayLike, lat2: ArrayLike, lon2: ArrayLike) -> FloatArray:
    """Great-circle distance in metres between points given in degrees (broadcasting)."""
    p1, p2 = np.radians(np.asarray(lat1, dtype=np.float64)), np.radians(np.asarray(lat2, dtype=np.float64))
    dp = p2 - p1
    dl = np.radians(np.asarray(lon2, dtype=np.float64) - np.asarray(lon1, dtype=np.float64))
    h = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(h, 0.0, 1.0)))


def distances(a: Poses, b: Poses) -> FloatArray:
    """Element-wise distance in metres between ``a[i]`` and ``b[i]`` (equal lengths, one kind)."""
    check_comparable(a, b)
    if len(a) != len(b):
        raise PosesError(f"{len(a)} poses against {len(b)}: distances are element-wise")
    if a.kind == "geo":
        return haversine_m(a.position[:, 0], a.position[:, 1], b.position[:, 0], b.position[:, 1])
    return np.linalg.norm(a.position - b.position, axis=1)


def path_length(poses: Poses) -> FloatArray:
    """(N,) distance travelled from the first pose to each pose, in metres, along the straight
    segments between consecutive poses."""
    if len(poses) < 2:
        return np.zeros(len(poses))
    steps = distances(poses.take(slice(0, -1)), poses.take(slice(1, None)))
    return np.concatenate([[0.0], np.cumsum(steps)])


def unit_sphere(poses: Poses) -> FloatArray:
    """(N, 3) geo poses as points on a sphere of radius :data:`EARTH_RADIUS_M` (metres), so that
    Euclidean (chord) distance orders points as the great-circle distance does."""
    lat, lon = np.radians(poses.position[:, 0]), np.radians(poses.position[:, 1])
    return EARTH_RADIUS_M * np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=1)


# ----------------------------------------------------------------------------- interpolation

def interpolate(times: ArrayLike, poses: Poses, at: ArrayLike,
                max_gap: float | None = None) -> tuple[Poses, NDArray[np.bool_]]:
    """The poses at the time stamps ``at``, from poses sampled at ``times`` (seconds, strictly
    increasing): linear in position, slerp in orientation.

    Returns the interpolated poses of the stamps that can be served and the mask of those stamps
    in ``at``: a stamp before the first or after the last sample, or between two samples more than
    ``max_gap`` seconds apart, has no pose. A stamp equal to a sample takes that sample.
    """
    t = np.asarray(times, dtype=np.float64)
    q = np.asarray(at, dtype=np.float64)
    if t.ndim != 1 or len(t) != len(poses):
        raise PosesError(f"{len(t)} time stamps for {len(poses)} poses")
    if len(t) == 0:
        return poses.take(np.zeros(0, dtype=np.int64)), np.zeros(len(q), dtype=bool)
    if len(t) > 1 and not (np.diff(t) > 0).all():
        raise PosesError("pose time stamps must be strictly increasing")
    hi = np.clip(np.searchsorted(t, q, side="left"), 0, len(t) - 1)
    lo = np.where(t[hi] == q, hi, np.maximum(hi - 1, 0))
    inside = (q >= t[0]) & (q <= t[-1])
    if max_gap is not None:
        inside &= (t[hi] - t[lo]) <= max_gap
    lo, hi, q = lo[inside], hi[inside], q[inside]
    span = t[hi] - t[lo]
    w = np.divide(q - t[lo], span, out=np.zeros_like(q), where=span > 0)
    position = poses.position[lo] + w[:, None] * (poses.position[hi] - poses.position[lo])
    orientation = None
    if poses.orientation is not None:
        orientation = slerp(poses.orientation[lo], poses.orientation[hi], w)
    return Poses(poses.kind, position, orientation, poses.frame_id), inside


def slerp(q0: FloatArray, q1: FloatArray, w: FloatArray) -> FloatArray:
    """Row-wise spherical linear interpolation of unit quaternions (x, y, z, w) by weights ``w``,
    along the shorter arc."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-6  # (almost) the same rotation: linear, then normalised
    s0 = np.where(near, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(near, 1.0, sin))
    s1 = np.where(near, w, np.sin(w * theta) / np.where(near, 1.0, sin))
    out = s0[:, None] * q0 + s1[:, None] * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def yaw_quaternion(yaw: ArrayLike) -> FloatArray:
    """(N, 4) quaternions (x, y, z, w) of rotations by ``yaw`` radians about the z axis."""
    half = np.asarray(yaw, dtype=np.float64) / 2
    return np.stack([np.zeros_like(half), np.zeros_like(half), np.sin(half), np.cos(half)], axis=1)


# ----------------------------------------------------------------------------- CSV

#: Column names a poses CSV may use (case-insensitive), besides ``image``.
CSV_XYZ = ("x", "y", "z")
CSV_QUATERNION = ("qx", "qy", "qz", "qw")
CSV_GEO = {"latitude": ("latitude", "lat"), "longitude": ("longitude", "lon", "lng"),
           "altitude": ("altitude", "alt")}
MAX_CSV_BYTES = 64 << 20


def read_poses_csv(path: str | PathLike[str] | None, image_names: Sequence[str], text: str | None = None) -> Poses:
    """One pose per image from a CSV file with a header row (or its ``text``).

    Columns: ``x, y[, z]`` (metres; z defaults to 0) with optional ``qx, qy, qz, qw`` or ``yaw``
    (radians about z), or ``latitude, longitude[, altitude]`` (also ``lat``, ``lon``); optional
    ``frame_id`` (one value for every row) and ``image``. With an ``image`` column each image of
    ``image_names`` must have exactly one row, matched by file name (the rows may come in any
    order); without it the rows are the images in order and their count must equal the images'.
    """
    source = str(path) if path is not None else "poses CSV"
    if text is None:
        assert path is not None
        try:
            if Path(path).stat().st_size > MAX_CSV_BYTES:
                raise PosesError(f"{source}: larger than {MAX_CSV_BYTES} bytes")
            text = Path(path).read_text(encoding="utf-8-sig")
        except (OSError, UnicodeDecodeError) as err:
            raise PosesError(f"{source}: cannot read ({getattr(err, 'strerror', None) or err})") from err
    try:
        rows = list(csv.reader(io.StringIO(text)))
    except csv.Error as err:
        raise PosesError(f"{source}: not a CSV file ({err})") from err
    rows = [r for r in rows if any(cell.strip() for cell in r)]
    if not rows:
        raise PosesError(f"{source}: empty (expected a header row, then one row per image)")
    header = [h.strip().lower() for h in rows[0]]
    col = {name: i for i, name in enumerate(header)}
    body = rows[1:]
    geo = {key: next((col[a] for a in aliases if a in col), None) for key, aliases in CSV_GEO.items()}
    if geo["latitude"] is not None or geo["longitude"] is not None:
        kind: PoseKind = "geo"
        if geo["latitude"] is None or geo["longitude"] is None:
            raise PosesError(f"{source}: geographic poses need both a latitude and a longitude column")
        wanted = [geo["latitude"], geo["longitude"], geo["altitude"]]
    elif "x" in col and "y" in col:
        kind = "xyz"
        wanted = [col["x"], col["y"], col.get("z")]
    else:
        raise PosesError(f"{source}: the header must name x, y[, z] or latitude, longitude[, altitude] columns "
                         f"(it has: {', '.join(header)})")
    quaternion = [col.get(c) for c in CSV_QUATERNION]
    if any(c is not None for c in quaternion) and not all(c is not None for c in quaternion):
        raise PosesError(f"{source}: an orientation needs all four columns qx, qy, qz, qw")
    use_q = kind == "xyz" and all(c is not None for c in quaternion)
    use_yaw = kind == "xyz" and not use_q and "yaw" in col
    if kind == "geo" and (any(c is not None for c in quaternion) or "yaw" in col):
        raise PosesError(f"{source}: geographic poses carry no orientation (drop qx..qw / yaw)")

    def number(r: list[str], line: int, index: int | None, name: str, default: float | None = None) -> float:
        cell = r[index].strip() if index is not None and index < len(r) else ""
        if not cell:
            if default is None:
                raise PosesError(f"{source}, line {line}: no value for {name}")
            return default
        try:
            value = float(cell)
        except ValueError:
            raise PosesError(f"{source}, line {line}: {name} {cell[:40]!r} is not a number") from None
        if not math.isfinite(value):
            raise PosesError(f"{source}, line {line}: {name} is not finite")
        return value

    names = ("latitude", "longitude", "altitude") if kind == "geo" else CSV_XYZ
    position, orientation, frames, keys = [], [], set(), []
    for n, r in enumerate(body, start=2):
        position.append([number(r, n, wanted[k], names[k], 0.0 if k == 2 else None) for k in range(3)])
        if use_q:
            orientation.append([number(r, n, c, CSV_QUATERNION[k]) for k, c in enumerate(quaternion)])
        elif use_yaw:
            orientation.append(yaw_quaternion([number(r, n, col["yaw"], "yaw")])[0].tolist())
        if "frame_id" in col:
            frames.add(r[col["frame_id"]].strip() if col["frame_id"] < len(r) else "")
        if "image" in col:
            keys.append(r[col["image"]].strip() if col["image"] < len(r) else "")
    if len(frames) > 1:
        raise PosesError(f"{source}: every row must be in one frame, found {', '.join(sorted(frames))}")
    order = _row_order(source, keys, image_names) if "image" in col else None
    if order is None and len(body) != len(image_names):
        raise PosesError(f"{source}: {len(body)} pose rows for {len(image_names)} images: give one row per image "
                         "(or an 'image' column naming each row's file)")
    try:
        poses = Poses(kind, np.asarray(position), np.asarray(orientation) if orientation else None,
                      frames.pop() if frames else "")
    except PosesError as err:
        raise PosesError(f"{source}: {err}") from None
    return poses if order is None else poses.take(order)


def _row_order(source: str, keys: list[str], image_names: Sequence[str]) -> np.ndarray:
    """Row index of each image, by the ``image`` column (matched on the file name)."""
    rows: dict[str, int] = {}
    for i, key in enumerate(keys):
        name = Path(key).name
        if not name:
            raise PosesError(f"{source}, line {i + 2}: the image column is empty")
        if name in rows:
            raise PosesError(f"{source}: image {name!r} has two rows (lines {rows[name] + 2} and {i + 2})")
        rows[name] = i
    missing = [n for n in image_names if Path(n).name not in rows]
    if missing:
        raise PosesError(f"{source}: no pose row for {len(missing)} image(s), e.g. {missing[0]!r}")
    extra = len(rows) - len(image_names)
    if extra > 0:
        raise PosesError(f"{source}: {extra} row(s) name no image of the folder")
    return np.asarray([rows[Path(n).name] for n in image_names], dtype=np.int64)
