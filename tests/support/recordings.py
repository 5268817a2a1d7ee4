"""Real robot recordings for the tests, written by the real writers: ``rosbags`` (ROS 1 bags, ROS 2 bags
with sqlite3 or MCAP storage) and ``mcap`` with ``mcap-ros2-support`` (bare MCAP files), from real
image files (the corridor's JPEGs, Nordland's PNGs), into a test's tmp dir.

The datasets have no poses, so poses are synthetic: the camera moves along the x axis at ``spacing``
metres per frame (or north from :data:`GEO_ORIGIN` for NavSatFix), the pose topic publishing at
twice the frame rate and half a pose period off the frames, so every frame's pose is an
interpolation. Frame i is ``i / fps`` seconds after :data:`START_NS` and ``i * spacing`` metres along the line.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

Format = Literal["ros1", "ros2-sqlite3", "ros2-mcap", "mcap"]
FORMATS: tuple[Format, ...] = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap")
START_NS = 1_700_000_000 * 10**9  # frame 0's time stamp; times below are seconds after it
GEO_ORIGIN = (63.4305, 10.3951)  # degrees; the synthetic route runs north from here
EARTH_RADIUS_M = 6_371_008.8
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
POSE_TYPES = {"odometry": "nav_msgs/msg/Odometry", "pose": "geometry_msgs/msg/PoseStamped",
              "pose_cov": "geometry_msgs/msg/PoseWithCovarianceStamped", "navsat": "sensor_msgs/msg/NavSatFix"}


def typestore_for(fmt: Format):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if fmt == "ros1" else Stores.ROS2_HUMBLE)


def ns(seconds: float) -> int:
    """The time stamp (nanoseconds) ``seconds`` after frame 0."""
    return START_NS + int(round(seconds * 1e9))


class _Messages:
    """Builds messages of one typestore."""

    def __init__(self, ts) -> None:
        self.ts = ts
        self.t = ts.types

    def header(self, seconds: float | None, frame_id: str):
        Header, Time = self.t["std_msgs/msg/Header"], self.t["builtin_interfaces/msg/Time"]
        stamp = Time(sec=0, nanosec=0) if seconds is None else Time(sec=ns(seconds) // 10**9,
                                                                    nanosec=ns(seconds) % 10**9)
        extra = {"seq": 0} if "seq" in Header.__dataclass_fields__ else {}
        return Header(stamp=stamp, frame_id=frame_id, **extra)

    def compressed(self, seconds, data: bytes, fmt: str = "jpeg"):
        return self.t[COMPRESSED](header=self.header(seconds, "camera"), format=fmt,
                                  data=np.frombuffer(data, dtype=np.uint8))

    def raw(self, seconds, pixels: np.ndarray, encoding: str, *, width=None, height=None, step=None, bigendian=0):
        h, w = pixels.shape[:2]
        data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
        row = data.size // h
        return self.t[IMAGE](header=self.header(seconds, "camera"), height=h if height is None else height,
                             width=w if width is None else width, encoding=encoding, is_bigendian=bigendian,
                             step=row if step is None else step, data=data)

    def pose(self, kind: str, seconds, x: float, yaw: float, frame_id: str = "map"):
        T = self.t
        point = T["geometry_msgs/msg/Point"](x=x, y=0.0, z=0.0)
        q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
        pose = T["geometry_msgs/msg/Pose"](position=point, orientation=q)
        cov = np.zeros(36, dtype=np.float64)
        header = self.header(seconds, frame_id)
        if kind == "pose":
            return T[POSE_TYPES["pose"]](header=header, pose=pose)
        with_cov = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov)
        if kind == "pose_cov":
            return T[POSE_TYPES["pose_cov"]](header=header, pose=with_cov)
        if kind == "odometry":
            twist = T["geometry_msgs/msg/TwistWithCovariance"](
                twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                                   angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                covariance=cov)
            return T[POSE_TYPES["odometry"]](header=header, child_frame_id="base_link", pose=with_cov, twist=twist)
        status = T["sensor_msgs/msg/NavSatStatus"](status=0, service=1)
        lat = GEO_ORIGIN[0] + math.degrees(x / EARTH_RADIUS_M)
        return T[POSE_TYPES["navsat"]](header=self.header(seconds, "gps"), status=status, latitude=lat,
                                       longitude=GEO_ORIGIN[1], altitude=10.0, position_covariance=np.zeros(9),
                                       position_covariance_type=0)


def frame_seconds(i: int, fps: float) -> float:
    return i / fps


def raw_pixels(data: bytes, encoding: str) -> np.ndarray:
    """The pixels of an image file in a raw encoding (rgb8, bgr8, mono8, mono16)."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if encoding == "rgb8":
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if encoding == "bgr8":
        return bgr
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    if encoding == "mono8":
        return gray
    if encoding == "mono16":
        return gray.astype(np.uint16) * 257  # the high byte is the 8-bit value
    raise ValueError(encoding)


