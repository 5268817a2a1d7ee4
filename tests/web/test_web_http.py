"""The dashboard without a browser: its helpers, and its pages and cookie auth over plain HTTP (runs everywhere)."""
from __future__ import annotations

import csv
import io

import httpx
import pytest

from service.auth import key_prefix
from service.config import Settings
from service.web.auth import COOKIE, WebSessions
from service.web.figures import loss_curves, results_csv, svg_plot
from service.web.render import detail_text
from tests.support.server import RunningServer
from tests.support.web import WEB_TEST_ENV

PAGES = ["/ui/maps", "/ui/jobs", "/ui/evaluations", "/ui/sessions"]


# ------------------------------------------------------------------------------------ helpers

def test_detail_text_reads_every_error_shape():
    assert detail_text({"detail": "no map named 'x'"}) == "no map named 'x'"
    assert detail_text({"detail": [{"loc": ["body", "map"], "msg": "String should match pattern"}]}) == \
        "map: String should match pattern"
    assert detail_text({}) == "the request failed"


def test_loss_curves_from_the_result_or_the_log_tail():
    log = "\n".join(f"[ {i}.0s] fit:region_drosonet: epoch {i}/60 loss {3 / i:.3f}" for i in range(5, 9))
    job = {"kind": "train", "status": "succeeded", "log_tail": log, "result": {}}
    assert loss_curves(job) == {"region_drosonet": [(5, 0.6), (6, 0.5), (7, 0.429), (8, 0.375)]}
    job["result"] = {"techniques": {"voting": {"loss_history": [2.0, 1.0]}}}
    assert loss_curves(job) == {"voting": [(1, 2.0), (2, 1.0)]}
    assert loss_curves({**job, "status": "running"}) == {}
    svg = svg_plot(loss_curves(job))
    assert svg.startswith("<svg") and "epoch 1" in svg and "epoch 2" in svg and "voting" in svg


def test_results_csv_has_one_row_per_method_and_no_per_query_arrays():
    doc = {"methods": {"hog": {"recall_at_1": 0.5, "auc": 0.4, "recall_at_5": None, "per_query": {"match": [1]}},
                       "sic(hog)": {"recall_at_1": 0.9, "auc": 0.8, "technique_runs": 20}}}
    rows = list(csv.DictReader(io.StringIO(results_csv(doc))))
    assert [r["method"] for r in rows] == ["hog", "sic(hog)"]
    assert rows[0]["recall_at_5"] == "" and rows[1]["technique_runs"] == "20" and "per_query" not in rows[0]


def test_web_sessions_expire_and_are_capped():
    sessions = WebSessions(ttl_s=60, cap=2)
    a, b = sessions.create("k1"), sessions.create("k2")
    assert sessions.key_of(a) == "k1" and sessions.key_of(b) == "k2"
    c = sessions.create("k3")  # the oldest goes
    assert sessions.key_of(a) is None and sessions.key_of(c) == "k3"
    sessions.drop(c)
    assert sessions.key_of(c) is None and sessions.key_of(None) is None and sessions.key_of("forged") is None
    sessions.ttl_s = -1
    assert sessions.key_of(sessions.create("k4")) is None


# ------------------------------------------------------------------------------------ over HTTP

@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        for name, value in WEB_TEST_ENV.items():
            mp.setenv(name, value)
        mp.setenv("VPRLOC_JOBS_EMBEDDED", "0")
        with RunningServer(Settings(data_dir=tmp_path_factory.mktemp("web-http"))) as srv:
            yield srv


def signed_in(server, scope="operator") -> tuple[httpx.Client, str]:
    key = server.create_key(scope)
    http = httpx.Client(base_url=server.http_url, timeout=30)
    response = http.post("/ui/signin", data={"key": key, "next": "/ui/jobs"})
    assert response.status_code == 303 and response.headers["location"] == "/ui/jobs"
    http.cookies.set(COOKIE, response.cookies[COOKIE])
    return http, key


