"""Growing a map: a new immutable version = a ready base version's places + new ones. Descriptor
techniques append (the same model as training on everything at once), RegionDrosoNet trains again;
the base version is untouched. Through the store and through `vprloc map extend`."""
from __future__ import annotations

import numpy as np
import pytest

from service.store import InvalidUpload, MapRegistry, ModelsStore, VersionNotReady
from service.vpr.datasets import synthetic_route, write_traversal
from tests.support.cli import run_cli
from tests.store.test_store import _encode

FAST_DROSO = {"epochs": 3, "lr": 1e-2}


@pytest.fixture(scope="module")
def route():
    return synthetic_route(14, seed=3)


def test_extend_appends_places_and_equals_a_build_on_all(route, tmp_path):
    refs, queries = route
    upload = _encode(refs)
    store = ModelsStore(tmp_path / "store")
    techniques = ("droso_tags", "sad", "region_drosonet")
    params = {"region_drosonet": FAST_DROSO, "sad": {"dtype": "float16"}}
    base = store.create_version("street", upload[:8]).version
    store.train_version("street", base, techniques=techniques, params=params)
    before = {p.name: p.read_bytes() for p in (store.root / "maps" / "street" / f"v{base}" / "artifacts").iterdir()}

    reports, messages = [], []
    info = store.extend_version("street", upload[8:],
                                progress=lambda f, s, m: (reports.append((f, s)), messages.append(m)))
    assert "sad: appending 6 places to v1's 8" in messages
    assert ("region_drosonet cannot append places (its map is trained per place): trained again on all 14"
            in messages)
    assert info.status == "ready" and info.n_places == 14 and info.version == base + 1
    assert store.place_names("street", info.version) == [name for name, _ in upload]
    assert f"v{base} + 6 places" == info.description
    assert {s for _, s in reports} >= {"fit:droso_tags", "fit:sad", "fit:region_drosonet", "ready"}
    assert info.techniques["sad"].params["dtype"] == "float16"
    # the base version is untouched and still loads
    after = {p.name: p.read_bytes() for p in (store.root / "maps" / "street" / f"v{base}" / "artifacts").iterdir()}
    assert after == before and MapRegistry(store).get("street", base).n_places == 8

    full = store.create_version("street", upload).version
    store.train_version("street", full, techniques=techniques, params=params)
    grown, whole = MapRegistry(store).get("street", info.version), MapRegistry(store).get("street", full)
    for name in ("droso_tags", "sad"):  # appended: identical to a build on all 14
        for key, arr in whole.techniques[name].arrays().items():
            assert np.array_equal(grown.techniques[name].arrays()[key], arr), (name, key)
    assert grown.techniques["region_drosonet"].n_places == 14  # trained again on all places
    s = grown.techniques["droso_tags"].score_batch(refs)
    assert np.array_equal(s.argmax(axis=1), np.arange(14))


def test_appending_techniques_decode_only_the_new_references(route, tmp_path):
    refs, _ = route
    upload = _encode(refs)
    store = ModelsStore(tmp_path / "store")
    store.train_version("street", store.create_version("street", upload[:8]).version, techniques=("sad",))
    grown = store.create_version("street", upload[8:], extends=1).version
    first = store.reference_paths("street", grown)[0]
    first.write_bytes(b"not an image any more")  # a base place: appending never reads it
    assert store.train_version("street", grown, techniques=("sad",)).status == "ready"
    again = store.create_version("street", upload[8:], extends=1).version
    store.reference_paths("street", again)[0].write_bytes(b"not an image any more")
    with pytest.raises(Exception, match="image"):  # a technique trained again reads every place
        store.train_version("street", again, techniques=("sad",), params={"sad": {"dtype": "float16"}})


def test_extend_refuses_a_map_without_a_ready_version_and_an_empty_upload(route, tmp_path):
    refs, _ = route
    store = ModelsStore(tmp_path / "store")
    store.create_version("street", _encode(refs[:5]))
    with pytest.raises(VersionNotReady, match="no ready version"):
        store.extend_version("street", _encode(refs[5:]))
    with pytest.raises(VersionNotReady, match="not ready"):
        store.extend_version("street", _encode(refs[5:]), base_version=1)
    store.train_version("street", 1, techniques=("sad",))
    with pytest.raises(InvalidUpload, match="at least one new reference image"):
        store.extend_version("street", [])
    with pytest.raises(InvalidUpload):
        store.extend_version("street", [("bad.png", b"not an image")])
    assert [v.version for v in store.versions("street")] == [1]


def test_vprloc_map_extend(route, tmp_path, capsys):
    """`vprloc map create / train / extend` on a data dir, run in this process (each subprocess would
    import torch again)."""
    refs, _ = route
    data = tmp_path / "data"
    write_traversal(tmp_path / "base", refs[:8])
    write_traversal(tmp_path / "more", refs[8:], prefix="more-")
    for args in (("map", "create", "street", "--reference", tmp_path / "base", "--data-dir", data),
                 ("map", "train", "street", "--techniques", "droso_tags,sad", "--data-dir", data, "--quiet")):
        code, _, err = run_cli(capsys, *args)
        assert code == 0, err
    code, out, err = run_cli(capsys, "map", "extend", "street", "--reference", tmp_path / "more", "--data-dir", data,
                             "--quiet")
    assert code == 0, err
    assert "version 2: ready, 14 places (v1 + 6 places)" in out
    code, _, err = run_cli(capsys, "map", "extend", "nowhere", "--reference", tmp_path / "more", "--data-dir", data)
    assert code != 0 and "nowhere" in err
