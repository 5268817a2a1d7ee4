"""``vprloc map create/train --http`` and ``vprloc eval --http`` against a real server over loopback."""
from __future__ import annotations

import json

import pytest

from service.cli import main
from tests.support.api import api_server, route

pytestmark = pytest.mark.timeout(300)


def test_cli_through_the_api_equals_local_eval(tmp_path, sqlite_url, monkeypatch, capsys):
    ref_files, query_files, _, _ = route(12)
    refs, queries = tmp_path / "refs", tmp_path / "queries"
    for folder, files in ((refs, ref_files), (queries, query_files)):
        folder.mkdir()
        for name, data in files:
            (folder / name).write_bytes(data)
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        remote = ["--http", server.http_url, "--key", server.create_key("operator")]
        assert main(["map", "create", "m", "--reference", str(refs), *remote]) == 0
        assert capsys.readouterr().out == "map m version 1: 12 places, status created\n"
        assert main(["map", "train", "m", "--techniques", "hog", "--wait", "--quiet", *remote]) == 0
        assert "succeeded" in capsys.readouterr().out
        methods = "hog,sic(hog)"
        out_http, plot = tmp_path / "http.json", tmp_path / "pr.png"
        assert main(["eval", "--map", "m", "--query", str(queries), "--methods", methods, "--tolerance", "1",
                     "--json", str(out_http), "--plot", str(plot), "--quiet", *remote]) == 0
        assert set(json.loads(out_http.read_text())["methods"]) == {"hog", "sic(hog)"}
        assert plot.read_bytes().startswith(b"\x89PNG")
        assert main(["eval", "--map", "m", "--query", str(queries), "--methods", "nope", "--quiet", *remote]) == 2
        assert main(["eval", "--map", "m", "--query", str(queries), "--methods", "hog", "--query-on-server",
                     "--quiet", *remote]) == 1  # an operator key may not name server-side folders (403: runtime)
        assert "admin" in capsys.readouterr().err
    out_local = tmp_path / "local.json"
    assert main(["eval", "--reference", str(refs), "--query", str(queries), "--methods", methods, "--tolerance", "1",
                 "--json", str(out_local), "--quiet"]) == 0
    http_doc, local_doc = json.loads(out_http.read_text()), json.loads(out_local.read_text())
    for method in ("hog", "sic(hog)"):
        assert http_doc["methods"][method]["per_query"]["match"] == local_doc["methods"][method]["per_query"]["match"]
        assert http_doc["methods"][method]["auc_vprbench"] == local_doc["methods"][method]["auc_vprbench"]
