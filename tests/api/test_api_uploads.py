"""Bad input through the HTTP API: each is refused with a 4xx and a clear message, nothing is stored.

Runs on SQLite and PostgreSQL like the rest of the API suite. The refusals share one server per backend
(none may store anything: each checks the store is still empty); the two tests that upload a map first
have a server of their own.
"""
from __future__ import annotations

import json
import stat
import zipfile

import httpx
import pytest

from tests.support.api import api_server, as_parts, client, png_header_only, route, upload, zip_of
from tests.support.db import backend_url

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def refusing(request, tmp_path_factory):
    """A server on each backend for the tests that store nothing."""
    folder = tmp_path_factory.mktemp(f"uploads-{request.param}")
    with backend_url(request.param, folder) as url, pytest.MonkeyPatch.context() as patch:
        with api_server(folder / "data", url, patch) as srv:
            yield srv


@pytest.fixture
def server(refusing):
    assert refusing.ctx.store.list_maps() == [], "an earlier test stored something"
    return refusing


@pytest.fixture
def own_server(tmp_path, database_url, monkeypatch):
    with api_server(tmp_path / "data", database_url, monkeypatch) as srv:
        yield srv


@pytest.fixture
def http(server) -> httpx.Client:
    return client(server, "operator")


@pytest.fixture
def refs() -> list[tuple[str, bytes]]:
    return route(8)[0]


def post_zip(http: httpx.Client, archive: bytes, name: str = "m") -> httpx.Response:
    return http.post(f"/api/v1/maps/{name}/versions", files={"archive": ("refs.zip", archive, "application/zip")})


def assert_rejected(server, response: httpx.Response, status: int, *words: str) -> None:
    assert response.status_code == status, response.text
    detail = response.json()["detail"]
    for word in words:
        assert word in detail, (word, detail)
    assert server.ctx.store.list_maps() == [], "a rejected upload stored something"


def test_zip_bomb(server, http, refs):
    bomb = zip_of(refs + [("zzz.png", b"\0" * (20 << 20))], compression=zipfile.ZIP_DEFLATED)
    assert len(bomb) < 1 << 20
    assert_rejected(server, post_zip(http, bomb), 413, "compression ratio", "zzz.png")


def test_zip_lying_about_its_sizes(server, http, refs):
    """An entry whose directory claims 1000 bytes but inflates to 200000 is refused, not inflated."""
    data = bytearray(zip_of(refs + [("big.png", b"\0" * 200_000)], compression=zipfile.ZIP_DEFLATED))
    offset = data.find(b"big.png", data.find(b"PK\x01\x02")) - 46  # its central directory header
    assert data[offset:offset + 4] == b"PK\x01\x02"
    data[offset + 24:offset + 28] = (1000).to_bytes(4, "little")  # the declared uncompressed size
    assert_rejected(server, post_zip(http, bytes(data)), 400, "big.png")


@pytest.mark.parametrize("entry", ["../evil.png", "a/../../evil.png", "/etc/evil.png", "C:/evil.png", "a\\..\\evil.png"])
def test_path_traversal_and_absolute_entries(server, http, refs, entry):
    response = post_zip(http, zip_of(refs + [(entry, refs[0][1])]))
    assert_rejected(server, response, 400)
    assert any(w in response.json()["detail"] for w in ("'..'", "absolute", "backslash"))


def test_symlink_entry(server, http, refs):
    import io

    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, data in refs:
            archive.writestr(name, data)
        link = zipfile.ZipInfo("link.png")
        link.create_system = 3
        link.external_attr = (stat.S_IFLNK | 0o777) << 16
        archive.writestr(link, "/etc/passwd")
    assert_rejected(server, post_zip(http, buffer.getvalue()), 400, "symbolic link", "link.png")


def test_non_images(server, http, refs):
    assert_rejected(server, post_zip(http, zip_of(refs + [("notes.txt", b"hello")])), 400, "notes.txt", "not an image")
    response = http.post("/api/v1/maps/m/versions", files=as_parts(refs + [("fake.png", b"this is no png")]))
    assert_rejected(server, response, 400, "fake.png", "not a readable image")
    assert_rejected(server, post_zip(http, b"PK\x03\x04 not really a zip"), 400, "zip")


def test_huge_declared_png_refused_before_decoding(server, http, refs):
    huge = png_header_only(30000, 30000)
    assert len(huge) < 100
    response = http.post("/api/v1/maps/m/versions", files=as_parts(refs + [("huge.png", huge)]))
    assert_rejected(server, response, 413, "30000x30000", "exceeds the limit")


def test_empty_uploads(server, http):
    assert_rejected(server, http.post("/api/v1/maps/m/versions", data={"description": "x"}), 400, "empty")
    assert_rejected(server, post_zip(http, zip_of([])), 400, "empty")
    assert_rejected(server, post_zip(http, zip_of([("__MACOSX/._a.png", b"junk"), (".DS_Store", b"x")])), 400, "empty")


