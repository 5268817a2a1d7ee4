"""The command line's robot recordings: a reference or a query that is a recording instead of a folder.

``vprloc map create/extend``, ``vprloc localize`` and ``vprloc eval`` take, where they take a folder
of images, a recording (a ROS 1 ``.bag``, a ROS 2 bag folder or ``.db3`` file, an ``.mcap`` file) and
its camera topic (``--image-topic T``), optionally a pose topic (``--pose-topic P``) and a spacing
(``--every 0.5s`` / ``--every 2m``); see :mod:`service.recordings`. Beside a folder, ``--poses
poses.csv`` gives one pose per image (:func:`service.vpr.poses.read_poses_csv`). :func:`flags` adds
these flags to a verb.

What a recording is is decided by the path: a file (a ``.bag``, ``.mcap`` or ``.db3``; any other
file is refused by content, in one line) or a folder holding ``metadata.yaml``. Every image of a
recording goes through the limits frames have (``--max-frame-pixels``, ``--max-frame-bytes`` of the
settings). MCAP messages are read by ``rosbags``, which reads ROS 2 (CDR) messages only: an MCAP of
protobuf or JSON messages (Foxglove's own recordings) is refused naming its encoding.
"""
from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RECORDING_SUFFIXES = (".bag", ".mcap", ".db3")
#: The keys of the position error in an evaluation's results, as the table shows them.
POSITION_COLUMNS = (("median m", "position_error_median_m"), ("<=5m", "within_5m"), ("<=10m", "within_10m"),
                    ("<=25m", "within_25m"))


class UsageError(ValueError):
    """Flags that do not fit the inputs (a topic for a folder, a recording without one): exit 2."""


def flags(p, what: str, query: bool = False, poses_csv: bool = True) -> None:
    """The flags of a reference or query that is a robot recording (``what`` names it in the help)."""
    g = p.add_argument_group("recordings (a ROS 1 .bag, a ROS 2 bag folder or .db3, an .mcap with ROS 2 "
                             "CDR messages)")
    g.add_argument("--image-topic", metavar="T", help=f"the camera topic of {what} (sensor_msgs/Image or "
                                                      "CompressedImage)")
    g.add_argument("--pose-topic", metavar="P", help="its poses (nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                                                     "PoseWithCovarianceStamped, sensor_msgs/NavSatFix), "
                                                     "interpolated at each image's time stamp")
    g.add_argument("--every", metavar="SPACING", help="keep a frame every SPACING: 0.5s, 500ms (time) or 2m "
                                                      "(distance, needs --pose-topic); default every frame")
    if query:
        g.add_argument("--query-image-topic", metavar="T", help="the query's camera topic when it differs")
        g.add_argument("--query-pose-topic", metavar="P", help="the query's pose topic when it differs")
    if poses_csv:
        g.add_argument("--poses", metavar="CSV", help="beside a folder of images: one pose per image (columns x, "
                                                      "y[, z][, qx, qy, qz, qw | yaw][, frame_id][, image], or "
                                                      "latitude, longitude[, altitude])")
    if query and poses_csv:
        g.add_argument("--query-poses", metavar="CSV", help="beside the query folder: one pose per query image")


def is_recording(path: str | Path) -> bool:
    """Whether ``path`` is read as a recording: a file, or a folder with ``metadata.yaml`` (a ROS 2 bag)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.is_file() or p.suffix.lower() in RECORDING_SUFFIXES


def limits_of(settings):
    """The recordings' image limits: the frames' (``max_frame_pixels``, ``max_frame_bytes``)."""
    from ..recordings import Limits

    return Limits(max_pixels=settings.max_frame_pixels, max_bytes=settings.max_frame_bytes)


def image_topics_hint(path: Path) -> str:
    """`` (its image topics: /a, /b)`` for a recording that can be opened, else ``""``."""
    from ..recordings import IMAGE_TYPES, RecordingError, list_topics

    try:
        topics = [t.name for t in list_topics(path).values() if t.msgtype in IMAGE_TYPES]
    except RecordingError:
        return ""
    return f" (its image topics: {', '.join(topics)})" if topics else " (it has no image topic)"


def check_flags(path: str | Path, flag: str, image_topic: str | None, pose_topic: str | None = None,
                every: str | None = None, poses_csv: str | None = None) -> bool:
    """Whether ``path`` (given as ``flag``) is a recording, after checking the flags fit it."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{flag} {p}: no such file or folder")
    recording = is_recording(p)
    if recording:
        if not image_topic:
            raise UsageError(f"{flag} {p.name or p} is a recording: give its camera topic with --image-topic T"
                             f"{image_topics_hint(p)}")
        if poses_csv:
            raise UsageError(f"--poses applies to a folder of images; {p.name} is a recording: give --pose-topic P")
        return True
    used = [name for name, value in (("--image-topic", image_topic), ("--pose-topic", pose_topic),
                                     ("--every", every)) if value]
    if used:
        raise UsageError(f"{', '.join(used)} appl{'ies' if len(used) == 1 else 'y'} to a recording; "
                         f"{flag} {p} is a folder of images")
    return False


