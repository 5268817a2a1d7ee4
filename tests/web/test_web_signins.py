"""Dashboard sign-ins in the database: any replica serves any operator, a restart signs no one out,
and the table alone yields neither a cookie nor a key. SQLite and PostgreSQL."""
from __future__ import annotations

import httpx
import pytest
from sqlalchemy import select

from service.auth import KeyStore
from service.config import Settings
from service.db.models import WebSignIn
from service.web.auth import COOKIE, DbWebSessions, seal, token_hash, unseal
from tests.support.server import RunningServer


def _store(db_sessions, **kw):
    keys = KeyStore(db_sessions)

    def key_id_of(key):
        principal = keys.verify(key)
        return None if principal is None else principal.key_id

    return keys, DbWebSessions(db_sessions, key_id_of, **kw)


def test_signins_round_trip_and_are_seen_by_another_replica(db_sessions):
    keys, one = _store(db_sessions)
    _, two = _store(db_sessions)  # another replica on the same database
    key = keys.create("operator", "alice")[0]
    token = one.create(key)
    assert one.key_of(token) == key and two.key_of(token) == key
    with db_sessions() as session:
        row = session.scalars(select(WebSignIn)).one()
        assert row.token_hash == token_hash(token) and token not in row.token_hash
        assert key not in row.sealed_key and bytes.fromhex(row.sealed_key) != key.encode()
    assert unseal(row.sealed_key, "another token") != key  # the pad is the token's
    two.drop(token)  # signing out on one replica signs out on all
    assert one.key_of(token) is None
    for bad in (None, "", "forged", "x" * 500):
        assert one.key_of(bad) is None


def test_signins_expire_are_capped_and_refuse_invalid_keys(db_sessions):
    keys, signins = _store(db_sessions, ttl_s=60, cap=2)
    k1, k2, k3 = (keys.create("operator", f"op{i}")[0] for i in range(3))
    a, b = signins.create(k1), signins.create(k2)
    c = signins.create(k3)  # the oldest goes
    assert signins.key_of(a) is None and signins.key_of(b) == k2 and signins.key_of(c) == k3
    with pytest.raises(ValueError):
        signins.create("vprloc_" + "A" * 43)  # not a key of this database
    signins.ttl_s = -1
    assert signins.key_of(signins.create(k1)) is None
    with db_sessions() as session:  # expired rows go at the next sign-in
        assert len(session.scalars(select(WebSignIn)).all()) <= 2


def test_seal_round_trip():
    assert unseal(seal("vprloc_key", "t" * 43), "t" * 43) == "vprloc_key"
    assert unseal("not hex", "t") is None


def test_a_signin_works_on_every_replica_and_survives_a_restart(tmp_path, monkeypatch):
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    url = f"sqlite:///{tmp_path / 'shared.sqlite'}"
    from service.db import migrate

    migrate(url)

    def replica():
        return RunningServer(Settings(data_dir=tmp_path / "models", database_url=url))

    with replica() as one, replica() as two:
        key = one.create_key("operator")
        response = httpx.post(f"{one.http_url}/ui/signin", data={"key": key, "next": "/ui/jobs"}, timeout=30)
        assert response.status_code == 303
        cookie = response.cookies[COOKIE]
        for server in (one, two):
            page = httpx.get(f"{server.http_url}/ui/jobs", cookies={COOKIE: cookie}, timeout=30)
            assert page.status_code == 200, page.text[:200]
            assert httpx.get(f"{server.http_url}/api/v1/maps", cookies={COOKIE: cookie}, timeout=30).status_code == 200
    with replica() as restarted:
        page = httpx.get(f"{restarted.http_url}/ui/jobs", cookies={COOKIE: cookie}, timeout=30)
        assert page.status_code == 200
        signout = httpx.post(f"{restarted.http_url}/ui/signout", cookies={COOKIE: cookie}, timeout=30)
        assert signout.status_code == 303
        after = httpx.get(f"{restarted.http_url}/ui/jobs", cookies={COOKIE: cookie}, timeout=30)
        assert after.status_code == 303 and after.headers["location"].startswith("/ui/signin")