def write_recording(path: Path, fmt: Format, images: Sequence[bytes], *, raw: str | None = None,
                    image_topic: str = "/camera/image", pose_topic: str | None = None, pose_kind: str = "odometry",
                    fps: float = 10.0, spacing: float = 2.0, header_stamps: bool = True,
                    image_messages: Sequence | None = None, extra_topics: dict[str, str] | None = None,
                    pose_span: tuple[float, float] | None = None,
                    pose_header: Callable[[int, float], tuple[float | None, str]] | None = None) -> Path:
    """A recording of ``images`` (image file bytes) on ``image_topic``: compressed as recorded, or raw
    in encoding ``raw``; with a pose topic of ``pose_kind`` when ``pose_topic`` is given.
    ``image_messages``: callables ``(builder, i, seconds) -> message`` replacing the images (bad ones);
    ``extra_topics``: topic -> type of topics with no message; ``pose_span``: (from, until) seconds
    the poses cover (default: all the frames); ``pose_header``: ``(k, seconds) -> (header seconds,
    frame id)`` of pose message k. Returns the path to read (the .bag / .mcap file or the ROS 2 bag
    folder)."""
    ts = typestore_for(fmt)
    build = _Messages(ts)
    image_type = IMAGE if raw else COMPRESSED
    n = len(images) if image_messages is None else len(image_messages)
    records: list[tuple[str, str, float, object]] = []  # topic, type, log seconds, message
    for i in range(n):
        t = frame_seconds(i, fps)
        stamp = t if header_stamps else None
        if image_messages is not None:
            msg = image_messages[i](build, i, stamp)
            records.append((image_topic, msg.__msgtype__, t, msg))
        elif raw:
            records.append((image_topic, image_type, t, build.raw(stamp, raw_pixels(images[i], raw), raw)))
        else:
            records.append((image_topic, image_type, t, build.compressed(stamp, images[i])))
    if pose_topic is not None:
        rate = 2 * fps
        speed = spacing * fps
        first, last = pose_span or (-0.5 / rate, frame_seconds(n - 1, fps) + 1.0 / rate)
        k = 0
        while True:
            t = first + k / rate
            if t > last + 1e-9:
                break
            x = speed * t
            stamp, frame = (t if header_stamps else None, "map") if pose_header is None else pose_header(k, t)
            records.append((pose_topic, POSE_TYPES[pose_kind], t,
                            build.pose(pose_kind, stamp, x, yaw=0.01 * x, frame_id=frame)))
            k += 1
    for topic, msgtype in (extra_topics or {}).items():
        records.append((topic, msgtype, 0.0, None))  # a topic with no message
    records.sort(key=lambda r: r[2])
    return _write(path, fmt, ts, records)


def _write(path: Path, fmt: Format, ts, records) -> Path:
    types = {}
    for topic, msgtype, _, _ in records:
        types.setdefault(topic, msgtype)
    if fmt == "mcap":
        return _write_bare_mcap(path.with_suffix(".mcap"), ts, records, types)
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        target = path.with_suffix(".bag")
        with Writer1(target) as writer:
            conns = {t: writer.add_connection(t, m, typestore=ts) for t, m in types.items()}
            for topic, msgtype, t, msg in records:
                if msg is not None:
                    writer.write(conns[topic], ns(t), ts.serialize_ros1(msg, msgtype))
        return target
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    plugin = StoragePlugin.SQLITE3 if fmt == "ros2-sqlite3" else StoragePlugin.MCAP
    with Writer2(path, version=9, storage_plugin=plugin) as writer:
        conns = {t: writer.add_connection(t, m, typestore=ts) for t, m in types.items()}
        for topic, msgtype, t, msg in records:
            if msg is not None:
                writer.write(conns[topic], ns(t), ts.serialize_cdr(msg, msgtype))
    return path


