"""An evaluation job whose queries are a recording with poses, against a map made from a recording with
poses: the position error in metres beside R@1 and the AUCs, the ground truth from the poses."""
from __future__ import annotations

import json

import numpy as np
import pytest

from service.jobs import tasks
from service.recordings import read_recording
from service.store import ModelsStore
from service.vpr.poses import PosesError
from service.vpr.position_error import ground_truth_from_poses, position_error_summary
from tests.support import shared_data
from tests.support.recordings import read_images, write_recording

N = 40


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("eval")
    refs = read_images(shared_data("corridor", "reference"), N)
    queries = read_images(shared_data("corridor", "query"), N)
    reference = read_recording(write_recording(tmp / "ref", "ros1", refs, raw="bgr8", pose_topic="/odom"),
                               "/camera/image", "/odom")
    query_path = write_recording(tmp / "qry", "mcap", queries, pose_topic="/gps_like", pose_kind="pose")
    store = ModelsStore(tmp / "store")
    info = store.create_version("corridor", reference.images(), place_names=reference.place_names(),
                                poses=reference.poses)
    store.train_version("corridor", info.version, techniques=("hog",))
    plain = store.create_version("plain", reference.images())
    store.train_version("plain", plain.version, techniques=("hog",))
    return tmp, store, reference, query_path


def params(tmp, **extra):
    return {"map": "corridor", "version": 1, "methods": ["hog", "sad", "sic(hog)"], "seed": 0,
            "output_dir": str(tmp / "out"), **extra}


def test_a_recording_as_queries_reports_metres_beside_recall(setup, tmp_path):
    tmp, store, reference, query_path = setup
    recording = {"path": str(query_path), "image_topic": "/camera/image", "pose_topic": "/gps_like"}
    doc = tasks.evaluate(store, params(tmp_path, query_recording=recording, ground_truth_radius_m=5.0),
                         lambda *a: None)
    query = read_recording(query_path, "/camera/image", "/gps_like")
    assert doc["dataset"]["n_queries"] == N and doc["dataset"]["query"] == "qry.mcap:/camera/image"
    assert doc["dataset"]["query_poses"]["kind"] == "xyz"
    gt = ground_truth_from_poses(reference.poses, query.poses, 5.0)  # 2 m apart: the +-2 neighbours
    for name, result in doc["methods"].items():
        matches = result["per_query"]["match"]
        assert {k: result[k] for k in ("position_error_median_m", "within_5m", "within_10m", "within_25m")} == \
            position_error_summary(reference.poses, matches, query.poses), name
        correct = gt.correct_mask(np.asarray(matches)[:, None])[:, 0]
        assert result["recall_at_1"] == pytest.approx(correct.mean()), name
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    assert saved["methods"]["hog"]["within_25m"] == doc["methods"]["hog"]["within_25m"]


def test_query_poses_with_a_folder_of_images(setup, tmp_path):
    tmp, store, reference, query_path = setup
    query = read_recording(query_path, "/camera/image", "/gps_like")
    folder = tmp_path / "queries"
    folder.mkdir()
    for frame in query.frames:
        (folder / frame.filename).write_bytes(frame.data)
    doc = tasks.evaluate(store, params(tmp_path, queries_dir=str(folder), tolerance=2,
                                       query_poses=query.poses.to_json()), lambda *a: None)
    assert doc["methods"]["hog"]["position_error_median_m"] is not None
    plain = tasks.evaluate(store, params(tmp_path, queries_dir=str(folder), tolerance=2), lambda *a: None)
    assert "position_error_median_m" not in plain["methods"]["hog"] and "query_poses" not in plain["dataset"]


def test_query_poses_against_a_map_without_poses_are_refused(setup, tmp_path):
    tmp, store, _, query_path = setup
    recording = {"path": str(query_path), "image_topic": "/camera/image", "pose_topic": "/gps_like"}
    with pytest.raises(PosesError, match="'plain' v1 has no poses"):
        tasks.evaluate(store, params(tmp_path, map="plain", query_recording=recording), lambda *a: None)
    without = {"path": str(query_path), "image_topic": "/camera/image"}
    with pytest.raises(PosesError, match="needs the poses"):
        tasks.evaluate(store, params(tmp_path, query_recording=without, ground_truth_radius_m=5.0), lambda *a: None)
