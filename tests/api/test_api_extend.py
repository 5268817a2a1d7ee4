"""Growing a map over HTTP: upload the new places as a version that `extends` a ready one, train it
with the jobs API (the dashboard's training job); the descriptor techniques append."""
from __future__ import annotations

import pytest

from service.store import MapRegistry, ModelsStore
from tests.support.api import api_server, as_parts, client, route, train, upload, wait_job

pytestmark = pytest.mark.timeout(600)


@pytest.fixture
def server(tmp_path, database_url, monkeypatch):
    with api_server(tmp_path / "data", database_url, monkeypatch) as srv:
        yield srv


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_version_that_extends_another_is_trained_by_appending(server, tmp_path):
    """On SQLite only: what a version extends is the models store's (no database column); trainings through
    the executor on PostgreSQL are tests/api/test_api.py::test_cancel_a_running_training_within_seconds's
    and tests/jobs/test_jobs_faults.py's. The refusals below run on both."""
    ref_files, _, refs, _ = route(16)
    http = client(server, "operator")
    upload(http, "street", ref_files[:10])
    done, _ = wait_job(http, train(http, "street", techniques=("droso_tags", "sad"), params={})["id"])
    assert done["status"] == "succeeded", done

    response = http.post("/api/v1/maps/street/versions", files=as_parts(ref_files[10:]), data={"extends": "1"})
    assert response.status_code == 201, response.text
    grown = response.json()
    assert (grown["version"], grown["n_places"], grown["extends"], grown["status"]) == (2, 16, 1, "created")
    assert grown["description"] == "v1 + 6 places"
    job = train(http, "street", version=2, techniques=("droso_tags", "sad"), params={})
    done, _ = wait_job(http, job["id"])
    assert done["status"] == "succeeded", done
    assert "references appended" in done["log_tail"]
    assert "sad: appending 6 places to v1's 10" in done["log_tail"] and done["params"]["extends"] == 1
    detail = http.get("/api/v1/maps/street/versions/2").json()
    assert detail["status"] == "ready" and detail["techniques"]["droso_tags"]["resident_bytes"] > 0
    names = http.get("/api/v1/maps/street/versions/2").json()
    assert names["n_places"] == 16

    store = ModelsStore(server.settings.data_dir)
    tags = MapRegistry(store).get("street", 2).techniques["droso_tags"]
    assert (tags.score_batch(refs).argmax(axis=1) == list(range(16))).all()
    assert store.place_names("street", 2) == [name for name, _ in ref_files]


@pytest.mark.parametrize("data, status, word", [
    ({"extends": "7"}, 404, "7"),
    ({"extends": "0"}, 422, "extends"),
])
def test_extending_a_missing_version_is_refused(server, data, status, word):
    ref_files, _, _, _ = route(6)
    http = client(server, "operator")
    upload(http, "street", ref_files[:4])
    response = http.post("/api/v1/maps/street/versions", files=as_parts(ref_files[4:]), data=data)
    assert response.status_code == status and word in response.text, response.text


def test_extending_a_version_that_is_not_ready_is_refused(server):
    ref_files, _, _, _ = route(6)
    http = client(server, "operator")
    upload(http, "street", ref_files[:4])
    response = http.post("/api/v1/maps/street/versions", files=as_parts(ref_files[4:]), data={"extends": "1"})
    assert response.status_code == 409 and "not ready" in response.text, response.text
