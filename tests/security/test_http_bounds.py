"""HTTP bounds (issue 11 item 8) against a real server: the key before the body, parameters checked at
submission without building anything, server-side paths inside the allowed roots.

The server runs with a 1 GiB body limit, so only the key check can stop the big uploads early.
"""
from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator

import httpx
import pytest

from service.config import Settings
from service.db.engine import default_database_url, migrate
from service.store import ModelsStore
from service.vpr.sequence.spec import MAX_WINDOW, check
from tests.security.http_support import big_upload, hog_map
from tests.support.api import TEST_ENV, as_parts
from tests.support.server import RunningServer

pytestmark = pytest.mark.timeout(300)

BIG = 500 << 20  # what the issue sent: 500 MB
#: What a refused client may hand to the kernel before the answer: its own 64 KB send buffer plus the
#: server's socket receive buffer (Linux autotunes it up to net.ipv4.tcp_rmem's maximum, 6 MB by
#: default). Anything near BIG means the server read the body.
FEW_MB = 16 << 20


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[RunningServer]:
    data = tmp_path_factory.mktemp("bounds")
    roots = data / "datasets"
    (roots / "queries").mkdir(parents=True)
    queries = hog_map(data, "route", places=12)
    for i, frame in enumerate(queries):
        (roots / "queries" / f"{i:03d}.png").write_bytes(frame)
    (roots / "notes").mkdir()
    (roots / "notes" / "readme.txt").write_text("no images here")
    os.symlink("/etc", roots / "etc-link")
    ModelsStore(data).create_version("untrained", [(f"{i}.png", b) for i, b in enumerate(queries)])
    with pytest.MonkeyPatch.context() as patch:
        for name, value in TEST_ENV.items():
            patch.setenv(name, value)
        patch.setenv("VPRLOC_UPLOAD_MAX_BODY_BYTES", str(1 << 30))
        patch.setenv("VPRLOC_JOBS_EMBEDDED", "0")  # submissions are checked, nothing needs to run
        url = default_database_url(data)
        migrate(url)
        with RunningServer(Settings(data_dir=data, database_url=url, dataset_roots=(roots,))) as srv:
            srv.queries = queries
            srv.roots = roots
            yield srv


def keyed(server: RunningServer, scope: str) -> httpx.Client:
    return httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {server.create_key(scope)}"},
                        timeout=60)


# ------------------------------------------------------------------------------ the key before the body

@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
@pytest.mark.parametrize("reads", [True, False], ids=["client-reads", "client-never-reads"])
def test_an_unauthenticated_500_mb_upload_is_refused_before_its_body(server, chunked, reads):
    result = big_upload(server.http_url, BIG, chunked=chunked, read_while_sending=reads)
    assert result.sent < FEW_MB, f"the server took {result.sent >> 20} MB before refusing"
    if reads:  # a client that reads gets the 401 as soon as its headers arrived
        assert result.status == 401, result.head
        assert "www-authenticate: bearer" in result.head.lower() and "connection: close" in result.head.lower()


@pytest.mark.parametrize("who", ["wrong key", "revoked key", "malformed header", "robot key"])
def test_a_bad_or_too_small_key_is_refused_before_the_body(server, who):
    key = server.create_key("operator" if who == "revoked key" else "robot")
    if who == "revoked key":
        server.ctx.keys.revoke(key)
    header = {"wrong key": "Bearer vprloc_" + "A" * 43, "malformed header": "Basic dXNlcjpwYXNz"}.get(who,
                                                                                                   f"Bearer {key}")
    result = big_upload(server.http_url, BIG, headers={"Authorization": header})
    assert result.sent < FEW_MB
    assert result.status == (403 if who == "robot key" else 401), result.head


def test_httpx_gets_the_401_not_a_broken_connection(server):
    """A client that writes its whole body before reading (httpx) still receives the answer."""
    def body():
        for _ in range(200):
            yield b"\0" * (1 << 20)

    response = httpx.post(f"{server.http_url}/api/v1/maps/x/versions", content=body(), timeout=60,
                          headers={"content-type": "multipart/form-data; boundary=xyz"})
    assert response.status_code == 401 and "authorization" in response.json()["detail"]


