"""The dashboard's map page lists each technique's resident memory next to its model size."""
from __future__ import annotations

import pytest

from service.config import Settings
from service.store import ModelsStore
from service.vpr.datasets import synthetic_route
from service.web.render import fmt_bytes
from tests.store.test_store import _encode
from tests.support.server import RunningServer
from tests.support.web import WEB_TEST_ENV
from tests.web.test_web_http import signed_in


def test_the_map_page_shows_resident_memory(tmp_path, monkeypatch):
    for name, value in WEB_TEST_ENV.items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    store = ModelsStore(tmp_path / "data")
    refs, _ = synthetic_route(6, seed=1)
    version = store.create_version("street", _encode(refs)).version
    info = store.train_version("street", version, techniques=("droso_tags", "sad"),
                               params={"sad": {"dtype": "float16"}})
    with RunningServer(Settings(data_dir=tmp_path / "data")) as server:
        http, _ = signed_in(server)
        page = http.get("/ui/maps/street")
    assert page.status_code == 200
    assert '<th scope="col">Memory</th>' in page.text
    for name in ("droso_tags", "sad"):
        shown = fmt_bytes(info.techniques[name].resident_bytes)
        assert f"<tr><td>{name}</td><td>{fmt_bytes(info.techniques[name].bytes)}</td><td>{shown}</td>" in page.text


@pytest.mark.parametrize("value, text", [(None, "–"), (6 * 2048 * 2, "24.0 kB")])
def test_memory_is_formatted_or_a_dash_for_old_versions(value, text):
    assert fmt_bytes(value) == text
