"""The HTTP API end to end over loopback, on SQLite and PostgreSQL: maps, training, evaluation, auth.

Every test runs a real server (HTTP + gRPC + the embedded executor with spawned worker processes)
on a tiny synthetic route; nothing of ours is mocked.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from sqlalchemy import select

from service.client import LocalizationClient
from service.db.models import Job, Map, MapVersion
from service.vpr.evaluation import run_live
from service.vpr.metrics import GroundTruth
from tests.support.api import FAST, api_server, as_parts, client, route, train, upload, wait_job

pytestmark = pytest.mark.timeout(600)

METHODS = ["region_drosonet", "hog", "music(region_drosonet,hog,sad)"]


@pytest.fixture
def server(tmp_path, database_url, monkeypatch):
    monkeypatch.setenv("VPRLOC_DATASET_ROOTS", str(tmp_path / "datasets"))  # admins' query_path folders
    with api_server(tmp_path / "data", database_url, monkeypatch) as srv:
        yield srv


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_upload_train_evaluate_equals_run_live(server):
    """Through HTTP only: upload, train (progress moves), evaluate; the numbers are run_live's.

    On SQLite only: the numbers and the progress do not depend on the database. On PostgreSQL the same
    server trains through its executor and reports (test_cancel_a_running_training_within_seconds below, a
    whole hog training included), runs an evaluation job (test_auth_missing_wrong_key_and_scopes) and
    mirrors a training into the database (tests/ops/test_ops.py)."""
    ref_files, query_files, refs, queries = route(20)
    http = client(server, "operator")
    created = upload(http, "route", ref_files)
    assert (created["version"], created["status"], created["n_places"]) == (1, "created", 20)

    job = train(http, "route", techniques=("region_drosonet", "hog"), seed=0)
    assert job["status"] == "queued" and job["map"] == "route" and job["version"] == 1
    done, seen = wait_job(http, job["id"])
    assert done["status"] == "succeeded", done
    fractions = [s["progress"] for s in seen if s["status"] == "running"]
    assert any(0 < f < 1 for f in fractions), "progress never moved between 0 and 1"
    assert fractions == sorted(fractions), "progress went backwards"
    assert done["progress"] == 1 and done["run_seconds"] > 0 and "epoch" in done["log_tail"]
    version = http.get("/api/v1/maps/route/versions/1").json()
    assert version["status"] == "ready" and set(version["techniques"]) == {"region_drosonet", "hog"}
    with server.ctx.db() as db:  # the DB mirrors the store
        row = db.scalars(select(MapVersion).join(Map).where(Map.name == "route")).one()
        assert row.status.value == "ready" and row.n_places == 20 and sorted(row.techniques) == ["hog", "region_drosonet"]

    response = http.post("/api/v1/evaluations", data={"map": "route", "methods": ",".join(METHODS), "tolerance": "1",
                                                      "seed": "0"}, files=as_parts(query_files))
    assert response.status_code == 202, response.text
    job_id = response.json()["job"]["id"]
    done, _ = wait_job(http, job_id)
    assert done["status"] == "succeeded", done
    evaluation = http.get(f"/api/v1/evaluations/{job_id}").json()
    results = evaluation["results"]
    assert set(results["methods"]) == set(METHODS)

    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    expected, _ = run_live(METHODS, refs, queries, gt, seed=0, technique_params=FAST)
    for name, res in expected.items():
        got = results["methods"][name]
        want = res.to_dict(per_query=True)
        assert got["per_query"]["match"] == want["per_query"]["match"], name
        for metric in ("auc_vprbench", "auc", "pmr", "r_at_100p", "ep", "recall_at_1", "recall_at_5", "recall_at_10"):
            assert got[metric] == pytest.approx(want[metric], abs=1e-9), (name, metric)
        np.testing.assert_allclose(got["per_query"]["confidence"], want["per_query"]["confidence"], rtol=1e-5)

    for plot in ("pr", "selection"):
        png = http.get(evaluation["plots"][plot])
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG"), plot

    # a robot localizes on the freshly trained map over gRPC; the API lists its live session
    with LocalizationClient(server.grpc_target, server.create_key("robot")) as robot:
        with robot.session("robot-7", "route", reset=True) as session:
            answers = [session.localize(frame) for _, frame in query_files[:3]]
            listed = http.get("/api/v1/sessions").json()["sessions"]
    assert [(s["robot_id"], s["map_id"], s["map_version"], s["frames"]) for s in listed] == [("robot-7", "route", 1, 3)]
    assert listed[0]["active"] and set(listed[0]["active"]) <= set(listed[0]["techniques"])
    assert [r["place_index"] for r in listed[0]["recent"]] == [a["place_index"] for a in answers]
    assert http.get("/api/v1/health/maps").json()["maps"]["route"]["ready"]


def test_maps_list_read_delete_and_place_names(server):
    ref_files, _, _, _ = route(8)
    http = client(server, "operator")
    names = [f"stop {i}" for i in range(8)]
    response = http.post("/api/v1/maps/line/versions", files=as_parts(list(reversed(ref_files))),
                         data={"place_names": json.dumps(names), "description": "test line"})
    assert response.status_code == 201, response.text
    assert server.ctx.store.place_names("line", 1) == names
    stored = [p.read_bytes() for p in server.ctx.store.reference_paths("line", 1)]
    assert stored == [data for _, data in ref_files], "references are stored in filename order"
    upload(http, "line", ref_files)
    listed = http.get("/api/v1/maps").json()["maps"]
    assert [(m["name"], [v["version"] for v in m["versions"]], m["ready_version"]) for m in listed] == [("line", [1, 2], None)]
    assert http.delete("/api/v1/maps/line/versions/1").status_code == 204
    assert http.get("/api/v1/maps/line/versions/1").status_code == 404
    with server.ctx.db() as db:
        assert [v.version for v in db.scalars(select(MapVersion))] == [2]
    assert http.delete("/api/v1/maps/line").status_code == 204
    assert http.get("/api/v1/maps/line").status_code == 404
    with server.ctx.db() as db:
        assert db.scalars(select(Map)).all() == []
    assert http.get("/api/v1/sessions").json() == {"sessions": []}


def version_error(http, name: str, version: int = 1) -> str | None:
    return http.get(f"/api/v1/maps/{name}/versions/{version}").json()["error"]


def test_cancel_a_running_training_within_seconds(server):
    import time

    ref_files, _, _, _ = route(20)
    http = client(server, "operator")
    upload(http, "slow", ref_files)
    job = train(http, "slow", techniques=("region_drosonet",),
                params={"region_drosonet": {"epochs": 100_000, "lr": 1e-2, "batch_size": 16}})
    wait_job(http, job["id"], until=("running",))
    while "epoch" not in (http.get(f"/api/v1/jobs/{job['id']}").json()["message"] or ""):
        time.sleep(0.1)  # past the first epoch (and its warm-up): the next epoch's callback sees the cancel
    t0 = time.monotonic()
    response = http.post(f"/api/v1/jobs/{job['id']}/cancel")
    assert response.status_code == 202 and response.json()["cancel_requested"]
    done, _ = wait_job(http, job["id"])
    elapsed = time.monotonic() - t0
    assert done["status"] == "cancelled", done
    print(f"cancel -> cancelled in {elapsed:.2f} s ({version_error(http, 'slow')})")
    # stopped by the worker between epochs (the executor's hard stop after its grace period says so otherwise);
    # no wall-clock bound: a busy machine may take longer, the event is what counts
    assert done["error"] == "cancelled on request", done
    version = http.get("/api/v1/maps/slow/versions/1").json()
    assert version["status"] == "cancelled" and version["error"] == "cancel requested", version  # between epochs
    assert not (server.ctx.store.version_info("slow", 1).path / "artifacts").exists()
    assert http.post(f"/api/v1/jobs/{job['id']}/cancel").status_code == 409
    # a cancelled version can be trained again
    again = train(http, "slow", techniques=("hog",), params={})
    assert wait_job(http, again["id"])[0]["status"] == "succeeded"


def test_queued_job_cancelled_at_once_and_training_conflicts(server):
    ref_files, _, _, _ = route(8)
    http = client(server, "operator")
    upload(http, "a", ref_files)
    server.ctx.executor.stop()  # nothing claims jobs from now on: they stay queued
    server.ctx.executor = None
    job = train(http, "a", techniques=("hog",), params={})
    conflict = http.post("/api/v1/jobs/train", json={"map": "a", "techniques": ["hog"]})
    assert conflict.status_code == 409 and f"training job {job['id']}" in conflict.json()["detail"]
    cancelled = http.post(f"/api/v1/jobs/{job['id']}/cancel").json()
    assert cancelled["status"] == "cancelled"
    listed = http.get("/api/v1/jobs", params={"kind": "train", "status": "cancelled"}).json()["jobs"]
    assert [j["id"] for j in listed] == [job["id"]]
    assert http.get("/api/v1/jobs", params={"map": "other"}).json()["jobs"] == []
    with server.ctx.db() as db:
        assert db.get(Job, job["id"]).status.value == "cancelled"


def test_auth_missing_wrong_key_and_scopes(server, tmp_path):
    ref_files, query_files, _, _ = route(8)
    anonymous, robot, operator, admin = (client(server, s) for s in (None, "robot", "operator", "admin"))
    wrong = client(server, None)
    wrong.headers["authorization"] = "Bearer vprloc_" + "A" * 43
    assert anonymous.get("/api/v1/health/live").status_code == 200
    assert anonymous.get("/api/v1/health/ready").status_code == 200
    for http in (anonymous, wrong):
        for method, path in (("GET", "/api/v1/maps"), ("GET", "/api/v1/jobs"), ("GET", "/metrics"),
                             ("POST", "/api/v1/maps/x/versions"), ("POST", "/api/v1/jobs/train"),
                             ("GET", "/api/v1/sessions"), ("POST", "/api/v1/evaluations")):
            response = http.request(method, path)
            assert response.status_code == 401, (method, path, response.text)
            assert response.headers["www-authenticate"] == "Bearer"
    assert "invalid or revoked" in wrong.get("/api/v1/maps").json()["detail"]
    assert robot.get("/api/v1/maps").status_code == 200
    assert robot.get("/metrics").status_code == 200
    for method, path in (("POST", "/api/v1/maps/x/versions"), ("POST", "/api/v1/jobs/train"),
                         ("GET", "/api/v1/jobs"), ("DELETE", "/api/v1/maps/x")):
        response = robot.request(method, path)
        assert response.status_code == 403 and "operator" in response.json()["detail"], (method, path)
    upload(operator, "m", ref_files)
    folder = tmp_path / "datasets" / "queries"
    folder.mkdir(parents=True)
    for name, data in query_files:
        (folder / name).write_bytes(data)
    form = {"map": "m", "methods": "hog", "query_path": str(folder)}
    response = operator.post("/api/v1/evaluations", data=form)
    assert response.status_code == 403 and "admin" in response.json()["detail"]
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "q.png").write_bytes(query_files[0][1])
    for path in (str(outside), str(folder / ".." / ".." / "elsewhere"), "/etc"):
        response = admin.post("/api/v1/evaluations", data={**form, "query_path": path})
        assert response.status_code == 400 and "dataset roots" in response.json()["detail"], (path, response.text)
    response = admin.post("/api/v1/evaluations", data=form)
    assert response.status_code == 202, response.text
    done, _ = wait_job(admin, response.json()["job"]["id"])
    assert done["status"] == "succeeded", done
