"""The command line on real robot recordings, without a server for the maps (``--data-dir``) and over
real gRPC for ``localize``: recordings written by ``rosbags`` / ``mcap-ros2`` from the corridor's
frames (ROS 1, ROS 2 sqlite3 and MCAP bags, bare MCAP; compressed and raw images; odometry), a
poses CSV beside an image folder, and each bad recording refused in one line with nothing written."""
from __future__ import annotations

import json

import numpy as np
import pytest

from service.config import Settings
from tests.recordings.test_export import read_back
from tests.support import shared_data
from tests.support.cli import run_cli, write_files
from tests.support.recordings import bad_recordings, read_images, write_recording
from tests.support.server import RunningServer

pytestmark = pytest.mark.timeout(600)
N = 30
CAM = "/camera/image"


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """The corridor's first N reference and query frames as recordings (2 m apart along x, odometry)."""
    tmp = tmp_path_factory.mktemp("corridor_recordings")
    refs = read_images(shared_data("corridor", "reference"), N)
    queries = read_images(shared_data("corridor", "query"), N)
    return {
        "tmp": tmp, "refs": refs, "queries": queries,
        "reference": write_recording(tmp / "reference", "ros2-sqlite3", refs, pose_topic="/odom"),
        "query": write_recording(tmp / "query", "ros1", queries, pose_topic="/odom"),
        "query_raw": write_recording(tmp / "query_raw", "mcap", queries, raw="rgb8", pose_topic="/odom",
                                     pose_kind="pose"),
        "more": write_recording(tmp / "more", "ros2-mcap", read_images(shared_data("corridor", "reference"), 10, N),
                                pose_topic="/odom"),
        "bad": bad_recordings(tmp / "bad", refs[:6]),
    }