@dataclass
class Traversal:
    """A reference or query traversal as the verbs use it: images in route order, their place names,
    their poses (or None), and what was read (printed and kept in the results)."""

    images: list[tuple[str, bytes]]
    names: list[str] | None
    poses: Any  # service.vpr.poses.Poses | None
    source: dict[str, Any] = field(default_factory=dict)

    @property
    def description(self) -> str:
        """A map version's description of a recording (the API's words): ``route.bag (ROS 1 bag), /camera``."""
        s = self.source
        return f"{s['source']} ({s['format']}), {s['image_topic']}" if "format" in s else ""

    def describe(self) -> str:
        if "format" in self.source:
            s = self.source
            extra = f", every {s['every']}" if s.get("every") else ""
            dropped = f", {s['without_pose']} without a pose left out" if s.get("without_pose") else ""
            poses = f", poses from {s['pose_topic']}" if s.get("pose_topic") else ", no poses"
            return (f"{s['source']} ({s['format']}): {s['frames']} of {s['messages']} frames of "
                    f"{s['image_topic']}{extra}{dropped}{poses}")
        return f"{self.source.get('folder')}: {len(self.images)} images" + \
            (", poses from " + str(self.source["poses_csv"]) if self.source.get("poses_csv") else "")


def load(path: str | Path, flag: str, settings, image_topic: str | None = None, pose_topic: str | None = None,
         every: str | None = None, poses_csv: str | None = None, say=None) -> Traversal:
    """A folder of images (with ``poses_csv``) or a recording's topic as a :class:`Traversal`; every
    problem is one line (a :class:`~service.recordings.RecordingError`, a PosesError, a
    :class:`UsageError`, all ValueErrors) and nothing is kept of a bad input."""
    from ..recordings import read_recording

    p = Path(path)
    if check_flags(p, flag, image_topic, pose_topic, every, poses_csv):
        assert image_topic is not None

        def progress(done: int, total: int) -> None:
            if say is not None:
                say(f"reading {p.name}: {image_topic} message {done}/{total}", done / max(total, 1))

        rec = read_recording(p, image_topic, pose_topic, every, limits_of(settings), progress=progress)
        if say is not None:
            say.close()
        return Traversal(rec.images(), rec.qualified_names(), rec.poses, rec.summary())
    from ..vpr.datasets import list_images

    images = [(f.name, f.read_bytes()) for f in list_images(p)]
    poses = None
    if poses_csv:
        from ..vpr.poses import read_poses_csv

        poses = read_poses_csv(poses_csv, [name for name, _ in images])
    return Traversal(images, None, poses, {"folder": str(p), **({"poses_csv": str(poses_csv)} if poses_csv else {})})


def upload_parts(path: str | Path) -> list[tuple[str, bytes]]:
    """A recording as the files of an upload: the file itself, or a ROS 2 bag folder's files
    (``metadata.yaml`` and its storage files; sub-folders are not part of a bag)."""
    p = Path(path)
    if p.is_dir():
        return [(f"{p.resolve().name}/{f.name}", f.read_bytes()) for f in sorted(p.iterdir()) if f.is_file()]
    return [(p.name, p.read_bytes())]


def poses_csv_part(poses_csv: str | None) -> tuple[str, bytes] | None:
    if not poses_csv:
        return None
    p = Path(poses_csv)
    if not p.is_file():
        raise FileNotFoundError(f"--poses {p}: no such file")
    return p.name, p.read_bytes()