def test_the_dashboard_cookie_is_checked_before_the_body(server):
    key = server.create_key("operator")
    with httpx.Client(base_url=server.http_url, timeout=60, follow_redirects=False) as browser:
        signed_in = browser.post("/ui/signin", data={"key": key, "next": "/ui/maps"})
        assert signed_in.status_code == 303, signed_in.text
        token = re.search(r"vprloc_dashboard=([^;]+)", signed_in.headers["set-cookie"]).group(1)
    cookie = {"Cookie": f"vprloc_dashboard={token}", "x-vprloc-dashboard": "1"}
    small = httpx.post(f"{server.http_url}/api/v1/maps/by-cookie/versions", headers=cookie, timeout=60,
                       files=as_parts([(f"{i}.png", q) for i, q in enumerate(server.queries[:3])]))
    assert small.status_code == 201, small.text  # the cookie is the key on the API
    server.ctx.keys.revoke(key)
    result = big_upload(server.http_url, BIG, headers=cookie)
    assert result.status == 401 and result.sent < FEW_MB, result
    result = big_upload(server.http_url, BIG, headers={"Cookie": "vprloc_dashboard=forged", "x-vprloc-dashboard": "1"})
    assert result.status == 401 and result.sent < FEW_MB, result


def test_requests_no_key_vouches_for_have_a_small_body(server):
    signin = httpx.post(f"{server.http_url}/ui/signin", content=b"key=" + b"A" * (8 << 20), timeout=60,
                        headers={"content-type": "application/x-www-form-urlencoded"})
    assert signin.status_code == 413 and "65536" in signin.json()["detail"]
    result = big_upload(server.http_url, BIG, path="/ui/signin")
    assert result.status == 413 and result.sent < FEW_MB, result
    wrong = httpx.post(f"{server.http_url}/ui/signin", data={"key": "vprloc_" + "B" * 43}, timeout=60)
    assert wrong.status_code == 401  # the sign-in page itself still works


def test_the_open_probes_need_no_key_and_the_rest_does(server):
    with httpx.Client(base_url=server.http_url, timeout=60) as anonymous:
        assert anonymous.get("/api/v1/health/live").status_code == 200
        assert anonymous.get("/api/v1/health/ready").status_code == 200
        for path in ("/api/v1/health/maps", "/metrics", "/api/v1/maps", "/api/v1/no-such-route"):
            assert anonymous.get(path).status_code == 401, path


# ------------------------------------------------------------------------------ parameters at submission

@pytest.mark.parametrize(("methods", "params", "words"), [
    ("drosonet", {"drosonet": {"n_nets": 3000}}, "n_nets must be <= 256"),
    ("hog", {"hog": {"cells": 8}}, "unknown parameter(s) cells"),
    ("region_drosonet", {"region_drosonet": {"epochs": "many"}}, "epochs"),
    ("hog", {"sad": {}}, "not used by the methods"),
    ("hog", ["not", "a", "mapping"], "expected {technique"),
])
def test_technique_params_are_bounded_and_unknown_ones_refused(server, methods, params, words):
    with keyed(server, "operator") as http:
        response = http.post("/api/v1/evaluations", files=as_parts(list(enumerate_files(server))),
                             data={"map": "untrained", "methods": methods, "tolerance": "1",
                                   "technique_params": json.dumps(params)})
    assert response.status_code == 400 and words in response.json()["detail"], response.text


def test_technique_params_of_a_trained_technique_are_refused(server):
    """A trained technique is evaluated from its model file: its parameters would be ignored."""
    with keyed(server, "operator") as http:
        response = http.post("/api/v1/evaluations", files=as_parts(list(enumerate_files(server))),
                             data={"map": "route", "methods": "hog", "tolerance": "1",
                                   "technique_params": json.dumps({"hog": {"grayscale": True}})})
        assert response.status_code == 400 and "trained in v1" in response.json()["detail"], response.text
        response = http.post("/api/v1/evaluations", files=as_parts(list(enumerate_files(server))),
                             data={"map": "untrained", "methods": "region_drosonet", "tolerance": "1",
                                   "technique_params": json.dumps({"region_drosonet": {"epochs": 3}})})
        assert response.status_code == 202, response.text


