"""The command line's recordings through a real server's HTTP API (``--http``): a recording uploaded for
``map create`` and ``map extend`` (a ROS 2 bag folder as its files, a ROS 1 bag, a bare MCAP), read on the
server with the image uploads' limits, ``map show`` saying the places have poses, ``eval --http`` on an
uploaded recording with the error in metres, and each bad recording one line with nothing stored."""
from __future__ import annotations

import json

import httpx
import pytest

from tests.support import shared_data
from tests.support.api import api_server, module_api_server
from tests.support.cli import run_cli, write_files
from tests.support.recordings import bad_recordings, read_images, write_recording

pytestmark = pytest.mark.timeout(600)
N = 30
CAM = "/camera/image"


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("http_recordings")
    refs = read_images(shared_data("corridor", "reference"), N)
    queries = read_images(shared_data("corridor", "query"), N)
    return {
        "reference": write_recording(tmp / "reference", "ros2-sqlite3", refs, pose_topic="/odom"),
        "more": write_recording(tmp / "more", "ros1", read_images(shared_data("corridor", "reference"), 10, N),
                                raw="mono8", pose_topic="/odom"),
        "query": write_recording(tmp / "query", "mcap", queries, pose_topic="/odom", pose_kind="pose"),
        "bad": bad_recordings(tmp / "bad", refs[:6]),
    }


def test_map_create_extend_and_eval_through_the_api(recordings, tmp_path, sqlite_url, monkeypatch, capsys):
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        remote = ["--http", server.http_url, "--key", server.create_key("operator")]
        code, out, err = run_cli(capsys, "map", "create", "hall", "--reference", recordings["reference"],
                                 "--image-topic", CAM, "--pose-topic", "/odom", *remote)
        assert code == 0, err
        assert out == f"map hall version 1: {N} places, status created, places with poses (xyz in map)\n"
        doc = json.loads(run_cli(capsys, "map", "show", "hall", "--json", *remote)[1])
        assert doc["versions"][0]["has_poses"] is True
        assert doc["versions"][0]["description"] == "reference (ROS 2 bag (sqlite3)), /camera/image"
        assert " xyz (map) " in run_cli(capsys, "map", "show", "hall", *remote)[1].splitlines()[2]
        assert run_cli(capsys, "map", "train", "hall", "--techniques", "hog,sad", "--wait", "--quiet", *remote)[0] == 0
        # the same places as a local map create of the same recording
        assert run_cli(capsys, "map", "create", "hall", "--reference", recordings["reference"], "--image-topic", CAM,
                       "--pose-topic", "/odom", "--quiet", "--data-dir", tmp_path / "local")[0] == 0
        from service.store import ModelsStore

        served, local = ModelsStore(tmp_path / "data"), ModelsStore(tmp_path / "local")
        assert served.place_names("hall", 1) == local.place_names("hall", 1)
        assert (served.place_poses("hall", 1).position == local.place_poses("hall", 1).position).all()

        code, out, err = run_cli(capsys, "map", "extend", "hall", "--reference", recordings["more"], "--image-topic",
                                 CAM, "--pose-topic", "/odom", "--wait", "--quiet", *remote)
        assert code == 0, err
        assert f"map hall version 2: {N + 10} places (v1 + 10 places)" in out and "succeeded" in out
        v2 = json.loads(run_cli(capsys, "map", "show", "hall", "--json", *remote)[1])["versions"][1]
        assert (v2["status"], v2["n_places"], v2["has_poses"]) == ("ready", N + 10, True)

        out_json = tmp_path / "eval.json"
        code, out, err = run_cli(capsys, "eval", "--map", "hall", "--map-version", "1", "--query", recordings["query"],
                                 "--image-topic", CAM, "--pose-topic", "/odom", "--methods", "hog,sic(hog)",
                                 "--json", out_json, "--quiet", *remote)
        assert code == 0, err
        assert out.splitlines()[0].split()[:8] == ["method", "R@1", "R@5", "R@10", "median", "m", "<=5m", "<=10m"]
        doc = json.loads(out_json.read_text())
        assert doc["dataset"]["query_poses"] == {"kind": "xyz", "frame_id": "map", "orientation": True, "n": N}
        for method in ("hog", "sic(hog)"):
            assert doc["methods"][method]["position_error_median_m"] is not None
            assert doc["methods"][method]["within_25m"] == pytest.approx(doc["methods"][method]["recall_at_1"])
        # the local door on the same recordings gives the same matches
        local_json = tmp_path / "local.json"
        assert run_cli(capsys, "eval", "--reference", recordings["reference"], "--query", recordings["query"],
                       "--image-topic", CAM, "--pose-topic", "/odom", "--methods", "hog,sic(hog)", "--json",
                       local_json, "--quiet")[0] == 0
        local_doc = json.loads(local_json.read_text())
        for method in ("hog", "sic(hog)"):
            assert doc["methods"][method]["per_query"]["match"] == local_doc["methods"][method]["per_query"]["match"]
            assert doc["methods"][method]["within_5m"] == local_doc["methods"][method]["within_5m"]
        # a folder of images with a poses CSV, uploaded
        folder = write_files(tmp_path / "imgs", [(f"{i:04d}.jpg", d) for i, d in
                                                 enumerate(read_images(shared_data("corridor", "reference"), 5))])
        (tmp_path / "poses.csv").write_text("x,y,yaw\n" + "".join(f"{i * 3.0},1.5,0.1\n" for i in range(5)))
        code, out, err = run_cli(capsys, "map", "create", "lab", "--reference", folder, "--poses",
                                 tmp_path / "poses.csv", *remote)
        assert code == 0, err
        assert out == "map lab version 1: 5 places, status created, places with poses (xyz)\n"
        got = httpx.get(f"{server.http_url}/api/v1/maps/lab/versions/1/poses",
                        headers={"authorization": f"Bearer {remote[3]}"}).json()
        assert [row[0] for row in got["position"]] == [0.0, 3.0, 6.0, 9.0, 12.0] and len(got["orientation"]) == 5


