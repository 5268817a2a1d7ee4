"""Appending places to a fitted map (descriptor techniques): the same map as fitting on everything at
once; techniques that train a classifier refuse."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr.artifacts import load_technique, save_technique
from service.vpr.techniques import NotFittedError, make_technique, technique_class
from tests.vpr.test_baselines import image_files, images, perturbed  # noqa: F401  (fixtures)


@pytest.mark.parametrize("name, params", [
    ("hog", {}), ("hog", {"dtype": "float16"}), ("sad", {}), ("sad", {"dtype": "float16"}),
    ("droso_tags", {}), ("droso_tags", {"nets_per_region": 1}),
])
def test_extending_equals_fitting_on_all_references(name, params, images, tmp_path):  # noqa: F811
    whole = make_technique(name, **params).fit(images)
    base = make_technique(name, **params).fit(images[:3])
    save_technique(base, tmp_path / "base")
    grown = load_technique(tmp_path / "base").extend(images[3:])
    assert grown.n_places == len(images)
    assert all(np.array_equal(grown.arrays()[k], whole.arrays()[k]) for k in whole.arrays())
    queries = perturbed(images)
    assert np.array_equal(grown.score_batch(queries), whole.score_batch(queries))
    save_technique(grown, tmp_path / "grown")
    assert load_technique(tmp_path / "grown", expect_n_places=len(images)).params() == whole.params()


def test_extending_an_indexed_tags_map_adds_to_the_index(images):  # noqa: F811
    whole = make_technique("droso_tags", search="hnsw").fit(images)
    grown = make_technique("droso_tags", search="hnsw").fit(images[:4]).extend(images[4:])
    assert grown._search.n == len(images)
    assert np.array_equal(grown.arrays()["codes"], whole.arrays()["codes"])
    assert np.array_equal(grown.score_batch(images).argmax(axis=1), np.arange(len(images)))


def test_crossing_the_index_threshold_builds_the_index(images):  # noqa: F811
    tech = make_technique("droso_tags", index_threshold=5).fit(images[:3])
    assert tech._search.kind == "exact"
    assert tech.extend(images[3:])._search.kind == "hnsw"


@pytest.mark.parametrize("name", ["region_drosonet", "drosonet", "voting", "flynet", "cohog"])
def test_techniques_that_train_or_are_not_appendable_refuse(name, images):  # noqa: F811
    assert not technique_class(name).appendable
    if name == "cohog":
        tech = make_technique(name).fit(images[:3])
    else:
        tech = make_technique(name, epochs=1).fit(images[:3])
    with pytest.raises(NotImplementedError, match="must be trained again"):
        tech.extend(images[3:])


def test_extend_refuses_an_unfitted_map_nothing_to_append_and_bad_images(images):  # noqa: F811
    with pytest.raises(NotFittedError):
        make_technique("sad").extend(images)
    tech = make_technique("sad").fit(images[:3])
    with pytest.raises(ValueError, match="nothing to append"):
        tech.extend([])
    with pytest.raises(ValueError, match="reference 3"):
        tech.extend([np.zeros((4, 4), np.uint8)])
    assert tech.n_places == 3
