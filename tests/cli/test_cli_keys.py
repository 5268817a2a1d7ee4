"""``vprloc keys create/list/revoke`` on the database (--data-dir) and through the admin HTTP routes
(--http), against a real server; never printing a key but the one just created."""
from __future__ import annotations

import hashlib
import json

import pytest

from service.auth import key_prefix
from service.cli import main
from tests.support.api import api_server

pytestmark = pytest.mark.timeout(300)


def _run(capsys, *args) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_keys_on_the_database(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("VPRLOC_HTTP", raising=False)
    data = ["--data-dir", tmp_path / "data"]
    code, out, err = _run(capsys, "keys", "create", "--scope", "robot", "--name", "robot-17", *data)
    assert code == 0 and "shown once" in err
    robot = out.strip().splitlines()[-1]
    code, out, _ = _run(capsys, "keys", "list", *data)
    assert code == 0
    header, row = out.strip().splitlines()
    assert header.split() == ["PREFIX", "SCOPE", "NAME", "CREATED", "LAST", "USED", "REVOKED"]
    assert row.split()[:3] == [key_prefix(robot), "robot", "robot-17"] and row.split()[-1] == "-"
    assert robot not in out and hashlib.sha256(robot.encode()).hexdigest() not in out
    code, out, _ = _run(capsys, "keys", "revoke", *data, "--", key_prefix(robot))
    assert code == 0 and f"revoked robot key {key_prefix(robot)} (robot-17)" in out
    code, out, _ = _run(capsys, "keys", "list", "--json", *data)
    (entry,) = json.loads(out)
    assert entry["prefix"] == key_prefix(robot) and entry["revoked"] and entry["revoked_at"]
    assert "hash" not in entry and "key" not in entry
    code, _, err = _run(capsys, "keys", "revoke", "nosuchpf", *data)
    assert code == 1 and err.strip() == "vprloc: error: no API key with prefix 'nosuchpf'"


def test_keys_through_the_api(tmp_path, sqlite_url, monkeypatch, capsys):
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        admin = server.create_key("admin")
        remote = ["--http", server.http_url, "--key", admin]
        code, out, err = _run(capsys, "keys", "create", "--scope", "operator", "--name", "alice", *remote)
        assert code == 0 and "shown once" in err
        alice = out.strip().splitlines()[-1]
        assert server.ctx.keys.verify(alice).name == "alice"
        code, out, _ = _run(capsys, "keys", "list", "--json", *remote)
        listed = {k["prefix"]: k for k in json.loads(out)}
        assert set(listed) == {key_prefix(admin), key_prefix(alice)}
        assert alice not in out and admin not in out
        code, out, _ = _run(capsys, "keys", "list", *remote)
        assert code == 0 and key_prefix(alice) in out and "operator" in out
        code, out, _ = _run(capsys, "keys", "revoke", *remote, "--", key_prefix(alice))
        assert code == 0 and "revoked operator key" in out
        assert server.ctx.keys.verify(alice) is None
        # an operator key may not manage keys: one line, exit 2
        code, _, err = _run(capsys, "keys", "list", "--http", server.http_url, "--key", server.create_key("operator"))
        assert code == 1 and err.strip().startswith("vprloc: error: HTTP 403:") and "\n" not in err.strip()
        code, _, err = _run(capsys, "keys", "list", "--http", server.http_url)
        assert code == 2 and "needs an admin key" in err
        code, _, err = _run(capsys, "keys", "list", *remote, "--data-dir", tmp_path / "data")
        assert code == 2 and "not both" in err
