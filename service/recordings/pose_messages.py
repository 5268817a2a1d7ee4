"""A recording's pose topic as time-stamped poses (:class:`service.vpr.poses.Poses`).

Read message types: ``nav_msgs/Odometry`` (``pose.pose``), ``geometry_msgs/PoseStamped`` (``pose``),
``geometry_msgs/PoseWithCovarianceStamped`` (``pose.pose``): a position and orientation in the
header's frame; ``sensor_msgs/NavSatFix``: latitude, longitude and altitude (a message without a
fix, ``status.status < 0``, or with a non-finite position, is skipped). A topic whose frame id
changes from message to message is refused; a topic whose orientations are not all quaternions
(an all-zero orientation is common where only the position is filled in) keeps its positions only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..vpr.poses import Poses, PosesError
from .errors import BadPoseMessage, NoMessages, TimestampsOutOfOrder

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"
NAV_SAT_FIX = "sensor_msgs/msg/NavSatFix"
POSE_TYPES: tuple[str, ...] = (ODOMETRY, POSE_STAMPED, POSE_COVARIANCE, NAV_SAT_FIX)
MAX_POSE_MESSAGE_BYTES = 1 << 20  # an Odometry message is under 1 KB; anything past this is not a pose


def stamp_ns(msg: Any) -> int:
    """The header's time stamp in nanoseconds (0 when unset)."""
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


@dataclass
class PoseTrack:
    """The poses of a topic with both of their time stamps (header and log), in log order."""

    topic: str
    header_ns: list[int]
    log_ns: list[int]
    position: list[tuple[float, float, float]]
    orientation: list[tuple[float, float, float, float]]
    kind: str = "xyz"
    frame_id: str = ""

    @property
    def header_stamped(self) -> bool:
        """Every message has a header time stamp."""
        return bool(self.header_ns) and all(t > 0 for t in self.header_ns)

    def poses_at_times(self, shown: str, use_header: bool, origin_ns: int = 0) -> tuple[np.ndarray, Poses]:
        """(seconds since ``origin_ns``, poses), strictly increasing in time: with ``use_header`` the
        header stamps (which must not go backwards; of equal stamps the last message counts), else
        the log times. (Seconds since a nearby origin keep float64's nanoseconds.)"""
        times = np.asarray(self.header_ns if use_header else self.log_ns, dtype=np.int64)
        if len(times) > 1 and (np.diff(times) < 0).any():
            i = int(np.flatnonzero(np.diff(times) < 0)[0]) + 1
            raise TimestampsOutOfOrder(f"{shown}: time stamps of {self.topic} go backwards at message {i} "
                                       f"({times[i] / 1e9:.3f} s after {times[i - 1] / 1e9:.3f} s)")
        last = np.append(np.diff(times) > 0, True)  # of a run of equal stamps, the last message
        position = np.asarray(self.position, dtype=np.float64)[last]
        orientation = np.asarray(self.orientation, dtype=np.float64)[last] if self.orientation else None
        if orientation is not None and not (np.linalg.norm(orientation, axis=1) > 1e-6).all():
            orientation = None
        try:
            poses = Poses(self.kind, position, orientation, self.frame_id)  # type: ignore[arg-type]
        except PosesError as err:
            raise BadPoseMessage(f"{shown}: {self.topic}: {err}") from None
        return (times[last] - origin_ns) / 1e9, poses


def read_track(recording: Any, topic: str) -> PoseTrack:
    """Every usable pose of ``topic`` in ``recording`` (a :class:`~.source.Recording`)."""
    info = recording.topic(topic, POSE_TYPES, "a pose topic")
    track = PoseTrack(topic, [], [], [], [], kind="geo" if info.msgtype == NAV_SAT_FIX else "xyz")
    frames: set[str] = set()
    for index, log_ns, msgtype, msg in recording.messages(topic, MAX_POSE_MESSAGE_BYTES):
        if msgtype == NAV_SAT_FIX:
            values = (float(msg.latitude), float(msg.longitude), float(msg.altitude))
            if int(msg.status.status) < 0 or not all(math.isfinite(v) for v in values[:2]):
                continue
            track.position.append((values[0], values[1], values[2] if math.isfinite(values[2]) else 0.0))
        else:
            pose = msg.pose if msgtype == POSE_STAMPED else msg.pose.pose
            p, q = pose.position, pose.orientation
            track.position.append((float(p.x), float(p.y), float(p.z)))
            track.orientation.append((float(q.x), float(q.y), float(q.z), float(q.w)))
            frames.add(str(msg.header.frame_id))
            if len(frames) > 1:
                raise BadPoseMessage(f"{recording.shown}: {topic} changes frame at message {index} "
                                     f"({' and '.join(sorted(frames))}): poses must be in one frame")
        track.header_ns.append(stamp_ns(msg))
        track.log_ns.append(log_ns)
    if not track.position:
        raise NoMessages(f"{recording.shown}: {topic} has no usable pose (no NavSatFix with a fix)")
    track.frame_id = frames.pop() if frames else ""
    return track
