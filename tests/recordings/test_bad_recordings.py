"""Every bad recording is refused with one clear line, an exception type the error table maps (400 /
INVALID_ARGUMENT), and nothing handed out: truncated or damaged files, files that are not
recordings, unknown topics, topics without images, unsupported encodings, time stamps out of
order, image messages declaring a huge size or contradicting themselves, unusable poses."""
from __future__ import annotations

import shutil

import grpc
import numpy as np
import pytest

from service.errors import answer
from service.recordings import (
    BadImageMessage,
    BadMessage,
    BadPoseMessage,
    ImageMessageTooLarge,
    Limits,
    NoMessages,
    RecordingError,
    RecordingUnreadable,
    TimestampsOutOfOrder,
    UnknownTopic,
    UnsupportedEncoding,
    WrongTopicType,
    parse_every,
    read_recording,
)
from tests.support.recordings import FORMATS, declare_size, read_images, write_recording

TOPIC = "/camera/image"


@pytest.fixture(scope="module")
def corridor():
    from tests.support import shared_data

    return read_images(shared_data("corridor", "reference"), 6)


def refused(kind: type[RecordingError], path, *args, match: str, **kw) -> RecordingError:
    with pytest.raises(kind, match=match) as info:
        read_recording(path, *args, **kw)
    message = str(info.value)
    assert "\n" not in message and len(message) < 600, message
    said = answer(info.value)
    if isinstance(info.value, ImageMessageTooLarge):  # as a too-large image upload
        assert (said.http, said.grpc) == (413, grpc.StatusCode.RESOURCE_EXHAUSTED)
    else:
        assert (said.http, said.grpc) == (400, grpc.StatusCode.INVALID_ARGUMENT)
    return info.value


def storage_file(path):
    """The file holding the messages: the recording itself, or the storage file of a bag folder."""
    return path if path.is_file() else next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_a_truncated_recording_is_refused(tmp_path, corridor, fmt, keep):
    path = write_recording(tmp_path / "route", fmt, corridor, pose_topic="/odom")
    target = storage_file(path)
    data = target.read_bytes()
    target.write_bytes(data[: int(len(data) * keep)])
    error = refused(RecordingUnreadable, path, TOPIC, "/odom", match="truncated or damaged")
    assert str(tmp_path) not in str(error)  # names the file, not the server's folders


def test_files_that_are_not_recordings(tmp_path, corridor):
    jpeg = tmp_path / "photo.bag"
    jpeg.write_bytes(corridor[0])
    refused(RecordingUnreadable, jpeg, TOPIC, match="photo.bag: not a recording")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    refused(RecordingUnreadable, empty, TOPIC, match="empty file")
    folder = tmp_path / "images"
    folder.mkdir()
    refused(RecordingUnreadable, folder, TOPIC, match="no metadata.yaml")
    refused(RecordingUnreadable, tmp_path / "missing.bag", TOPIC, match="no such file")


def test_a_recording_whose_name_disagrees_with_its_content(tmp_path, corridor):
    path = write_recording(tmp_path / "route", "mcap", corridor)
    renamed = tmp_path / "route.bag"
    shutil.copy(path, renamed)
    refused(RecordingUnreadable, renamed, TOPIC, match="is an MCAP file; name it \\*.mcap")


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3"])
def test_an_unknown_topic_lists_the_topics_there_are(tmp_path, corridor, fmt):
    path = write_recording(tmp_path / "route", fmt, corridor, pose_topic="/odom")
    error = refused(UnknownTopic, path, "/camera/rgb", match="no topic '/camera/rgb'")
    assert "/camera/image (sensor_msgs/CompressedImage)" in str(error) and "/odom (nav_msgs/Odometry)" in str(error)
    refused(UnknownTopic, path, TOPIC, "/gps", match="no topic '/gps'")


def test_a_topic_without_images(tmp_path, corridor):
    path = write_recording(tmp_path / "route", "ros2-sqlite3", corridor, pose_topic="/odom",
                           extra_topics={"/camera/empty": "sensor_msgs/msg/Image"})
    refused(WrongTopicType, path, "/odom", match="/odom carries nav_msgs/Odometry, not an image topic")
    refused(WrongTopicType, path, TOPIC, TOPIC, match="not a pose topic")
    refused(NoMessages, path, "/camera/empty", match="/camera/empty has no message")


def _raw(encoding, width=32, height=24, step=None, data_len=None):
    """A raw image message that declares ``width`` x ``height`` (and ``step``) over ``data_len`` bytes
    (default: step x height)."""
    def build(b, i, seconds):
        msg = b.raw(seconds, np.zeros((8, 8), dtype=np.uint8), encoding)
        msg.width, msg.height, msg.step = width, height, width * 4 if step is None else step
        msg.data = np.zeros(msg.step * height if data_len is None else data_len, dtype=np.uint8)
        return msg
    return build