def test_pages_need_a_signed_in_operator(server):
    anonymous = httpx.Client(base_url=server.http_url, timeout=30)
    for path in PAGES:
        response = anonymous.get(path)
        assert response.status_code == 303 and response.headers["location"].startswith("/ui/signin?next=")
    assert anonymous.get("/").headers["location"] == "/ui/maps"
    robot = anonymous.post("/ui/signin", data={"key": server.create_key("robot")})
    assert robot.status_code == 401 and "operator or admin" in robot.text and COOKIE not in robot.cookies
    evil = anonymous.post("/ui/signin", data={"key": "x", "next": "https://evil.example/"})
    assert 'value="/ui/maps"' in evil.text  # an off-site `next` is never followed
    http, _ = signed_in(server)
    for path in PAGES:
        response = http.get(path)
        assert response.status_code == 200, (path, response.text[:300])
        assert "script-src 'self'" in response.headers["content-security-policy"]


def test_the_cookie_authenticates_api_calls_only_with_the_dashboard_header_for_writes(server):
    http, _ = signed_in(server)
    assert http.get("/api/v1/maps").status_code == 200  # reads: the cookie is enough (SameSite=Strict)
    body = {"map": "nope", "techniques": ["hog"]}
    assert http.post("/api/v1/jobs/train", json=body).status_code == 401  # a write without the header
    response = http.post("/api/v1/jobs/train", json=body, headers={"x-vprloc-dashboard": "1"})
    assert response.status_code == 404 and "nope" in response.json()["detail"]  # authenticated: the API's own answer
    # an explicit bearer header wins over the cookie
    robot = http.get("/api/v1/jobs", headers={"authorization": f"Bearer {server.create_key('robot')}"})
    assert robot.status_code == 403


def test_revoking_the_key_or_signing_out_ends_the_session(server):
    http, key = signed_in(server)
    assert http.get("/ui/maps").status_code == 200
    server.ctx.keys.revoke(key_prefix(key))
    assert http.get("/ui/maps").status_code == 303
    assert http.get("/api/v1/maps").status_code == 401
    http, _ = signed_in(server)
    response = http.post("/ui/signout")
    assert response.status_code == 303 and 'vprloc_dashboard=""' in response.headers["set-cookie"]
    assert http.get("/api/v1/maps").status_code == 401  # the old token is gone on the server too


def test_errors_are_pages_with_a_sentence(server):
    http, _ = signed_in(server)
    for path, status, text in [("/ui/maps/no-such-map", 404, "no-such-map"), ("/ui/jobs/424242", 404, "424242"),
                               ("/ui/evaluations/424242/results.csv", 404, "424242"),
                               ("/ui/maps/x/versions/1/thumbs/0", 404, "x")]:
        response = http.get(path)
        assert response.status_code == status, (path, response.status_code)
        assert text in response.text and "Traceback" not in response.text


def test_with_auth_off_the_pages_need_no_sign_in(tmp_path, monkeypatch):
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    with RunningServer(Settings(data_dir=tmp_path, auth=False)) as srv:
        http = httpx.Client(base_url=srv.http_url, timeout=30)
        for path in PAGES:
            response = http.get(path)
            assert response.status_code == 200, (path, response.text[:300])
        assert "auth disabled" in http.get("/ui/maps").text


def test_the_evaluations_form_offers_only_trained_versions(server):
    """Failed, cancelled and untrained versions cannot be evaluated: the form does not offer them."""
    from tests.support.api import route

    store = server.ctx.store
    files = route(12)[0]
    ready = store.create_version("evalform", files)
    store.train_version("evalform", ready.version, techniques=("hog",))
    failed = store.create_version("evalform", files)
    cancelled = store.create_version("evalform", files)

    def broken_fit(*_):
        raise RuntimeError("a training that failed")

    def cancel(*_):
        raise RuntimeError("cancelled on request")

    with pytest.raises(RuntimeError):
        store.train_version("evalform", failed.version, techniques=("hog",), fit=broken_fit)
    with pytest.raises(RuntimeError):
        store.train_version("evalform", cancelled.version, techniques=("hog",), progress=cancel)
    untrained = store.create_version("evalform", files)
    assert store.version_info("evalform", failed.version).status == "failed"
    assert store.version_info("evalform", cancelled.version).status == "cancelled"
    http, _ = signed_in(server)
    page = http.get("/ui/evaluations").text
    assert f'value="evalform@{ready.version}"' in page
    for unready in (failed, cancelled, untrained):
        assert f'value="evalform@{unready.version}"' not in page
