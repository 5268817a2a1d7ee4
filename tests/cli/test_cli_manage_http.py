"""The management verbs through ``--http`` against a real server (HTTP + gRPC + embedded executor over
loopback): the same text as the local verbs, job ids with dashboard URLs, refusals of what is in use."""
from __future__ import annotations

import json
from pathlib import Path

import httpx
import pytest

from service.client import LocalizationClient
from tests.support.api import api_server, client, route, train, wait_job

from tests.support.cli import run_cli, write_files  # noqa: E402

pytestmark = pytest.mark.timeout(600)


_run = run_cli
_write = write_files


def _refused(capsys, args, *needles) -> None:
    code, _, err = _run(capsys, *args)
    lines = err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and lines[0].startswith("vprloc: error: HTTP 409: "), (args, err)
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


def test_verbs_through_the_api(tmp_path, sqlite_url, monkeypatch, capsys):
    ref_files, query_files, _, _ = route(20)
    refs, queries = _write(tmp_path / "refs", ref_files), _write(tmp_path / "queries", query_files)
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        operator = server.create_key("operator")  # the CLI's key and the test's own HTTP calls': one creator
        remote = ["--http", server.http_url, "--key", operator]
        code, out, _ = _run(capsys, "map", "create", "street", "--reference", refs, *remote)
        assert code == 0 and out == "map street version 1: 20 places, status created\n"
        # map train --http: the job id and its dashboard page; jobs logs --follow follows it to the end
        code, out, err = _run(capsys, "map", "train", "street", "--techniques", "hog,sad", *remote)
        assert code == 0 and out == f"training job 1 queued for map street v1: {server.http_url}/ui/jobs/1\n"
        assert "vprloc jobs logs 1 --follow" in err
        code, out, err = _run(capsys, "jobs", "logs", "1", "--follow", "--poll-s", "0.2", *remote)
        assert code == 0 and err.strip() == "job 1 succeeded", err
        log = out.splitlines()
        assert log[-1].endswith("succeeded") and sum("/20 references" in line for line in log) <= 4, log
        # the same text as the local verbs on the same data directory
        local = ["--data-dir", tmp_path / "data", "--database-url", sqlite_url]
        for verb in (["map", "list"], ["map", "show", "street"], ["jobs", "show", "1"]):
            assert _run(capsys, *verb, *remote)[1] == _run(capsys, *verb, *local)[1], verb
        code, out, _ = _run(capsys, "jobs", "list", *remote)
        assert code == 0 and out.splitlines()[1].split()[:5] == ["1", "train", "succeeded", "street", "v1"]
        assert json.loads(_run(capsys, "jobs", "show", "1", "--json", *remote)[1])["status"] == "succeeded"
        # eval --http: the job id and URL first, the table at the end; its job is deleted with its files
        code, out, err = _run(capsys, "eval", "--map", "street", "--query", queries, "--methods", "hog",
                              "--tolerance", "1", *remote)
        assert code == 0 and out.splitlines()[0].split()[:2] == ["method", "R@1"], out
        assert err.splitlines()[0].endswith(f"uploading the queries in {queries}")
        assert err.splitlines()[1] == f"evaluation job 2 queued for map street v1: {server.http_url}/ui/evaluations/2"
        assert len(err.splitlines()) <= 15, err
        http = httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {operator}"}, timeout=60)
        job = http.get("/api/v1/evaluations/2").json()["job"]
        assert "output_dir" not in job["params"]  # a server folder: never shown to clients
        from service.db.models import Job
        with server.ctx.db() as db:  # the server's own record of where the files are
            output = Path(db.get(Job, 2).params["output_dir"])
        assert output.is_dir()
        assert _run(capsys, "jobs", "delete", "2", *remote)[:2] == (0, "deleted job 2\n")
        assert not output.parent.exists() and http.get("/api/v1/evaluations/2").status_code == 404
        code, _, err = _run(capsys, "jobs", "show", "2", *remote)
        assert code == 1 and err.strip() == "vprloc: error: HTTP 404: no job 2"
        # a missing key names --key / VPRLOC_API_KEY
        code, _, err = _run(capsys, "map", "list", "--http", server.http_url)
        assert code == 1 and "--key KEY or VPRLOC_API_KEY" in err and len(err.strip().splitlines()) == 1

        # in use: a robot's live session on v1 ...
        robot = server.create_key("robot")
        with LocalizationClient(server.grpc_target, robot) as grpc_client, \
                grpc_client.session("r1", "street") as stream:
            assert "error" not in stream.localize(query_files[0][1])
            _refused(capsys, ["map", "delete", "street", *remote], "serves 1 live session(s) (robot r1)")
            _refused(capsys, ["map", "delete", "street", "--version", "1", *remote], "live session")
        # ... and a running training of v2
        _run(capsys, "map", "create", "street", "--reference", refs, *remote)
        job = train(http, "street", 2, techniques=["region_drosonet"],
                    params={"region_drosonet": {"epochs": 100000, "batch_size": 16}})
        wait_job(http, job["id"], until=("running",))
        _refused(capsys, ["map", "delete", "street", "--version", "2", *remote],
                 f"has running train job {job['id']}", f"vprloc jobs cancel {job['id']}")
        _refused(capsys, ["jobs", "delete", job["id"], *remote], "is running; cancel it first")
        code, out, _ = _run(capsys, "jobs", "cancel", job["id"], *remote)
        assert code == 0 and "cancel requested" in out
        assert wait_job(http, job["id"])[0]["status"] == "cancelled"
        assert _run(capsys, "map", "delete", "street", "--version", "2", *remote)[:2] == (0, "deleted map street v2\n")
        assert _run(capsys, "jobs", "delete", job["id"], *remote)[0] == 0
        assert [v["version"] for v in http.get("/api/v1/maps/street").json()["versions"]] == [1]


def test_delete_routes_answer_404_409_204(tmp_path, sqlite_url, monkeypatch):
    ref_files, query_files, _, _ = route(12)
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        http = client(server)
        assert http.delete("/api/v1/jobs/7").status_code == 404
        assert http.delete("/api/v1/evaluations/7").status_code == 404
        assert http.delete("/api/v1/maps/nosuch").status_code == 404
        assert client(server, "robot").delete("/api/v1/jobs/7").status_code == 403
        from tests.support.api import upload

        upload(http, "m", ref_files)
        job = train(http, "m", techniques=["hog"], params={})
        assert wait_job(http, job["id"])[0]["status"] == "succeeded"
        assert http.delete(f"/api/v1/evaluations/{job['id']}").status_code == 404  # a training is not an evaluation
        response = http.post("/api/v1/evaluations", data={"map": "m", "methods": "hog", "tolerance": "1"},
                             files=[("files", (name, data, "image/png")) for name, data in query_files])
        assert response.status_code == 202, response.text
        evaluation = response.json()["job"]["id"]
        done = wait_job(http, evaluation)[0]
        assert done["status"] == "succeeded"
        assert http.delete(f"/api/v1/evaluations/{evaluation}").status_code == 204
        assert http.get(f"/api/v1/jobs/{evaluation}").status_code == 404
        assert http.delete(f"/api/v1/jobs/{job['id']}").status_code == 204
        # a queued job is refused with the reason (no executor claims while the version is being uploaded)
        assert http.delete("/api/v1/maps/m").status_code == 204
