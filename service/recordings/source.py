"""Opening a robot recording and reading one topic's messages, with every failure as one clear line.

A recording is one of (recognised by content, and the name must agree with it):

* a ROS 1 bag: a ``.bag`` file (``#ROSBAG V2.0``);
* a ROS 2 bag: a folder holding ``metadata.yaml`` and its storage files (sqlite3 ``.db3`` or ``.mcap``),
  or one such ``.db3`` file on its own;
* an MCAP file: ``.mcap`` with ROS 2 (CDR) messages and their schemas (``rosbags`` reads no other
  encoding: an MCAP of protobuf or JSON messages is refused as :class:`~.errors.UnsupportedEncoding`).

Messages are read with ``rosbags`` (no ROS installation), its types taken from the definitions the
recording carries, and come in the order they were logged. Every message's serialized size is
checked against a bound *before* it is deserialized; whatever the parser raises on a truncated or
damaged file (a missing index, a cut-off chunk, a malformed database) becomes a
:class:`~.errors.RecordingUnreadable` naming the file.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

from .errors import (
    BadMessage,
    NoMessages,
    RecordingError,
    RecordingUnreadable,
    UnknownTopic,
    UnsupportedEncoding,
    WrongTopicType,
)

ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
_SUFFIX = {"ros1": ".bag", "mcap": ".mcap", "sqlite3": ".db3"}
_NAMES = {"ros1": "a ROS 1 bag", "mcap": "an MCAP file", "sqlite3": "a ROS 2 sqlite3 bag file"}


def short_type(msgtype: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs/Image`` (as ROS 1 and most people write it)."""
    return msgtype.replace("/msg/", "/")


def sniff(path: Path) -> str:
    """``"ros1"``, ``"mcap"``, ``"sqlite3"`` or ``"ros2-folder"`` from the content (a folder: its
    ``metadata.yaml``); :class:`RecordingUnreadable` for anything else, or a name that disagrees."""
    shown = path.name or str(path)
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise RecordingUnreadable(f"{shown}: a folder but not a ROS 2 bag (it has no metadata.yaml)")
        return "ros2-folder"
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as err:
        raise RecordingUnreadable(f"{shown}: cannot read ({err.strerror})") from err
    if not head:
        raise RecordingUnreadable(f"{shown}: empty file")
    kind = ("ros1" if head.startswith(ROS1_MAGIC) else "mcap" if head.startswith(MCAP_MAGIC)
            else "sqlite3" if head.startswith(SQLITE_MAGIC) else None)
    if kind is None:
        raise RecordingUnreadable(f"{shown}: not a recording (neither a ROS 1 bag, an MCAP file nor a ROS 2 bag; "
                                  "recognised by content)")
    if path.suffix.lower() != _SUFFIX[kind]:
        raise RecordingUnreadable(f"{shown}: is {_NAMES[kind]}; name it *{_SUFFIX[kind]} to read it")
    return kind


@dataclass(frozen=True)
class TopicInfo:
    name: str
    msgtype: str  # e.g. "sensor_msgs/msg/Image"
    count: int