def test_map_create_from_a_recording_has_poses_in_map_show(tmp_path, corridor, capsys):
    data = ["--data-dir", tmp_path / "data"]
    code, out, err = run_cli(capsys, "map", "create", "hall", "--reference", corridor["reference"],
                             "--image-topic", CAM, "--pose-topic", "/odom", *data)
    assert code == 0, err
    assert out == f"map hall version 1: {N} places, status created, places with poses (xyz in map)\n"
    assert f"reference (ROS 2 bag (sqlite3)): {N} of {N} frames of /camera/image, poses from /odom" in err
    code, out, _ = run_cli(capsys, "map", "show", "hall", "--json", *data)
    version = json.loads(out)["versions"][0]
    assert version["has_poses"] is True and version["poses"] == {"kind": "xyz", "frame_id": "map", "orientation": True}
    code, out, _ = run_cli(capsys, "map", "show", "hall", *data)
    assert "POSES" in out.splitlines()[1] and " xyz (map) " in out.splitlines()[2]
    # every 4 m along the odometry (frames are 2 m apart), every 0.5 s (10 frames/s): fewer places
    for every, places in (("4m", N // 2), ("0.5s", N // 5)):
        code, out, err = run_cli(capsys, "map", "create", f"hall-{every}", "--reference", corridor["reference"],
                                 "--image-topic", CAM, "--pose-topic", "/odom", "--every", every, "--quiet", *data)
        assert code == 0 and f": {places} places" in out, err
    # without a pose topic: no poses, and map show says so
    code, out, _ = run_cli(capsys, "map", "create", "plain", "--reference", corridor["reference"], "--image-topic",
                           CAM, "--quiet", *data)
    assert out == f"map plain version 1: {N} places, status created\n"
    code, out, _ = run_cli(capsys, "map", "show", "plain", "--json", *data)
    assert json.loads(out)["versions"][0]["has_poses"] is False
    assert " none " in run_cli(capsys, "map", "show", "plain", *data)[1].splitlines()[2]


def test_map_create_from_a_folder_with_a_poses_csv(tmp_path, corridor, capsys):
    folder = write_files(tmp_path / "imgs", [(f"{i:04d}.jpg", d) for i, d in enumerate(corridor["refs"][:8])])
    csv = tmp_path / "poses.csv"
    rows = [f"{i:04d}.jpg,{63.43 + i * 1e-4},{10.39}" for i in reversed(range(8))]  # any order, by image name
    csv.write_text("image,latitude,longitude\n" + "\n".join(rows) + "\n")
    data = ["--data-dir", tmp_path / "data"]
    code, out, err = run_cli(capsys, "map", "create", "geo", "--reference", folder, "--poses", csv, *data)
    assert code == 0, err
    assert out == "map geo version 1: 8 places, status created, places with poses (geo)\n"
    doc = json.loads(run_cli(capsys, "map", "show", "geo", "--json", *data)[1])
    assert doc["versions"][0]["poses"] == {"kind": "geo", "frame_id": "wgs84", "orientation": False}
    from service.store import ModelsStore

    poses = ModelsStore(tmp_path / "data").place_poses("geo", 1)
    assert poses.position[:, 0] == pytest.approx(63.43 + np.arange(8) * 1e-4)
    # a CSV that does not fit the folder, and recording flags on a folder: one line each, nothing stored
    csv.write_text("x,y\n1,2\n")
    for extra, said in (([], "1 pose rows for 8 images"), (["--image-topic", CAM], "--image-topic applies to a "
                                                                                    "recording")):
        code, out, err = run_cli(capsys, "map", "create", "geo2", "--reference", folder, "--poses", csv, *extra, *data)
        assert (code, out) == (2, "") and err.count("\n") == 1 and said in err, err
    assert not (tmp_path / "data" / "maps" / "geo2").exists()


def test_map_extend_with_a_recording(tmp_path, corridor, capsys):
    data = ["--data-dir", tmp_path / "data"]
    assert run_cli(capsys, "map", "create", "hall", "--reference", corridor["reference"], "--image-topic", CAM,
                   "--pose-topic", "/odom", "--quiet", *data)[0] == 0
    assert run_cli(capsys, "map", "train", "hall", "--techniques", "hog,sad", "--quiet", *data)[0] == 0
    code, out, err = run_cli(capsys, "map", "extend", "hall", "--reference", corridor["more"], "--image-topic", CAM,
                             "--pose-topic", "/odom", "--quiet", *data)
    assert code == 0, err
    assert f"map hall version 2: ready, {N + 10} places (v1 + 10 places)" in out
    version = json.loads(run_cli(capsys, "map", "show", "hall", "--json", *data)[1])["versions"][1]
    assert version["has_poses"] and version["n_places"] == N + 10
    # a recording without poses cannot extend a map whose places have them: one line, no version 3
    code, out, err = run_cli(capsys, "map", "extend", "hall", "--reference", corridor["more"], "--image-topic", CAM,
                             "--quiet", *data)
    assert code == 2 and err.count("\n") == 1 and "poses" in err, err
    assert [v["version"] for v in json.loads(run_cli(capsys, "map", "show", "hall", "--json", *data)[1])["versions"]] \
        == [1, 2]


@pytest.fixture(scope="module")
def served(corridor, tmp_path_factory):
    """A map trained from the reference recording (hog, sad) behind a real server."""
    data = tmp_path_factory.mktemp("served") / "data"
    from service.cli import main

    assert main(["map", "create", "hall", "--reference", str(corridor["reference"]), "--image-topic", CAM,
                 "--pose-topic", "/odom", "--quiet", "--data-dir", str(data)]) == 0
    assert main(["map", "train", "hall", "--techniques", "hog,sad", "--quiet", "--data-dir", str(data)]) == 0
    # a frame is never STALE here: answers must not depend on the shared machine's load
    with RunningServer(Settings(data_dir=data, session_ttl_s=60, max_frame_age_ms=0)) as server:
        server.key = server.create_key("robot")
        yield server


@pytest.mark.parametrize("query", ["query", "query_raw"])
def test_localize_a_recording_answers_with_poses_and_writes_the_run(served, corridor, tmp_path, capsys, query):
    out_json, run = tmp_path / "answers.json", tmp_path / "run.mcap"
    code, out, err = run_cli(capsys, "localize", "--map", "hall", "--query", corridor[query], "--image-topic", CAM,
                             "--pose-topic", "/odom", "--json", out_json, "--mcap", run, "--rate", "fast",
                             "--grpc", served.grpc_target, "--key", served.key, "--quiet")
    assert code == 0, err
    assert out.startswith(f"{N}/{N} frames answered; written to {run}\nlast answer: place ")
    assert "position error over 30 frames with poses: median" in out
    doc = json.loads(out_json.read_text())
    assert len(doc["frames"]) == N
    for i, frame in enumerate(doc["frames"]):
        assert frame["pose"]["frame_id"] == "map"
        assert frame["pose"]["position"]["x"] == pytest.approx(2.0 * frame["place_index"])  # place i is 2i m along x
        assert frame["query_pose"]["position"]["x"] == pytest.approx(2.0 * i)
    assert doc["position_error"]["frames"] == N and doc["position_error"]["within_5m"] >= 0.5
    got = read_back(run)
    assert [m.pose.position.x for _, m in got["/vprloc/match/pose"]] == \
        [f["pose"]["position"]["x"] for f in doc["frames"]]
    assert len(got["/vprloc/query/image"]) == N


def test_localize_at_the_recorded_rate(served, corridor, tmp_path, capsys):
    short = write_recording(tmp_path / "short", "ros2-sqlite3", corridor["queries"][:5], fps=20.0)
    code, out, err = run_cli(capsys, "localize", "--map", "hall", "--query", short, "--image-topic", CAM,
                             "--json", tmp_path / "a.json", "--grpc", served.grpc_target, "--key", served.key)
    assert code == 0, err
    assert "at the recorded rate" in err and out.startswith("5/5 frames answered")
    frames = json.loads((tmp_path / "a.json").read_text())["frames"]
    assert [f["stamp_ns"] for f in frames] == sorted(f["stamp_ns"] for f in frames)
    assert all("pose" in f and f["pose"] is not None for f in frames)  # the map's places have poses


def test_eval_two_recordings_reports_the_error_in_metres(corridor, tmp_path, capsys):
    out_json = tmp_path / "eval.json"
    code, out, err = run_cli(capsys, "eval", "--reference", corridor["reference"], "--query", corridor["query"],
                             "--image-topic", CAM, "--pose-topic", "/odom", "--methods", "hog,sad,sic(hog)",
                             "--json", out_json, "--quiet")
    assert code == 0, err
    header = out.splitlines()[0].split()
    assert header[:8] == ["method", "R@1", "R@5", "R@10", "median", "m", "<=5m", "<=10m"]
    doc = json.loads(out_json.read_text())
    assert doc["dataset"]["ground_truth"] == "places within 25 m of the query's pose"
    for method in ("hog", "sad", "sic(hog)"):
        res = doc["methods"][method]
        assert set(res) >= {"position_error_median_m", "within_5m", "within_10m", "within_25m", "recall_at_1"}
        assert 0 <= res["within_5m"] <= res["within_10m"] <= res["within_25m"] <= 1
    # within 25 m is the ground truth here, so it is R@1
    assert doc["methods"]["hog"]["within_25m"] == pytest.approx(doc["methods"]["hog"]["recall_at_1"])
    row = next(line for line in out.splitlines() if line.startswith("hog "))
    assert f"{doc['methods']['hog']['position_error_median_m']:.1f}" in row
    # an explicit tolerance instead of the poses' radius; the error in metres is still reported
    code, out, err = run_cli(capsys, "eval", "--reference", corridor["reference"], "--query", corridor["query_raw"],
                             "--image-topic", CAM, "--pose-topic", "/odom", "--methods", "hog", "--tolerance", "2",
                             "--json", out_json, "--quiet")
    assert code == 0, err
    assert json.loads(out_json.read_text())["methods"]["hog"]["position_error_median_m"] is not None


BAD_VERBS = {
    "map create": lambda rec, topic, tmp: ["map", "create", "bad", "--reference", rec, "--image-topic", topic,
                                           "--data-dir", tmp / "data"],
    "eval": lambda rec, topic, tmp: ["eval", "--reference", rec, "--query", rec, "--image-topic", topic,
                                     "--methods", "hog", "--tolerance", "1", "--json", tmp / "out.json"],
}


@pytest.mark.parametrize("verb", sorted(BAD_VERBS))
@pytest.mark.parametrize("kind", ["truncated", "unknown topic", "unsupported encoding", "topic without images",
                                  "out of order", "huge image"])
def test_each_bad_recording_is_one_line_and_nothing_is_written(corridor, tmp_path, capsys, verb, kind):
    path, topic, said = corridor["bad"][kind]
    code, out, err = run_cli(capsys, *BAD_VERBS[verb](path, topic, tmp_path), "--quiet")
    assert (code, out) == (2, "")
    assert err.count("\n") == 1 and err.startswith("vprloc: error: ") and said in err, err
    assert not (tmp_path / "out.json").exists()
    assert not (tmp_path / "data" / "maps" / "bad").exists()


@pytest.mark.parametrize("kind", ["truncated", "unsupported encoding", "out of order", "huge image"])
def test_localize_stops_at_a_bad_recording_and_writes_nothing(served, corridor, tmp_path, capsys, kind):
    path, topic, said = corridor["bad"][kind]
    code, out, err = run_cli(capsys, "localize", "--map", "hall", "--query", path, "--image-topic", topic,
                             "--json", tmp_path / "a.json", "--mcap", tmp_path / "run.mcap", "--rate", "fast",
                             "--grpc", served.grpc_target, "--key", served.key, "--quiet")
    assert (code, out) == (2, "")
    assert err.count("\n") == 1 and said in err, err
    assert list(tmp_path.iterdir()) == []  # no answers file, no run file (not even a temporary one)


def test_usage_lines(corridor, tmp_path, capsys):
    """A recording without --image-topic names its image topics; a non-recording file is refused by content."""
    code, _, err = run_cli(capsys, "map", "create", "m", "--reference", corridor["reference"],
                           "--data-dir", tmp_path / "data")
    assert code == 2 and "is a recording: give its camera topic with --image-topic T (its image topics: " \
        "/camera/image)" in err
    fake = tmp_path / "notes.mcap"
    fake.write_text("hello")
    code, _, err = run_cli(capsys, "eval", "--reference", fake, "--query", fake, "--image-topic", CAM,
                           "--methods", "hog", "--tolerance", "1", "--quiet")
    assert code == 2 and "notes.mcap: not a recording" in err and err.count("\n") == 1
    with pytest.raises(SystemExit) as stopped:  # argparse's one line
        run_cli(capsys, "eval", "--reference", corridor["reference"], "--query", corridor["query"],
                "--image-topic", CAM, "--methods", "hog", "--quiet")
    assert stopped.value.code == 2
    assert "eval needs --tolerance K or --ground-truth FILE (or the poses of both traversals" in capsys.readouterr().err
