"""``/api/v1/health/info``: the server's CPU, its flags and the DrosoNet kernel paths chosen for it (any
key reads it, none does not); a bad ``VPRLOC_KERNELS`` stops the server at start with one line."""
from __future__ import annotations

import pytest

from service.config import Settings
from service.startup import StartupError, preflight
from service.vpr import cpu
from tests.support.api import api_server, client

pytestmark = pytest.mark.timeout(300)


def test_info_names_the_cpu_and_the_kernels(tmp_path, sqlite_url, monkeypatch):
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        got = client(server, "robot").get("/api/v1/health/info")
        assert got.status_code == 200, got.text
        body = got.json()
        assert body == cpu.describe()  # the server and this test run on the same CPU
        assert set(body["kernels"]) == set(cpu.PATHS)
        assert all(body["kernels"][op] in cpu.PATHS[op] for op in cpu.PATHS)
        assert body["cpu"]["model"] and set(body["cpu"]["flags"]) <= set(cpu.FLAGS)
        assert client(server, None).get("/api/v1/health/info").status_code == 401


def test_bad_kernel_override_stops_the_start(tmp_path, monkeypatch):
    monkeypatch.setenv(cpu.ENV, "logits=fast")
    with pytest.raises(StartupError, match="VPRLOC_KERNELS: logits has the paths gather, int_mm, fp32") as err:
        preflight(Settings(data_dir=tmp_path, grpc_port=0, http_port=0))
    assert "\n" not in str(err.value)
