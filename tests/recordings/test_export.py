"""A localization run written as MCAP with Foxglove's schemas, read back with the mcap reader."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.reader import make_reader

from service.recordings import RunWriter
from service.recordings import export as ex
from service.vpr.images import decode_image
from tests.support.recordings import read_images

CLASSES = {"foxglove.CompressedImage": CompressedImage, "foxglove.PoseInFrame": PoseInFrame,
           "foxglove.LocationFix": LocationFix}


def read_back(path) -> dict[str, list]:
    """topic -> [(log_time, decoded message)], decoding by each channel's schema."""
    out: dict[str, list] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema" and json.loads(schema.data)["title"] == "vprloc.Match"
                decoded = json.loads(message.data)
            else:
                assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
                decoded = CLASSES[schema.name].FromString(message.data)
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert summary is not None and summary.statistics.message_count == sum(len(v) for v in out.values())
    out["_metadata"] = [metadata]
    return out


def xyz(x: float, reliable: bool, seq: int) -> dict:
    return {"seq": seq, "place_index": seq * 2, "place_name": f"p{seq}", "technique": "hog", "confidence": 0.5 + seq,
            "reliable": reliable, "active": ["hog", "sad"], "reselected": False, "latency_ms": 3.0,
            "pose": {"frame_id": "map", "position": {"x": x, "y": 1.0, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


@pytest.fixture
def corridor():
    from tests.support import shared_data

    return read_images(shared_data("corridor", "query"), 3)


def test_a_run_reads_back_topic_by_topic(tmp_path, corridor):
    path = tmp_path / "run.mcap"
    answers = [xyz(4.0, True, 1), xyz(8.0, False, 2), {"seq": 3, "error": "INVALID_IMAGE", "message": "bad frame"}]
    truth = [{"frame_id": "map", "position": {"x": 4.5, "y": 0.0, "z": 0.0}}, None, None]
    gray = cv2.cvtColor(decode_image(corridor[2]), cv2.COLOR_BGR2GRAY)
    images = [corridor[0], corridor[1], gray]  # the third as a numpy frame: written as PNG
    with RunWriter(path, map_name="corridor", map_version=3) as run:
        for i, (image, answer, pose) in enumerate(zip(images, answers, truth, strict=True)):
            run.write(1_000 + i, image, answer, pose)
    assert not list(tmp_path.glob(".*tmp"))  # the staging file is renamed, not left behind
    got = read_back(path)
    assert got["_metadata"] == [{"vprloc": {"map": "corridor", "map_version": "3"}}]
    frames = got[ex.IMAGE_TOPIC]
    assert [t for t, _ in frames] == [1000, 1001, 1002]
    assert frames[0][1].data == corridor[0] and frames[0][1].format == "jpeg" and frames[0][1].frame_id == "camera"
    assert frames[2][1].format == "png"
    np.testing.assert_array_equal(decode_image(frames[2][1].data), gray)
    assert frames[1][1].timestamp.ToNanoseconds() == 1001
    matches = [m for _, m in got[ex.MATCH_TOPIC]]
    assert [m["technique"] for m in matches[:2]] == ["hog", "hog"] and matches[1]["confidence"] == 2.5
    assert matches[2] == {"seq": 3, "error": "INVALID_IMAGE", "message": "bad frame", "map": "corridor",
                          "map_version": 3}
    poses = [m for _, m in got[ex.MATCH_POSE]]
    assert [(p.pose.position.x, p.frame_id) for p in poses] == [(4.0, "map"), (8.0, "map")]
    # the estimate holds the last reliable match (frame 1) through the unreliable frame 2 and the error
    estimate = [(t, m.pose.position.x) for t, m in got[ex.ESTIMATE_POSE]]
    assert estimate == [(1000, 4.0), (1001, 4.0), (1002, 4.0)]
    assert [m.pose.position.x for _, m in got[ex.QUERY_POSE]] == [4.5]
    assert got[ex.QUERY_POSE][0][1].pose.orientation.w == 1.0  # no orientation: identity


def test_geographic_poses_are_location_fixes(tmp_path):
    path = tmp_path / "gps.mcap"
    fix = {"frame_id": "wgs84", "latitude": 63.43, "longitude": 10.39, "altitude": 12.0}
    with RunWriter(path) as run:
        run.write(5, None, {"seq": 1, "place_index": 0, "technique": "sad", "confidence": 1.0, "reliable": True,
                            "pose": fix})
    got = read_back(path)
    assert ex.IMAGE_TOPIC not in got
    (t, match_fix), = got[ex.MATCH_FIX]
    assert (t, match_fix.latitude, match_fix.longitude, match_fix.altitude) == (5, 63.43, 10.39, 12.0)
    assert got[ex.ESTIMATE_FIX][0][1].latitude == 63.43


def test_a_failed_run_leaves_no_file(tmp_path, corridor):
    path = tmp_path / "run.mcap"
    with pytest.raises(RuntimeError):
        with RunWriter(path) as run:
            run.write(1, corridor[0], xyz(1.0, True, 1))
            raise RuntimeError("the server went away")
    assert list(tmp_path.iterdir()) == []
