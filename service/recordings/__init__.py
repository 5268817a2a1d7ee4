"""Robot recordings as traversals: ROS 1 bags, ROS 2 bags (sqlite3 or MCAP storage) and MCAP files.

:func:`read_recording` turns a recording's camera topic (``sensor_msgs/Image`` or
``CompressedImage``) into frames, each image checked against the service's image limits, each with
its pose interpolated from a pose topic (``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped``,
``PoseWithCovarianceStamped``, ``sensor_msgs/NavSatFix``), subsampled in time or distance
(``every``); :func:`iter_frames` streams them. :class:`RunWriter` writes a localization run as MCAP
with Foxglove's schemas. Every problem with a recording is a :class:`RecordingError` (one line).

This package reads files and uses the algorithm library only (its image checks and poses); it knows
nothing of the store, the server or the front doors.
"""
from .errors import (
    BadImageMessage,
    BadMessage,
    BadPoseMessage,
    ImageMessageTooLarge,
    NoMessages,
    RecordingError,
    RecordingUnreadable,
    TimestampsOutOfOrder,
    UnknownTopic,
    UnsupportedEncoding,
    WrongTopicType,
)
from .export import RunWriter
from .image_messages import IMAGE_TYPES, Limits
from .pose_messages import POSE_TYPES
from .reader import RecordedFrame, RecordedTraversal, Stats, iter_frames, read_recording
from .sampling import Every, parse_every
from .source import Recording, TopicInfo

__all__ = [
    "IMAGE_TYPES", "POSE_TYPES", "BadImageMessage", "BadMessage", "BadPoseMessage", "Every",
    "ImageMessageTooLarge", "Limits", "NoMessages",
    "RecordedFrame", "RecordedTraversal", "Recording", "RecordingError", "RecordingUnreadable", "RunWriter", "Stats",
    "TimestampsOutOfOrder", "TopicInfo", "UnknownTopic", "UnsupportedEncoding", "WrongTopicType", "iter_frames",
    "list_topics", "parse_every", "read_recording",
]


def list_topics(path) -> dict[str, TopicInfo]:
    """Every topic of a recording (name -> type and message count)."""
    with Recording(path) as rec:
        return rec.topics()
