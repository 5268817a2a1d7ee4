"""``droso_tags``: DrosoNet's untrained tags as a descriptor (thesis ch. 6.2.1), on real image files
and on a real Nordland block."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr import search
from service.vpr.artifacts import load_technique, save_technique
from service.vpr.candidates import Candidates
from service.vpr.datasets import load_traversal
from service.vpr.metrics import GroundTruth, evaluate_similarity
from service.vpr.techniques import NotFittedError, make_technique, technique_class
from tests.vpr.test_baselines import image_files, images, perturbed  # noqa: F401  (fixtures)


def test_the_tags_are_region_drosonets_codes_o(images):  # noqa: F811
    tags = make_technique("droso_tags", seed=3)
    region = make_technique("region_drosonet", seed=3)
    x = region.layout.regions_batch(images)
    codes = region.ensemble.codes_batch(x).numpy().reshape(len(images), -1)
    assert tags.n_bits == 41 * 2 * 192 == codes.shape[1]
    assert np.array_equal(np.unpackbits(tags.encode_batch(images), axis=1)[:, :tags.n_bits], codes)
    # about half of each net's bits are set (top 50%, ties kept)
    per_net = codes.reshape(len(images), 82, 192).sum(axis=2)
    assert per_net.min() >= 96 and np.median(per_net) < 110


def test_identical_image_is_at_distance_zero_and_finds_its_place(images):  # noqa: F811
    tech = make_technique("droso_tags").fit(images)
    enc = tech.encode_batch(images)
    assert np.all(np.diag(tech.distances(enc)) == 0)
    S = tech.score_batch(images)
    assert S.dtype == np.float32 and S.shape == (len(images), len(images))
    assert np.all(np.diag(S) == tech.n_bits)
    assert np.array_equal(tech.score_batch(perturbed(images)).argmax(axis=1), np.arange(len(images)))


def test_one_image_and_a_batch_encode_to_the_same_tags(images):  # noqa: F811
    tech = make_technique("droso_tags")
    batch = tech.encode_batch(images * 2)  # 12 images: the batched GEMM path
    assert len(images) * 2 >= 8
    singles = np.stack([tech.encode(im) for im in images])  # the compiled single-image path
    assert np.array_equal(batch[:len(images)], singles)


def test_packed_hamming_equals_the_unpacked_count_on_tags(images):  # noqa: F811
    tech = make_technique("droso_tags").fit(images)
    q = tech.encode_batch(perturbed(images))
    bits_q = np.unpackbits(q, axis=1)[:, :tech.n_bits]
    bits_r = np.unpackbits(tech.arrays()["codes"], axis=1)[:, :tech.n_bits]
    expected = (bits_q[:, None] != bits_r[None]).sum(axis=2)
    assert np.array_equal(tech.distances(q), expected)
    assert np.array_equal(tech.match_batch(q), (tech.n_bits - expected).astype(np.float32))


@pytest.mark.parametrize("params", [{}, {"centering": True}, {"nets_per_region": 1, "search": "hnsw"}])
def test_save_load_round_trip_gives_identical_scores(params, images, tmp_path):  # noqa: F811
    tech = make_technique("droso_tags", **params).fit(images)
    queries = perturbed(images)
    before = tech.score_batch(queries)
    manifest = save_technique(tech, tmp_path / "model")
    assert manifest["arrays"]["codes"] == {"dtype": "uint8", "shape": [len(images), tech.n_bits // 8]}
    loaded = load_technique(tmp_path / "model", expect_technique="droso_tags", expect_n_places=len(images))
    assert loaded.params() == tech.params()
    assert np.array_equal(loaded.score_batch(queries), before)
    assert loaded.resident_bytes() >= loaded.nbytes()


def test_centering_changes_the_tags(images):  # noqa: F811
    plain = make_technique("droso_tags").fit(images)
    centred = make_technique("droso_tags", centering=True).fit(images)
    assert not np.array_equal(plain.arrays()["codes"], centred.arrays()["codes"])
    assert centred.arrays()["mu"].shape == (41, 2048)


def test_with_the_index_the_candidates_carry_their_exact_agreement(images):  # noqa: F811
    exact = make_technique("droso_tags").fit(images)
    indexed = make_technique("droso_tags", search="hnsw", candidates=3).fit(images)
    q = indexed.encode_batch(perturbed(images))
    full = exact.match_batch(q)
    sims, idx = indexed.search(q, 3)
    assert np.array_equal(np.take_along_axis(full, idx, axis=1), sims)
    S = indexed.match_batch(q)
    assert np.array_equal(np.take_along_axis(S, idx, axis=1), sims)
    rest = np.ones_like(S, dtype=bool)
    np.put_along_axis(rest, idx, False, axis=1)
    assert np.all(S[rest] == np.repeat(sims.min(axis=1), len(images) - 3))
    assert np.array_equal(S.argmax(axis=1), full.argmax(axis=1))


def test_the_index_hands_a_sequence_method_candidates_with_their_exact_agreement(images):  # noqa: F811
    exact = make_technique("droso_tags").fit(images)
    indexed = make_technique("droso_tags", search="hnsw", candidates=3).fit(images)
    for image, q in zip(perturbed(images), indexed.encode_batch(perturbed(images))):
        full = exact.match(q)
        c = indexed.match_candidates(q, 3)
        assert c.size == 3 and np.all(np.diff(c.ids) > 0) and c.n_places == len(images)
        assert np.array_equal(c.values, full[c.ids]) and c.floor == c.values.min()
        # a map smaller than the statistics' sample: they are the whole vector's
        assert c.mean == pytest.approx(float(full.mean())) and c.std == pytest.approx(float(full.std()))
        served = indexed.score_candidates(image, 3)
        assert np.array_equal(served.ids, c.ids) and np.array_equal(served.values, c.values)
        # exact search: the exact reduction of the whole vector
        e, want = exact.match_candidates(q, 2), Candidates.from_vector(full, 2)
        assert np.array_equal(e.ids, want.ids) and (e.mean, e.std, e.floor) == (want.mean, want.std, want.floor)


def test_a_technique_without_an_index_reduces_its_own_vector(images):  # noqa: F811
    sad = make_technique("sad").fit(images)
    for image in perturbed(images):
        got, want = sad.score_candidates(image, 4), Candidates.from_vector(sad.score(image), 4)
        assert np.array_equal(got.ids, want.ids) and np.array_equal(got.values, want.values)
        assert (got.mean, got.std, got.floor) == (want.mean, want.std, want.floor)


def test_auto_search_switches_to_the_index_at_the_threshold(images):  # noqa: F811
    assert not make_technique("droso_tags", index_threshold=7).fit(images).uses_index(6)
    tech = make_technique("droso_tags", index_threshold=6).fit(images)
    assert tech.uses_index(6) and tech._search.kind == "hnsw"
    assert make_technique("droso_tags").fit(images)._search.kind == "exact"


@pytest.mark.parametrize("params, word", [
    ({"search": "ivf"}, "search must be one of"),
    ({"nets_per_region": 0}, "nets_per_region must be >= 1"),
    ({"hidden": 4}, "hidden must be >= 8"),
    ({"candidates": 0}, "candidates must be >= 1"),
    ({"grids": [[3, 3]]}, "rows and cols 1, 2 or 4"),
])
def test_bad_parameters_are_refused_without_building(params, word):
    with pytest.raises(ValueError, match=word):
        technique_class("droso_tags").check_params(params)


def test_a_model_from_another_projection_is_refused():
    with pytest.raises(ValueError, match="do not match the model's checksum"):
        make_technique("droso_tags", indices_sha="0" * 16)


def test_bad_encoded_queries_and_unfitted_use_are_refused(images):  # noqa: F811
    with pytest.raises(NotFittedError):
        make_technique("droso_tags").score(images[0])
    tech = make_technique("droso_tags").fit(images)
    width = search.packed_width(tech.n_bits)
    for bad in (np.zeros((1, width - 8), np.uint8), np.zeros((1, width), np.int32), np.zeros(width, np.uint8)):
        with pytest.raises(ValueError, match="encoded queries must be"):
            tech.match_batch(bad)


@pytest.mark.realdata
def test_on_a_real_nordland_block_the_tags_beat_sad():
    from tests.support import shared_data

    root = shared_data("nordland")
    _, refs = load_traversal(root / "summer")
    _, queries = load_traversal(root / "winter")
    refs, queries = refs[1000:1200], queries[1000:1200]
    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    tags = evaluate_similarity(make_technique("droso_tags").fit(refs).score_batch(queries), gt)
    sad = evaluate_similarity(make_technique("sad").fit(refs).score_batch(queries), gt)
    assert tags["recall_at_1"] > sad["recall_at_1"] + 0.05


def test_the_index_is_stored_with_the_map_and_read_back_not_rebuilt(images, tmp_path):  # noqa: F811
    tech = make_technique("droso_tags", search="hnsw").fit(images)
    manifest = save_technique(tech, tmp_path / "model")
    assert set(manifest["arrays"]) == {"codes", "hnsw"} and tech.nbytes() == sum(
        a.nbytes for a in tech.arrays().values())
    loaded = load_technique(tmp_path / "model")
    assert loaded._search.kind == "hnsw" and loaded._search.n == len(images)
    assert np.array_equal(loaded.score_batch(images), tech.score_batch(images))
    # an index that does not hold the model's codes is refused
    other = make_technique("droso_tags", search="hnsw").fit(perturbed(images))
    arrays = {**tech.arrays(), "hnsw": other.arrays()["hnsw"]}
    with pytest.raises(ValueError, match="does not index the model's codes"):
        type(tech).from_state(tech.params(), arrays, len(images))
    with pytest.raises(ValueError, match="not a faiss binary index"):
        type(tech).from_state(tech.params(), {**tech.arrays(), "hnsw": np.zeros(64, np.uint8)}, len(images))
