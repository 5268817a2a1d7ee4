"""HOG's and SAD's references stored in float16: half the bytes, the same answers on real image files,
a round trip through the model files, and a file of the other dtype refused."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr.artifacts import ModelFileError, load_technique, save_technique
from service.vpr.techniques import make_technique, technique_class
from tests.vpr.test_baselines import image_files, images, perturbed  # noqa: F401  (fixtures)

ARRAY = {"hog": "descriptors", "sad": "thumbnails"}


@pytest.mark.parametrize("name", ["hog", "sad"])
def test_float16_references_take_half_the_bytes_and_rank_the_same(name, images):  # noqa: F811
    full = make_technique(name).fit(images)
    half = make_technique(name, dtype="float16").fit(images)
    assert half.arrays()[ARRAY[name]].dtype == np.float16
    assert half.nbytes() * 2 == full.nbytes() and half.resident_bytes() == half.nbytes()
    queries = perturbed(images)
    s32, s16 = full.score_batch(queries), half.score_batch(queries)
    assert s16.dtype == np.float32 and s16.shape == s32.shape
    assert np.array_equal(s16.argmax(axis=1), s32.argmax(axis=1))
    assert np.allclose(s16, s32, atol=2e-3)
    # one query and a batch agree
    assert np.array_equal(half.score(queries[1]), s16[1])


@pytest.mark.parametrize("name", ["hog", "sad"])
def test_float16_round_trip_and_a_file_of_the_other_dtype_is_refused(name, images, tmp_path):  # noqa: F811
    half = make_technique(name, dtype="float16").fit(images)
    save_technique(half, tmp_path / "half")
    loaded = load_technique(tmp_path / "half", expect_technique=name)
    assert loaded.params()["dtype"] == "float16"
    assert np.array_equal(loaded.score_batch(images), half.score_batch(images))
    # a float32 model whose manifest claims float16 parameters: the array check refuses it
    full = make_technique(name).fit(images)
    with pytest.raises(ValueError, match="has dtype float32, expected float16"):
        type(full).from_state({**full.params(), "dtype": "float16"}, full.arrays(), full.n_places)
    with pytest.raises(ModelFileError):
        load_technique(tmp_path / "missing")


@pytest.mark.parametrize("name", ["hog", "sad"])
def test_an_unknown_dtype_is_refused(name):
    with pytest.raises(ValueError, match="dtype must be one of"):
        technique_class(name).check_params({"dtype": "int8"})
    with pytest.raises(ValueError, match="dtype must be one of"):
        make_technique(name, dtype="bfloat16")
