"""What can be wrong with a recording, one exception type per kind, each message one line naming the
file (and the topic and message where there is one). All are :class:`RecordingError`, a ValueError:
the front doors answer it as a client error (``service.errors.ERRORS``: 400 / INVALID_ARGUMENT)."""
from __future__ import annotations


class RecordingError(ValueError):
    """A recording that cannot be used as asked; the message says why."""


class RecordingUnreadable(RecordingError):
    """Not a recording, or a truncated or damaged one (no index, a cut-off chunk, a malformed database)."""


class UnknownTopic(RecordingError):
    """The recording has no topic of that name (the message lists the topics it has)."""


class WrongTopicType(RecordingError):
    """The topic exists but carries another message type (e.g. an image topic that holds no images)."""


class NoMessages(RecordingError):
    """The topic has no message (or none left once the frames without a pose are dropped)."""


class UnsupportedEncoding(RecordingError):
    """An image in an encoding (``sensor_msgs/Image.encoding``, or compressed bytes) we do not read."""


class BadMessage(RecordingError):
    """A message larger than the bound for its topic, or that contradicts itself."""


class BadImageMessage(BadMessage):
    """An image message that contradicts itself or declares more than the limits (size, pixels, bytes)."""


class ImageMessageTooLarge(BadImageMessage):
    """An image message that declares more pixels or bytes than the limits (answered as a too-large
    image upload: 413 / RESOURCE_EXHAUSTED)."""


class BadPoseMessage(BadMessage):
    """A pose message that cannot be used (a frame id that changes within the topic, ...)."""


class TimestampsOutOfOrder(RecordingError):
    """A topic's header time stamps go backwards."""