@pytest.fixture(scope="module")
def refusing(tmp_path_factory):
    """One server for the refusals below: none of them may store anything, so each sees an empty store
    (and checks it stayed so)."""
    with module_api_server(tmp_path_factory.mktemp("refusing")) as server:
        yield server


@pytest.mark.parametrize("kind", ["truncated", "unknown topic", "unsupported encoding", "topic without images",
                                  "out of order", "huge image"])
def test_each_bad_recording_through_the_api_is_one_line_and_nothing_is_stored(recordings, refusing, capsys, kind):
    path, topic, said = recordings["bad"][kind]
    server = refusing
    key = server.create_key("operator")
    remote = ["--http", server.http_url, "--key", key]
    code, out, err = run_cli(capsys, "map", "create", "bad", "--reference", path, "--image-topic", topic, *remote)
    status = 413 if kind == "huge image" else 400
    assert (code, out) == (2, "")
    assert err.count("\n") == 1 and err.startswith(f"vprloc: error: HTTP {status}: ") and said in err, err
    assert "/tmp" not in err  # the server's scratch folders are not shown
    listed = httpx.get(f"{server.http_url}/api/v1/maps", headers={"authorization": f"Bearer {key}"}).json()
    assert listed["maps"] == []
    assert not (server.settings.data_dir / "maps" / "bad").exists()


def test_api_refuses_mixed_or_incomplete_recording_uploads(recordings, refusing):
    server = refusing
    headers = {"authorization": f"Bearer {server.create_key('operator')}"}
    bag = recordings["more"]
    url = f"{server.http_url}/api/v1/maps/m/versions"
    part = ("recording", (bag.name, bag.read_bytes(), "application/octet-stream"))
    cases = [
        ({}, [part], "a recording needs its image_topic"),
        ({"image_topic": CAM}, [part, ("files", ("a.png", b"x", "image/png"))], "either images"),
        ({"image_topic": CAM}, [part, ("recording", ("b.bag", b"x", "application/octet-stream"))],
         "metadata.yaml is missing"),
        ({"pose_topic": "/odom"}, [("files", ("a.png", b"x", "image/png"))], "apply to a recording upload"),
        ({"image_topic": CAM, "every": "fast"}, [part], "give a spacing with its unit"),
    ]
    for data, files, said in cases:
        r = httpx.post(url, data=data, files=files, headers=headers, timeout=60)
        assert r.status_code == 400 and said in r.json()["detail"], (said, r.text)
    assert httpx.get(f"{server.http_url}/api/v1/maps", headers=headers).json()["maps"] == []
