"""A map trained with the DrosoNet tags and float16 baselines: stored, loaded and served like any
other, with each technique's resident memory in the version's manifest and its API detail."""
from __future__ import annotations

import json

import numpy as np

from service.api.schemas import VersionOut
from service.store import MapRegistry, ModelsStore
from service.vpr.datasets import synthetic_route
from tests.store.test_store import _encode


def test_a_tags_map_round_trips_and_records_resident_memory(tmp_path):
    refs, queries = synthetic_route(12, seed=0)
    store = ModelsStore(tmp_path / "store")
    version = store.create_version("street", _encode(refs)).version
    info = store.train_version("street", version, techniques=("droso_tags", "hog", "sad"),
                               params={"hog": {"dtype": "float16"}, "sad": {"dtype": "float16"}})
    assert info.status == "ready"
    manifest = json.loads((info.path / "manifest.json").read_text())
    recorded = {name: r["resident_bytes"] for name, r in manifest["techniques"].items()}
    loaded = MapRegistry(store).get("street")
    assert recorded == {name: t.resident_bytes() for name, t in loaded.techniques.items()}
    assert recorded["hog"] == 12 * 35721 * 2 and recorded["sad"] == 12 * 2048 * 2
    assert recorded["droso_tags"] >= 12 * 1968
    detail = VersionOut.of(store.version_info("street", version))
    assert detail.techniques["droso_tags"]["resident_bytes"] == recorded["droso_tags"]
    # the loaded tags score like the fitted ones: every reference finds itself at full agreement
    tags = loaded.techniques["droso_tags"]
    s = tags.score_batch(store.load_references("street", version))
    assert np.array_equal(s.argmax(axis=1), np.arange(12)) and np.all(np.diag(s) == tags.n_bits)


def test_a_manifest_without_resident_bytes_still_reads(tmp_path):
    refs, _ = synthetic_route(6, seed=2)
    store = ModelsStore(tmp_path / "store")
    version = store.create_version("old", _encode(refs)).version
    info = store.train_version("old", version, techniques=("sad",))
    path = info.path / "manifest.json"
    manifest = json.loads(path.read_text())
    del manifest["techniques"]["sad"]["resident_bytes"]
    path.write_text(json.dumps(manifest))
    assert store.version_info("old", version).techniques["sad"].resident_bytes is None
    assert VersionOut.of(store.version_info("old", version)).techniques["sad"]["resident_bytes"] is None
