"""A recording's camera topic as a traversal: frames in time order, each with its pose when there is a pose topic.

:func:`iter_frames` streams the frames as it reads them (a query replayed as a robot would send it);
:func:`read_recording` reads them all first, so a bad recording is refused before anything is
stored (a map is made from a :class:`RecordedTraversal`, never from half of one).

For each message of the image topic, in log order:

1. its serialized size is bounded (:attr:`.image_messages.Limits.max_message_bytes`) before it is
   deserialized, then its declared size, encoding and layout are checked
   (:func:`.image_messages.check_message`, the service's own limits): every message, kept or not;
2. its time stamp: the header's when the first image message has one and (with a pose topic) every
   pose message has one, else the time it was logged, for images and poses alike (one clock). The
   header stamps of the image topic must not go backwards (:class:`.errors.TimestampsOutOfOrder`);
3. with a pose topic, its pose: interpolated at the stamp (:func:`service.vpr.poses.interpolate`); a
   frame outside the poses' time span, or between two poses more than ``max_pose_gap_s`` apart, has
   none and is left out (counted in ``without_pose``);
4. ``every`` (:mod:`.sampling`) decides whether it is kept; a kept frame becomes image-file bytes
   (:func:`.image_messages.image_bytes`).
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import numpy as np

from ..vpr.images import EncodedImages, sniff_format
from ..vpr.poses import Poses, interpolate, path_length
from . import image_messages
from .errors import BadImageMessage, NoMessages, RecordingError, TimestampsOutOfOrder
from .image_messages import IMAGE_TYPES, Limits
from .pose_messages import read_track, stamp_ns
from .sampling import Every, Sampler, parse_every
from .source import Recording

MAX_POSE_GAP_S = 2.0
_EXTENSIONS = {"JPEG": ".jpg", "PNG": ".png", "WEBP": ".webp", "TIFF": ".tif", "BMP": ".bmp", "PNM": ".pnm"}


@dataclass(frozen=True)
class RecordedFrame:
    """One kept frame: its message's index in the image topic, its time stamp and image file bytes,
    and its pose (a :meth:`service.vpr.poses.Poses.pose` dict) when the recording has a pose topic."""

    index: int
    stamp_ns: int
    data: bytes
    pose: dict[str, Any] | None = None

    @property
    def seconds(self) -> float:
        return self.stamp_ns / 1e9

    @property
    def name(self) -> str:
        """A place name: the message's index and its time (unique within a topic)."""
        return f"{self.index:06d}_{self.seconds:.3f}s"

    @property
    def filename(self) -> str:
        return f"{self.index:06d}{_EXTENSIONS.get(sniff_format(self.data) or '', '.img')}"


@dataclass
class Stats:
    """What a read did: image messages read, frames kept, left out for want of a pose, the clock used."""

    messages: int = 0
    kept: int = 0
    without_pose: int = 0
    clock: str = "header"  # "header" or "log"


@dataclass
class RecordedTraversal:
    """Every kept frame of a recording's image topic, and their poses (one per frame) when read with
    a pose topic."""

    source: str  # the recording's file or folder name
    format: str  # e.g. "ROS 1 bag", "ROS 2 bag (sqlite3)", "MCAP"
    image_topic: str
    pose_topic: str | None
    every: Every | None
    frames: list[RecordedFrame]
    poses: Poses | None
    stats: Stats = field(default_factory=Stats)

    def __len__(self) -> int:
        return len(self.frames)

    def images(self) -> list[tuple[str, bytes]]:
        """``(filename, bytes)`` per frame, route order: what :meth:`ModelsStore.create_version` takes."""
        return [(f.filename, f.data) for f in self.frames]

    def place_names(self) -> list[str]:
        return [f.name for f in self.frames]

    def qualified_names(self) -> list[str]:
        """Place names unique across recordings too: ``<recording>:<index>_<time>s`` (a map extended by
        another recording of the same clock keeps every name distinct)."""
        return [f"{self.source}:{f.name}" for f in self.frames]

    def encoded(self) -> EncodedImages:
        """The frames as a traversal for evaluation (decoded per technique, as serving decodes)."""
        return EncodedImages([(f"{self.source}:{self.image_topic}#{f.index}", f.data) for f in self.frames])

    def summary(self) -> dict[str, Any]:
        return {"source": self.source, "format": self.format, "image_topic": self.image_topic,
                "pose_topic": self.pose_topic, "every": None if self.every is None else str(self.every),
                "messages": self.stats.messages, "frames": len(self.frames), "without_pose": self.stats.without_pose,
                "clock": self.stats.clock, "poses": None if self.poses is None else self.poses.describe()}


