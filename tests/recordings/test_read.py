"""Reading real recordings (ROS 1 bag, ROS 2 sqlite3 and MCAP bags, bare MCAP) written by the real writers
from the corridor's JPEGs and Nordland's PNGs: raw and compressed images, with and without poses,
subsampled in time and in distance."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from service.recordings import list_topics, read_recording
from service.recordings.image_messages import Limits, image_array
from service.vpr.images import decode_image
from tests.support.recordings import (
    EARTH_RADIUS_M,
    FORMATS,
    GEO_ORIGIN,
    START_NS,
    _Messages,
    read_images,
    typestore_for,
    write_recording,
)

TOPIC = "/camera/image"


@pytest.fixture(scope="module")
def corridor(request):
    from tests.support import shared_data

    return read_images(shared_data("corridor", "reference"), 12)


@pytest.fixture(scope="module")
def nordland(request):
    from tests.support import shared_data

    return read_images(shared_data("nordland", "summer"), 12, start=100)


@pytest.mark.parametrize("fmt", FORMATS)
def test_compressed_frames_come_back_byte_for_byte(tmp_path, corridor, fmt):
    path = write_recording(tmp_path / "route", fmt, corridor)
    rec = read_recording(path, TOPIC)
    assert [f.data for f in rec.frames] == corridor
    assert [f.index for f in rec.frames] == list(range(12)) and rec.poses is None
    assert rec.frames[3].stamp_ns == START_NS + 300_000_000 and rec.stats.clock == "header"
    assert rec.images()[0] == ("000000.jpg", corridor[0])
    assert rec.place_names()[1] == "000001_1700000000.100s"
    assert len(set(rec.place_names())) == 12


@pytest.mark.parametrize("fmt", FORMATS)
def test_raw_frames_with_odometry_decode_to_the_same_pixels_and_poses(tmp_path, nordland, fmt):
    path = write_recording(tmp_path / "route", fmt, nordland, raw="rgb8", pose_topic="/odom", spacing=2.0)
    rec = read_recording(path, TOPIC, "/odom")
    for frame, original in zip(rec.frames, nordland, strict=True):
        assert frame.filename.endswith(".png")
        np.testing.assert_array_equal(decode_image(frame.data), decode_image(original))
    assert rec.poses is not None and rec.poses.frame_id == "map" and rec.poses.has_orientation
    np.testing.assert_allclose(rec.poses.position[:, 0], np.arange(12) * 2.0, atol=1e-9)
    yaw = 2 * np.arctan2(rec.poses.orientation[:, 2], rec.poses.orientation[:, 3])
    np.testing.assert_allclose(yaw, 0.01 * np.arange(12) * 2.0, atol=1e-9)  # slerp of a steady turn
    assert rec.frames[5].pose["position"]["x"] == pytest.approx(10.0)
    assert rec.summary()["poses"] == {"kind": "xyz", "frame_id": "map", "orientation": True, "n": 12}


@pytest.mark.parametrize("fmt, kind", [("ros1", "pose"), ("ros2-sqlite3", "pose_cov"), ("mcap", "navsat"),
                                       ("ros2-mcap", "navsat")])
def test_every_pose_message_type(tmp_path, corridor, fmt, kind):
    path = write_recording(tmp_path / "route", fmt, corridor, pose_topic="/pose", pose_kind=kind, spacing=3.0)
    rec = read_recording(path, TOPIC, "/pose")
    if kind == "navsat":
        assert rec.poses.kind == "geo" and rec.poses.frame_id == "wgs84"
        expected = GEO_ORIGIN[0] + np.degrees(np.arange(12) * 3.0 / EARTH_RADIUS_M)
        np.testing.assert_allclose(rec.poses.position[:, 0], expected, rtol=0, atol=1e-12)
        assert rec.frames[2].pose["longitude"] == pytest.approx(GEO_ORIGIN[1])
    else:
        np.testing.assert_allclose(rec.poses.position[:, 0], np.arange(12) * 3.0, atol=1e-9)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8", "mono16"])
def test_raw_encodings_end_to_end(tmp_path, corridor, encoding):
    path = write_recording(tmp_path / "route", "ros2-sqlite3", corridor[:3], raw=encoding)
    rec = read_recording(path, TOPIC)
    original = cv2.imdecode(np.frombuffer(corridor[1], np.uint8), cv2.IMREAD_COLOR)
    expected = original if encoding in ("rgb8", "bgr8") else cv2.cvtColor(original, cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(decode_image(rec.frames[1].data), expected)


def _message(encoding: str, pixels: np.ndarray, bigendian: int = 0):
    return _Messages(typestore_for("ros2-sqlite3")).raw(0.0, pixels, encoding, bigendian=bigendian)


def test_bayer_yuv_and_16_bit_conversions_match_opencv():
    rng = np.random.default_rng(0)
    mosaic = rng.integers(0, 256, (16, 24), dtype=np.uint8)
    out = image_array(_message("bayer_rggb8", mosaic), "sensor_msgs/msg/Image", "m", Limits())
    np.testing.assert_array_equal(out, cv2.cvtColor(mosaic, cv2.COLOR_BayerBG2BGR))
    uyvy = rng.integers(0, 256, (16, 24, 2), dtype=np.uint8)
    out = image_array(_message("yuv422", uyvy), "sensor_msgs/msg/Image", "m", Limits())
    np.testing.assert_array_equal(out, cv2.cvtColor(uyvy, cv2.COLOR_YUV2BGR_UYVY))
    wide = rng.integers(0, 65536, (16, 24, 3), dtype=np.uint16)
    out = image_array(_message("rgb16", wide.astype(">u2"), bigendian=1), "sensor_msgs/msg/Image", "m", Limits())
    np.testing.assert_array_equal(out, cv2.cvtColor((wide >> 8).astype(np.uint8), cv2.COLOR_RGB2BGR))


def test_a_padded_row_step_is_honoured():
    pixels = np.arange(16 * 20, dtype=np.uint8).reshape(16, 20) % 251
    padded = np.zeros((16, 32), dtype=np.uint8)
    padded[:, :20] = pixels
    msg = _message("mono8", padded)
    msg.width = 20
    np.testing.assert_array_equal(image_array(msg, "sensor_msgs/msg/Image", "m", Limits()), pixels)


@pytest.mark.parametrize("every, kept", [("0.3s", [0, 3, 6, 9]), ("500ms", [0, 5, 10]), ("4m", [0, 2, 4, 6, 8, 10]),
                                         ("5m", [0, 3, 6, 9]), (None, list(range(12)))])
def test_subsampling_in_time_and_distance(tmp_path, corridor, every, kept):
    path = write_recording(tmp_path / "route", "mcap", corridor, pose_topic="/odom", spacing=2.0)
    rec = read_recording(path, TOPIC, "/odom", every=every)
    assert [f.index for f in rec.frames] == kept
    assert len(rec.poses) == len(kept) and rec.stats.messages == 12
    if every and every.endswith("m"):
        assert np.diff(rec.poses.position[:, 0]).min() >= float(every[:-1]) - 1e-9


def test_without_header_stamps_the_log_time_is_the_clock(tmp_path, corridor):
    path = write_recording(tmp_path / "route", "ros1", corridor, pose_topic="/odom", header_stamps=False)
    rec = read_recording(path, TOPIC, "/odom")
    assert rec.stats.clock == "log" and rec.frames[4].stamp_ns == START_NS + 400_000_000
    np.testing.assert_allclose(rec.poses.position[:, 0], np.arange(12) * 2.0, atol=1e-9)


def test_frames_outside_the_poses_time_span_are_left_out_and_counted(tmp_path, corridor):
    # poses cover 0.25 s .. 0.85 s: frames 3..8 (0.3 .. 0.8 s)
    path = write_recording(tmp_path / "route", "ros2-mcap", corridor, pose_topic="/odom", pose_span=(0.25, 0.85))
    rec = read_recording(path, TOPIC, "/odom")
    assert [f.index for f in rec.frames] == [3, 4, 5, 6, 7, 8]
    assert rec.stats.without_pose == 6 and rec.summary()["without_pose"] == 6


def test_the_topics_of_a_recording(tmp_path, corridor):
    path = write_recording(tmp_path / "route", "ros1", corridor[:2], pose_topic="/gps", pose_kind="navsat")
    topics = list_topics(path)
    assert {t.name: (t.msgtype, t.count) for t in topics.values()} == {  # fixes at 20 Hz, -0.025 .. 0.125 s
        TOPIC: ("sensor_msgs/msg/CompressedImage", 2), "/gps": ("sensor_msgs/msg/NavSatFix", 4)}


def test_a_pose_topic_without_a_usable_orientation_keeps_positions():
    # all-zero quaternions (only the position filled in, as many GPS-to-pose converters do)
    from service.recordings.pose_messages import PoseTrack

    track = PoseTrack("/p", [1, 2], [1, 2], [(0, 0, 0), (1, 0, 0)], [(0, 0, 0, 0), (0, 0, 0, 0)], frame_id="map")
    _, poses = track.poses_at_times("x", use_header=True)
    assert poses.orientation is None and math.isclose(poses.position[1, 0], 1.0)