def _write_bare_mcap(target: Path, ts, records, types) -> Path:
    """A bare MCAP file (no bag folder) by ``mcap-ros2-support``'s writer, schemas in ros2msg form."""
    from mcap_ros2.writer import Writer

    with open(target, "wb") as fh:
        writer = Writer(fh)
        schemas = {t: writer.register_msgdef(m, _ros2msg(ts, m)) for t, m in types.items()}
        for topic, _, t, msg in records:
            if msg is not None:
                writer.write_message(topic, schemas[topic], _plain(msg), log_time=ns(t), publish_time=ns(t))
        writer.finish()
    return target


def _ros2msg(ts, msgtype: str) -> str:
    """The ros2msg schema text of a type and its dependencies (``MSG: pkg/msg/Type`` sections)."""
    text, _ = ts.generate_msgdef(msgtype, ros_version=2)
    return text


def _plain(msg):
    """A rosbags message as the nested dicts and lists ``mcap-ros2-support`` encodes."""
    if hasattr(msg, "__dataclass_fields__"):
        return {k: _plain(getattr(msg, k)) for k in msg.__dataclass_fields__ if k != "__msgtype__"
                and not k.isupper()}
    if isinstance(msg, np.ndarray):
        return msg.tobytes() if msg.dtype == np.uint8 else msg.tolist()
    return msg


def declare_size(jpeg: bytes, width: int, height: int) -> bytes:
    """A JPEG whose first SOF marker declares ``width`` x ``height`` (its pixels unchanged)."""
    data = bytearray(jpeg)
    i = 2
    while not (0xC0 <= data[i + 1] <= 0xCF and data[i + 1] not in (0xC4, 0xC8, 0xCC)):
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    data[i + 5:i + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def read_images(folder: Path, n: int, start: int = 0) -> list[bytes]:
    """The bytes of ``n`` image files of a dataset folder in name order, from ``start``."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    return [p.read_bytes() for p in files[start:start + n]]


def bad_recordings(folder: Path, images: Sequence[bytes]) -> dict[str, tuple[Path, str, str]]:
    """One recording of each kind a user can get wrong, written into ``folder``: name -> (path, the
    image topic to ask for, a piece of the one line that refuses it)."""
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, tuple[Path, str, str]] = {}
    whole = write_recording(folder / "truncated", "ros1", images, pose_topic="/odom")
    whole.write_bytes(whole.read_bytes()[: len(whole.read_bytes()) // 2])
    out["truncated"] = (whole, "/camera/image", "truncated or damaged")
    out["unknown topic"] = (write_recording(folder / "unknown", "mcap", images[:3]), "/camera/left",
                            "no topic '/camera/left'")

    def depth(b, i, seconds):
        msg = b.raw(seconds, np.zeros((8, 8), dtype=np.float32).view(np.uint8).reshape(8, 32), "32FC1")
        msg.width, msg.step = 8, 32
        return msg

    out["unsupported encoding"] = (write_recording(folder / "depth", "ros2-sqlite3", [], image_messages=[depth] * 3),
                                   "/camera/image", "encoding '32FC1' is not read")
    out["topic without images"] = (write_recording(folder / "odom", "ros2-mcap", images[:3], pose_topic="/odom"),
                                   "/odom", "/odom carries nav_msgs/Odometry, not an image topic")
    stamps = [0.0, 0.1, 0.2, 0.15, 0.3]
    out["out of order"] = (write_recording(folder / "order", "ros1", [], image_messages=[
        (lambda b, i, s: b.compressed(None if s is None else stamps[i], images[i % len(images)]))] * len(stamps)),
        "/camera/image", "time stamps out of order")
    bomb = declare_size(images[0], 60_000, 60_000)
    out["huge image"] = (write_recording(folder / "bomb", "mcap", [images[0], bomb, images[1]]), "/camera/image",
                         "60000x60000 exceeds the limit of")
    return out