def read_recording(path: str | PathLike[str], image_topic: str, pose_topic: str | None = None,
                   every: str | Every | None = None, limits: Limits = Limits(),
                   max_pose_gap_s: float = MAX_POSE_GAP_S,
                   progress: Callable[[int, int], None] | None = None) -> RecordedTraversal:
    """Every kept frame of ``image_topic`` (see the module docstring), read to the end before it
    returns: any problem raises a :class:`~.errors.RecordingError` and nothing is returned.
    ``progress(messages read, messages in the topic)`` is called as it goes."""
    stats = Stats()
    with Recording(path) as rec:
        fmt = rec.format
        frames = list(_frames(rec, image_topic, pose_topic, parse_every(every), limits, max_pose_gap_s, stats,
                              progress))
        shown = rec.shown
    if not frames and pose_topic is None:
        raise NoMessages(f"{shown}: {image_topic} has no image")
    if not frames:
        raise NoMessages(f"{shown}: no frame of {image_topic} has a pose from {pose_topic} (images outside the poses' "
                         f"time span, or in gaps of more than {max_pose_gap_s:g} s between poses)")
    poses = None
    if pose_topic is not None:
        poses = _stack([f.pose for f in frames if f.pose is not None])
    return RecordedTraversal(shown, fmt, image_topic, pose_topic, parse_every(every), frames, poses, stats)


def iter_frames(path: str | PathLike[str], image_topic: str, pose_topic: str | None = None,
                every: str | Every | None = None, limits: Limits = Limits(),
                max_pose_gap_s: float = MAX_POSE_GAP_S, stats: Stats | None = None) -> Iterator[RecordedFrame]:
    """The kept frames one by one as they are read (a :class:`~.errors.RecordingError` can come at
    any frame: the frames before it were already handed out). ``stats`` is filled in as it goes."""
    with Recording(path) as rec:
        yield from _frames(rec, image_topic, pose_topic, parse_every(every), limits, max_pose_gap_s,
                           stats if stats is not None else Stats(), None)


def _frames(rec: Recording, image_topic: str, pose_topic: str | None, every: Every | None, limits: Limits,
            max_gap: float, stats: Stats, progress: Callable[[int, int], None] | None) -> Iterator[RecordedFrame]:
    info = rec.topic(image_topic, IMAGE_TYPES, "an image topic")
    if every is not None and every.needs_poses and pose_topic is None:
        raise RecordingError(f"--every {every}: a spacing in metres needs a pose topic")
    track = read_track(rec, pose_topic) if pose_topic is not None else None
    sampler = Sampler(every)
    times: np.ndarray | None = None
    poses: Poses | None = None
    travelled: np.ndarray | None = None
    use_header: bool | None = None
    origin = 0
    previous = -1
    for index, log_ns, msgtype, msg in rec.messages(image_topic, limits.max_message_bytes):
        what = f"{rec.shown}: {image_topic} message {index}"
        stats.messages += 1
        if progress is not None:
            progress(stats.messages, info.count)
        image_messages.check_message(msg, msgtype, what, limits)
        header = stamp_ns(msg)
        if use_header is None:  # the first image decides the clock, for the poses too
            use_header = header > 0 and (track is None or track.header_stamped)
            stats.clock = "header" if use_header else "log"
            origin = header if use_header else log_ns
            if track is not None:
                times, poses = track.poses_at_times(rec.shown, use_header, origin)
                travelled = path_length(poses)
        stamp = header if use_header else log_ns
        seconds = (stamp - origin) / 1e9
        if use_header and header <= 0:
            raise BadImageMessage(f"{what}: no header time stamp, while the messages before it have one")
        if stamp < previous:
            raise TimestampsOutOfOrder(f"{what}: time stamp {stamp / 1e9:.3f} s is before the previous message's "
                                       f"({previous / 1e9:.3f} s): time stamps out of order")
        previous = stamp
        pose, metres = None, None
        if poses is not None and times is not None and travelled is not None:
            here, inside = interpolate(times, poses, [seconds], max_gap)
            if not inside[0]:
                stats.without_pose += 1
                continue
            pose = here.pose(0)
            metres = float(np.interp(seconds, times, travelled))
        if not sampler.keep(seconds, metres):
            continue
        stats.kept += 1
        yield RecordedFrame(index, stamp, image_messages.image_bytes(msg, msgtype, what, limits), pose)


def _stack(poses: list[dict[str, Any]]) -> Poses:
    """The frames' pose dicts as one :class:`Poses`."""
    first = poses[0]
    if "latitude" in first:
        return Poses("geo", np.asarray([[p["latitude"], p["longitude"], p["altitude"]] for p in poses]))
    position = np.asarray([[p["position"][k] for k in "xyz"] for p in poses])
    orientation = np.asarray([[p["orientation"][k] for k in "xyzw"] for p in poses]) if "orientation" in first else None
    return Poses("xyz", position, orientation, first["frame_id"])