@pytest.mark.parametrize(("methods", "words"), [
    ("sic(hog;k=100000000)", "k=100000000 is out of range [1, 12] for a map of 12 places"),
    ("a_music(hog,sad;budget_ms=-5)", "budget_ms=-5 is out of range (0, 60000]"),
    ("a_music(hog,sad;e=-1)", "e=-1 is out of range (0, 1]"),
    ("a_music(hog,sad;p=1)", "p=1 is out of range (0, 1)"),
    ("sic(hog;f=100000000)", f"f=100000000 is out of range [0, {MAX_WINDOW}]"),
    ("music(hog,sad;w=13)", "w=13 is out of range [0, 12]"),
    ("seqslam(hog;ds=100000)", "ds=100000"),
    ("seqslam(hog;vstep=0.00001)", "velocities"),
    ("mpf(hog,sad;seq_len=10000000)", "seq_len=10000000"),
    ("sic(hog;reliable_threshold=nan)", "reliable_threshold=nan"),
    ("hog,sic(hog;k=0)", "k=0 is out of range"),
])
def test_sequence_parameters_out_of_range_are_400_at_submission(server, methods, words):
    with keyed(server, "operator") as http:
        response = http.post("/api/v1/evaluations", files=as_parts(list(enumerate_files(server))),
                             data={"map": "route", "methods": methods, "tolerance": "1"})
    assert response.status_code == 400 and words in response.json()["detail"], response.text


def test_sequence_parameters_in_range_are_accepted(server):
    with keyed(server, "operator") as http:
        response = http.post("/api/v1/evaluations", files=as_parts(list(enumerate_files(server))),
                             data={"map": "route", "methods": "sic(hog;k=12;f=30),a_music(hog,sad;budget_ms=5;e=1)",
                                   "tolerance": "1"})
    assert response.status_code == 202, response.text


@pytest.mark.parametrize(("spec", "n_places", "problem"), [
    ("sic(hog;k=40)", 40, None),
    ("sic(hog;k=41)", 40, "k=41"),
    ("sic(hog;preset=thesis)", 5, None),  # a preset's K (200) is clamped to the map, not refused
    ("a_music(hog,sad;f=0)", 40, "f=0"),
    ("music(hog,sad;f=0)", 40, None),
    ("seqslam(hog;vmin=2)", 40, "vmin=2 is above vmax"),
    ("mpf(hog,sad;max_jump=41)", 40, "max_jump=41"),
    ("hog", 1, None),
])
def test_check_is_the_grammar_s_range_check(spec, n_places, problem):
    if problem is None:
        assert check(spec, n_places).kind
    else:
        with pytest.raises(ValueError, match=re.escape(problem)):
            check(spec, n_places)


# ------------------------------------------------------------------------------ server-side paths

@pytest.mark.parametrize(("path", "words"), [
    ("/etc", "not a folder under the server's dataset roots"),
    ("{roots}/../..", "not a folder under the server's dataset roots"),
    ("{roots}/etc-link", "not a folder under the server's dataset roots"),  # a link out of the roots
    ("{roots}/missing", "not a folder under the server's dataset roots"),
    ("{roots}/notes", "not a folder of images"),
    ("relative/queries", "not an absolute path"),
])
def test_query_path_outside_the_dataset_roots_is_400(server, path, words):
    with keyed(server, "admin") as http:
        response = http.post("/api/v1/evaluations", data={"map": "route", "methods": "hog", "tolerance": "1",
                                                          "query_path": path.format(roots=server.roots)})
    assert response.status_code == 400 and words in response.json()["detail"], response.text
    assert str(server.roots) not in response.text


def test_query_path_inside_the_roots_is_accepted(server):
    with keyed(server, "admin") as http:
        response = http.post("/api/v1/evaluations", data={"map": "route", "methods": "hog", "tolerance": "1",
                                                          "query_path": str(server.roots / "queries")})
    assert response.status_code == 202, response.text


def test_query_path_is_refused_when_no_roots_are_configured(tmp_path, monkeypatch):
    for name, value in TEST_ENV.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    monkeypatch.delenv("VPRLOC_DATASET_ROOTS", raising=False)
    hog_map(tmp_path, "route", places=6)
    assert Settings().dataset_roots == ()  # the default: no server-side folders
    with RunningServer(Settings(data_dir=tmp_path)) as srv, keyed(srv, "admin") as http:
        response = http.post("/api/v1/evaluations", data={"map": "route", "methods": "hog", "tolerance": "1",
                                                          "query_path": str(tmp_path)})
    assert response.status_code == 400 and "VPRLOC_DATASET_ROOTS" in response.json()["detail"]


def enumerate_files(server):
    return ((f"q{i:03d}.png", frame) for i, frame in enumerate(server.queries))