def _compressed(data: bytes, fmt: str = "jpeg"):
    return lambda b, i, seconds: b.compressed(seconds, data, fmt)


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_unsupported_encodings(tmp_path, corridor, fmt):
    path = write_recording(tmp_path / "depth", fmt, [], image_messages=[_raw("32FC1")] * 3)
    error = refused(UnsupportedEncoding, path, TOPIC, match="message 0: encoding '32FC1' is not read")
    assert "mono16" in str(error)  # says what is supported
    depth = _compressed(corridor[0], "16UC1; compressedDepth")
    path = write_recording(tmp_path / "cdepth", fmt, [], image_messages=[depth])
    refused(UnsupportedEncoding, path, TOPIC, match="compressedDepth images")
    path = write_recording(tmp_path / "gif", fmt, [], image_messages=[_compressed(b"GIF89a" + bytes(100), "gif")])
    refused(UnsupportedEncoding, path, TOPIC, match="not one of the accepted image formats")


def test_time_stamps_out_of_order(tmp_path, corridor):
    stamps = [0.0, 0.1, 0.2, 0.15, 0.3, 0.4]
    messages = [lambda b, i, s, t=t: b.compressed(t, corridor[0]) for t in stamps]
    path = write_recording(tmp_path / "route", "ros2-sqlite3", [], image_messages=messages)
    refused(TimestampsOutOfOrder, path, TOPIC, match="message 3: time stamp .* is before the previous message's")
    path = write_recording(tmp_path / "poses", "ros1", corridor, pose_topic="/odom",
                           pose_header=lambda k, t: (t if k != 4 else t - 1.0, "map"))
    refused(TimestampsOutOfOrder, path, TOPIC, "/odom", match="time stamps of /odom go backwards at message 4")


def test_an_image_message_declaring_a_huge_size_is_refused_before_its_pixels_are_read(tmp_path, corridor):
    path = write_recording(tmp_path / "raw", "mcap", [], image_messages=[_raw("mono8", width=100_000, height=100_000,
                                                                              step=100_000, data_len=64)])
    refused(ImageMessageTooLarge, path, TOPIC, match="100000x100000 exceeds the limit of")
    bomb = declare_size(corridor[0], 60_000, 60_000)
    path = write_recording(tmp_path / "jpeg", "ros1", [], image_messages=[_compressed(corridor[0]), _compressed(bomb)])
    refused(ImageMessageTooLarge, path, TOPIC, match="message 1: 60000x60000 exceeds the limit of")
    # the service's own, lower limit (max_frame_pixels) applies as given
    refused(BadImageMessage, write_recording(tmp_path / "small", "ros1", corridor[:2]), TOPIC,
            limits=Limits(max_pixels=100 * 100), match="160x120 exceeds the limit of 10000 pixels")


def test_an_image_message_larger_than_the_byte_limits(tmp_path, corridor):
    path = write_recording(tmp_path / "route", "ros2-mcap", corridor[:2])
    refused(BadImageMessage, path, TOPIC, limits=Limits(max_bytes=1000, max_pixels=160 * 120),
            match="bytes of image \\(limit 1000\\)")
    # a serialized message past the bound of any image within the limits is not even deserialized
    path = write_recording(tmp_path / "raw", "ros1", [], image_messages=[_raw("mono8", 300, 300, step=300)])
    refused(BadMessage, path, TOPIC, limits=Limits(max_bytes=10, max_pixels=100),
            match="message 0 of /camera/image is 900.. bytes \\(limit 66336\\)")


def test_an_image_message_that_contradicts_itself(tmp_path):
    path = write_recording(tmp_path / "a", "ros1", [], image_messages=[_raw("rgb8", step=10)])
    refused(BadImageMessage, path, TOPIC, match="step 10 is shorter than a 32-pixel rgb8 row")
    path = write_recording(tmp_path / "b", "ros1", [], image_messages=[_raw("mono8", step=32, data_len=100)])
    refused(BadImageMessage, path, TOPIC, match="100 bytes of data, its step x height is 768")
    path = write_recording(tmp_path / "c", "ros1", [], image_messages=[_raw("mono8", width=4, height=4, step=4,
                                                                            data_len=16)])
    refused(BadImageMessage, path, TOPIC, match="too small")
    path = write_recording(tmp_path / "d", "ros1", [], image_messages=[_compressed(b"\xff\xd8\xff" + bytes(50))])
    refused(BadImageMessage, path, TOPIC, match="unreadable JPEG header")


def test_unusable_poses(tmp_path, corridor):
    path = write_recording(tmp_path / "frames", "mcap", corridor, pose_topic="/odom",
                           pose_header=lambda k, t: (t, "map" if k < 5 else "odom"))
    refused(BadPoseMessage, path, TOPIC, "/odom", match="/odom changes frame at message 5 \\(map and odom\\)")
    path = write_recording(tmp_path / "late", "ros1", corridor, pose_topic="/odom", pose_span=(10.0, 11.0))
    refused(NoMessages, path, TOPIC, "/odom", match="no frame of /camera/image has a pose from /odom")


def test_bad_spacings():
    for text, message in [("2", "with its unit"), ("fast", "with its unit"), ("0s", "positive"), ("3min", "unit")]:
        with pytest.raises(RecordingError, match=message):
            parse_every(text)
    assert str(parse_every("0.5s")) == "0.5s" and str(parse_every("0.1km")) == "100m"


def test_a_spacing_in_metres_needs_a_pose_topic(tmp_path, corridor):
    path = write_recording(tmp_path / "route", "ros1", corridor)
    refused(RecordingError, path, TOPIC, every="2m", match="needs a pose topic")