def test_limits_body_count_and_duplicates(server, http, refs):
    big = [("big.png", b"\0" * (5 << 20))]
    assert_rejected(server, http.post("/api/v1/maps/m/versions", files=as_parts(big)), 413, "limit")
    many = [(f"{i:04d}.png", refs[0][1]) for i in range(201)]
    assert_rejected(server, post_zip(http, zip_of(many)), 413, "201", "200 images")
    assert_rejected(server, post_zip(http, zip_of(refs[:1])), 400, "at least 2")
    response = http.post("/api/v1/maps/m/versions", files=as_parts(refs),
                         data={"place_names": json.dumps(["a", "b"])})
    assert_rejected(server, response, 400, "2 place names for 8 images")
    response = http.post("/api/v1/maps/m/versions",
                         files=as_parts(refs) + [("archive", ("x.zip", zip_of(refs[:1]), "application/zip"))])
    assert_rejected(server, response, 400, "appears twice")
    assert http.post("/api/v1/maps/Bad%20Name/versions", files=as_parts(refs)).status_code == 422


def test_chunked_body_over_the_limit(server, http):
    def body():
        yield (b'--xyz\r\nContent-Disposition: form-data; name="files"; filename="a.png"\r\n'
               b"Content-Type: image/png\r\n\r\n")
        for _ in range(6):
            yield b"\0" * (1 << 20)

    response = http.post("/api/v1/maps/m/versions", content=body(),
                         headers={"content-type": "multipart/form-data; boundary=xyz"})
    assert_rejected(server, response, 413, "limit")


def test_evaluation_bad_inputs(own_server, refs):
    server, http = own_server, client(own_server, "operator")
    queries = route(8)[1]
    upload(http, "m", refs)
    form = {"map": "m", "methods": "hog"}

    def evaluate(data=None, files=None):
        return http.post("/api/v1/evaluations", data={**form, **(data or {})}, files=files or as_parts(queries))

    response = evaluate(files=[("ground_truth", ("gt.json", json.dumps({"query_to_reference": [[0]] * 5}).encode(),
                                                  "application/json"))] + as_parts(queries))
    assert response.status_code == 400 and "5 queries" in response.json()["detail"], response.text
    response = evaluate(files=[("ground_truth", ("gt.json", b"{not json", "application/json"))] + as_parts(queries))
    assert response.status_code == 400 and "ground truth" in response.json()["detail"]
    for methods, word in (("nope", "nope"), ("music(hog,nope)", "nope"), ("sic(hog", "unbalanced"), ("cnn", "cnn")):
        response = evaluate({"methods": methods})
        assert response.status_code == 400 and word in response.json()["detail"], (methods, response.text)
    response = evaluate(files=as_parts(queries + [("zz.png", png_header_only(30000, 30000))]))
    assert response.status_code == 413
    assert http.post("/api/v1/evaluations", data=form).status_code == 400  # no queries at all
    assert evaluate({"map": "absent"}).status_code == 404
    assert evaluate({"version": "7"}).status_code == 404
    assert evaluate({"tolerance": "-1"}).status_code == 422
    assert not (server.ctx.data_dir / "evaluations").exists() or not any((server.ctx.data_dir / "evaluations").iterdir())


def test_training_bad_inputs(own_server, refs):
    http = client(own_server, "operator")
    upload(http, "m", refs)
    cases = [
        ({"map": "m", "techniques": ["nope"]}, 400, "unknown technique"),
        ({"map": "m", "techniques": ["hog", "hog"]}, 400, "twice"),
        ({"map": "m", "techniques": ["hog"], "params": {"sad": {}}}, 400, "not being trained"),
        ({"map": "m", "techniques": ["region_drosonet"], "params": {"region_drosonet": {"epochs": "many"}}}, 400,
         "epochs must be int"),
        ({"map": "m", "techniques": ["drosonet"], "params": {"drosonet": {"n_nets": 3000}}}, 400, "n_nets must be <= 256"),
        ({"map": "m", "techniques": ["hog"], "params": {"hog": {"cells": 8}}}, 400, "unknown parameter(s) cells"),
        ({"map": "absent", "techniques": ["hog"]}, 404, "absent"),
        ({"map": "m", "version": 9, "techniques": ["hog"]}, 404, "version 9"),
    ]
    for body, status, word in cases:
        response = http.post("/api/v1/jobs/train", json=body)
        assert response.status_code == status and word in response.json()["detail"], (body, response.text)
    assert http.post("/api/v1/jobs/train", json={"map": "m", "bogus": 1}).status_code == 422
    assert http.get("/api/v1/jobs/999").status_code == 404
    assert http.get("/api/v1/evaluations/999").status_code == 404
