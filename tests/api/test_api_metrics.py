"""A Prometheus scrape key: scope ``metrics`` reads ``/metrics`` and nothing else, on both front doors."""
from __future__ import annotations

import grpc
import pytest

from service.cli import main
from service.client import LocalizationClient
from tests.support.api import api_server, client, route, upload

pytestmark = pytest.mark.timeout(300)


def test_a_metrics_key_scrapes_and_reads_nothing_else(tmp_path, sqlite_url, monkeypatch, capsys):
    ref_files, query_files, _, _ = route(8)
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        upload(client(server, "operator"), "m", ref_files)
        # created like any key, through the CLI (the database directly)
        assert main(["keys", "create", "--scope", "metrics", "--name", "prometheus",
                     "--database-url", sqlite_url, "--data-dir", str(tmp_path / "data")]) == 0
        key = capsys.readouterr().out.strip().splitlines()[-1]
        scraper = client(server, None)
        scraper.headers["authorization"] = f"Bearer {key}"
        scrape = scraper.get("/metrics")
        assert scrape.status_code == 200 and scrape.headers["content-type"].startswith("text/plain")
        assert "vprloc_jobs_queued" in scrape.text
        for method, path in (("GET", "/api/v1/maps"), ("GET", "/api/v1/health/maps"), ("GET", "/api/v1/sessions"),
                             ("GET", "/api/v1/jobs"), ("POST", "/api/v1/jobs/train"), ("GET", "/api/v1/keys")):
            response = scraper.request(method, path)
            assert response.status_code == 403, (method, path, response.text)
            assert "key of scope" in response.json()["detail"] and "'metrics'" in response.json()["detail"]
        assert client(server, None).get("/metrics").status_code == 401
        assert client(server, "robot").get("/metrics").status_code == 200  # every higher scope scrapes too
        with LocalizationClient(server.grpc_target, key) as robot:
            with pytest.raises(grpc.RpcError) as refused:
                with robot.session("r1", "m") as stream:
                    stream.localize(query_files[0][1])
        assert refused.value.code() == grpc.StatusCode.PERMISSION_DENIED
        signin = scraper.post("/ui/signin", data={"key": key}, follow_redirects=False)
        assert signin.status_code in (401, 403), signin.text  # the dashboard needs an operator key
