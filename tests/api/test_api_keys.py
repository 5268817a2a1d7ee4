"""The admin key routes under /api/v1/keys over a real server, on SQLite and PostgreSQL: list
(never the key or its hash), create (shown once), revoke (HTTP refuses the key at once)."""
from __future__ import annotations

import hashlib

import httpx
import pytest

from service.auth import key_prefix
from tests.support.api import api_server

FIELDS = {"prefix", "scope", "name", "created_at", "last_used_at", "revoked_at", "revoked"}


@pytest.fixture
def server(tmp_path, database_url, monkeypatch):
    with api_server(tmp_path / "data", database_url, monkeypatch) as srv:
        yield srv


def _as(server, key: str | None) -> httpx.Client:
    headers = {"authorization": f"Bearer {key}"} if key else {}
    return httpx.Client(base_url=server.http_url, headers=headers, timeout=60)


def test_admin_lists_keys_without_secrets(server):
    admin = server.create_key("admin")
    robot = server.create_key("robot")
    with _as(server, robot) as r:
        assert r.get("/api/v1/health/maps").status_code == 200  # used once: last_used_at is set
    with _as(server, admin) as http:
        response = http.get("/api/v1/keys")
    assert response.status_code == 200, response.text
    keys = {k["prefix"]: k for k in response.json()["keys"]}
    for plaintext, scope in ((admin, "admin"), (robot, "robot")):
        entry = keys[key_prefix(plaintext)]
        assert set(entry) == FIELDS and entry["scope"] == scope and not entry["revoked"]
        assert plaintext not in response.text and hashlib.sha256(plaintext.encode()).hexdigest() not in response.text
    assert keys[key_prefix(robot)]["last_used_at"] is not None


@pytest.mark.parametrize("scope", [None, "robot", "operator"])
def test_only_admins_may_manage_keys(server, scope):
    robot = server.create_key("robot")
    with (_as(server, server.create_key(scope)) if scope else _as(server, None)) as http:
        answers = [http.get("/api/v1/keys"), http.post("/api/v1/keys", json={"scope": "admin", "name": "x"}),
                   http.post(f"/api/v1/keys/{key_prefix(robot)}/revoke")]
    assert {a.status_code for a in answers} == ({401} if scope is None else {403})
    assert server.ctx.keys.verify(robot) is not None  # nothing was revoked


def test_create_shows_the_key_once_and_it_works(server):
    with _as(server, server.create_key("admin")) as http:
        created = http.post("/api/v1/keys", json={"scope": "operator", "name": "alice"})
        assert created.status_code == 201, created.text
        body = created.json()
        assert set(body) == FIELDS | {"key"} and body["scope"] == "operator" and body["name"] == "alice"
        assert body["prefix"] == key_prefix(body["key"])
        listed = http.get("/api/v1/keys").text
        assert body["key"] not in listed and body["prefix"] in listed
        for bad in ({"scope": "root", "name": "x"}, {"scope": "robot", "name": ""},
                    {"scope": "robot", "name": "n" * 201}, {"scope": "robot"}):
            assert http.post("/api/v1/keys", json=bad).status_code == 422, bad
        blank = http.post("/api/v1/keys", json={"scope": "robot", "name": "   "})
        assert blank.status_code == 400 and "name is empty" in blank.json()["detail"]
    with _as(server, body["key"]) as new:
        assert new.get("/api/v1/sessions").status_code == 200  # operator route


def test_revoke_refuses_the_key_at_once_over_http(server):
    victim = server.create_key("operator")
    prefix = key_prefix(victim)
    with _as(server, victim) as v:
        assert v.get("/api/v1/sessions").status_code == 200
    with _as(server, server.create_key("admin")) as http:
        first = http.post(f"/api/v1/keys/{prefix}/revoke")
        assert first.status_code == 200, first.text
        assert first.json()["revoked_now"] is True and first.json()["revoked"] and first.json()["revoked_at"]
        with _as(server, victim) as v:
            refused = v.get("/api/v1/sessions")
        assert refused.status_code == 401 and refused.json()["detail"] == "invalid or revoked API key"
        again = http.post(f"/api/v1/keys/{prefix}/revoke")
        assert again.status_code == 200 and again.json()["revoked_now"] is False
        missing = http.post("/api/v1/keys/zzzzzzzz/revoke")
        assert missing.status_code == 404 and "zzzzzzzz" in missing.json()["detail"]
        malformed = http.post("/api/v1/keys/bad!/revoke")
        assert malformed.status_code == 400 and "8 URL-safe base64 characters" in malformed.json()["detail"]
        listed = {k["prefix"]: k for k in http.get("/api/v1/keys").json()["keys"]}
        assert listed[prefix]["revoked"] and listed[prefix]["revoked_at"] == first.json()["revoked_at"]