class Recording:
    """An open recording: its topics, and the messages of chosen topics (a context manager)."""

    def __init__(self, path: str | PathLike[str]) -> None:
        from rosbags.highlevel import AnyReader

        self.path = Path(path)
        self.shown = self.path.name or str(self.path)
        if not self.path.exists():
            raise RecordingUnreadable(f"{self.shown}: no such file or folder")
        self.kind = sniff(self.path)
        if self.kind == "mcap":
            _check_mcap_encoding(self.path, self.shown)
        self._reader: Any = None
        self._reader = self._guard(lambda: AnyReader([self.path]), "open")
        self._guard(self._reader.open, "open")

    def _guard(self, call: Callable[[], Any], doing: str) -> Any:
        try:
            return call()
        except RecordingError:
            raise
        except Exception as err:  # whatever a parser of an untrusted file raises means: damaged
            detail = _one_line(err)
            for folder in {str(self.path.resolve().parent), str(self.path.parent)}:
                detail = detail.replace(folder.rstrip("/") + "/", "")  # the recording's name, not its folders
            raise RecordingUnreadable(f"{self.shown}: truncated or damaged, cannot {doing} it "
                                      f"({type(err).__name__}: {detail})") from err

    def close(self) -> None:
        if self._reader is not None and self._reader.stack is not None:
            self._reader.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def format(self) -> str:
        """``"ROS 1 bag"``, ``"ROS 2 bag (sqlite3)"``, ``"ROS 2 bag (mcap)"`` or ``"MCAP"``."""
        if self.kind == "ros2-folder":
            storage = {p.suffix for p in self.path.iterdir()} & {".db3", ".mcap"}
            return f"ROS 2 bag ({'mcap' if storage == {'.mcap'} else 'sqlite3'})"
        return {"ros1": "ROS 1 bag", "mcap": "MCAP", "sqlite3": "ROS 2 bag (sqlite3)"}[self.kind]

    def topics(self) -> dict[str, TopicInfo]:
        """Every topic, by name."""
        found = self._guard(lambda: self._reader.topics, "list the topics of")
        return {name: TopicInfo(name, info.msgtype or "?", int(info.msgcount)) for name, info in sorted(found.items())}

    def topic(self, name: str, accepted: Sequence[str], role: str) -> TopicInfo:
        """The topic ``name`` if it carries one of the ``accepted`` types and has messages;
        :class:`UnknownTopic`, :class:`WrongTopicType` or :class:`NoMessages` otherwise (``role``:
        what the topic is asked for, e.g. ``"an image topic"``)."""
        topics = self.topics()
        if name not in topics:
            listing = "; ".join(f"{t.name} ({short_type(t.msgtype)})" for t in topics.values()) or "none"
            raise UnknownTopic(f"{self.shown}: no topic {name!r} (topics: {listing})")
        info = topics[name]
        if info.msgtype not in accepted:
            raise WrongTopicType(f"{self.shown}: {name} carries {short_type(info.msgtype)}, not "
                                 f"{role} ({', '.join(short_type(a) for a in accepted)})")
        if info.count == 0:
            raise NoMessages(f"{self.shown}: {name} has no message")
        return info

    def messages(self, topic: str, max_bytes: int) -> Iterator[tuple[int, int, str, Any]]:
        """``(index, log_time_ns, msgtype, message)`` of every message of ``topic``, in log order.

        A message whose serialized size exceeds ``max_bytes`` raises :class:`~.errors.BadMessage`
        before it is deserialized."""
        reader = self._reader
        connections = [c for c in reader.connections if c.topic == topic]
        stream = self._guard(lambda: iter(reader.messages(connections=connections)), "read")
        index = 0
        while True:
            item = self._guard(lambda: next(stream, None), f"read {topic} of")
            if item is None:
                return
            connection, log_time, raw = item
            if len(raw) > max_bytes:
                raise BadMessage(f"{self.shown}: message {index} of {topic} is {len(raw)} bytes "
                                      f"(limit {max_bytes})")
            message = self._guard(lambda: reader.deserialize(raw, connection.msgtype),
                                  f"decode message {index} of {topic} in")
            yield index, int(log_time), connection.msgtype, message
            index += 1


def _check_mcap_encoding(path: Path, shown: str) -> None:
    """:class:`UnsupportedEncoding` for an MCAP file whose messages are not ROS 2 (CDR): ``rosbags``
    reads only those (an MCAP of protobuf or JSON messages, e.g. Foxglove's own, is refused here by
    name rather than as damaged). A file whose summary cannot be read is left to the reader's checks."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            profile = reader.get_header().profile
            summary = reader.get_summary()
    except Exception:  # noqa: BLE001 - truncated or damaged: the reader says so in its words
        return
    encodings = sorted({c.message_encoding for c in (summary.channels.values() if summary else ())} - {"cdr"})
    if encodings or (profile and profile != "ros2"):
        what = ", ".join(encodings) if encodings else f"profile {profile!r}"
        raise UnsupportedEncoding(f"{shown}: an MCAP of {what} messages; only ROS 2 (CDR) messages are read from MCAP "
                                  "(re-record with ros2 bag record, or convert)")


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split()) or "no detail"
    return text if len(text) <= 160 else text[:157] + "..."