# -- localize: a recording's frames as a robot sends them ---------------------------------------------
@dataclass
class QueryFrame:
    data: bytes
    stamp_ns: int | None = None
    pose: dict[str, Any] | None = None
    label: str = ""


def query_frames(path: str | Path, settings, image_topic: str | None, pose_topic: str | None = None,
                 every: str | None = None) -> tuple[Iterator[QueryFrame], int | None, str]:
    """The frames of a query (folder or recording) one at a time, their count when known, and a line
    saying what is read. A recording is streamed as it is read (a bad message ends the run there,
    with its one line)."""
    p = Path(path)
    if check_flags(p, "--query", image_topic, pose_topic, every):
        assert image_topic is not None
        from ..recordings import Recording, iter_frames

        with Recording(p) as rec:
            fmt = rec.format
            count = rec.topic(image_topic, _image_types(), "an image topic").count
        frames = (QueryFrame(f.data, f.stamp_ns, f.pose, f.name)
                  for f in iter_frames(p, image_topic, pose_topic, every, limits_of(settings)))
        return frames, (count if every is None and pose_topic is None else None), \
            f"{p.name} ({fmt}), {image_topic}" + (f", poses from {pose_topic}" if pose_topic else "")
    from ..vpr.datasets import list_images

    files = list_images(p)
    return (QueryFrame(f.read_bytes(), label=f.name) for f in files), len(files), f"{p}: {len(files)} images"


def _image_types():
    from ..recordings import IMAGE_TYPES

    return IMAGE_TYPES


class Pacer:
    """``--rate recorded``: waits until a frame is due (its stamp after the first frame's, from when
    the first was sent); ``fast``: never waits. ``behind_s`` is how late the latest frame went out."""

    def __init__(self, rate: str) -> None:
        self.recorded = rate == "recorded"
        self._t0: float | None = None
        self._s0: int | None = None
        self.behind_s = 0.0

    def wait(self, stamp_ns: int | None) -> None:
        if not self.recorded or stamp_ns is None:
            return
        now = time.monotonic()
        if self._t0 is None or self._s0 is None:
            self._t0, self._s0 = now, stamp_ns
            return
        due = self._t0 + (stamp_ns - self._s0) / 1e9
        if due > now:
            time.sleep(due - now)
            self.behind_s = 0.0
        else:
            self.behind_s = now - due


def pose_text(pose: dict[str, Any] | None) -> str:
    """A pose in a few characters: ``(12.0, -3.5) m in map`` or ``63.43050 N 10.39510 E``."""
    if not pose:
        return "no pose"
    if "latitude" in pose:
        lat, lon = pose["latitude"], pose["longitude"]
        return f"{abs(lat):.5f} {'N' if lat >= 0 else 'S'} {abs(lon):.5f} {'E' if lon >= 0 else 'W'}"
    p = pose["position"]
    return f"({p['x']:.1f}, {p['y']:.1f}, {p['z']:.1f}) m in {pose.get('frame_id') or '?'}"


def localize_errors(answers: list[dict[str, Any]], query_poses: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    """The position error of a localize run (each answer's pose against the frame's own), when both
    are known for at least one frame: a :func:`service.vpr.position_error.position_error_metrics` dict."""
    import numpy as np

    from ..vpr.poses import distances

    pairs = [(a.get("pose"), q) for a, q in zip(answers, query_poses) if q is not None]
    if not pairs:
        return None
    from ..vpr.position_error import position_error_metrics

    errors = []
    for answer_pose, query_pose in pairs:
        if answer_pose is None:
            errors.append(np.inf)
            continue
        a, q = _one(answer_pose), _one(query_pose)
        errors.append(float(distances(a, q)[0]))
    return {"frames": len(pairs), **position_error_metrics(errors)}


def _one(pose: dict[str, Any]):
    import numpy as np

    from ..vpr.poses import Poses

    if "latitude" in pose:
        return Poses("geo", np.asarray([[pose["latitude"], pose["longitude"], pose.get("altitude", 0.0)]]))
    p = pose["position"]
    return Poses("xyz", np.asarray([[p["x"], p["y"], p["z"]]], dtype=np.float64), frame_id=pose.get("frame_id") or "")
