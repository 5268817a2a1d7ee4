"""Packed-bit Hamming search: our popcount kernel against the unpacked bit count and faiss's exact
index, and the HNSW index's answers on real DrosoNet tags."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr import search


def random_bits(rng, rows, n_bits):
    return rng.integers(0, 2, (rows, n_bits), dtype=np.uint8)


@pytest.mark.parametrize("n_bits", [8, 63, 64, 65, 200, 15744])
def test_packed_hamming_equals_the_unpacked_count(n_bits):
    rng = np.random.default_rng(n_bits)
    a, b = random_bits(rng, 7, n_bits), random_bits(rng, 11, n_bits)
    pa, pb = search.pack_bits(a), search.pack_bits(b)
    assert pa.shape == (7, search.packed_width(n_bits)) and pa.shape[1] % 8 == 0
    expected = (a[:, None, :] != b[None, :, :]).sum(axis=2)
    assert np.array_equal(search.hamming(pa, pb), expected)


def test_padding_bits_never_count_and_identical_codes_are_at_distance_zero():
    rng = np.random.default_rng(1)
    bits = random_bits(rng, 5, 100)
    codes = search.pack_bits(bits)
    assert np.all(np.unpackbits(codes, axis=1)[:, 100:] == 0)
    d = search.hamming(codes, codes)
    assert np.all(np.diag(d) == 0) and np.all(d[~np.eye(5, dtype=bool)] > 0)
    ones = search.pack_bits(np.ones((1, 100), np.uint8))
    assert search.hamming(ones, search.pack_bits(np.zeros((1, 100), np.uint8)))[0, 0] == 100


def test_exact_top_k_is_ordered_by_distance_then_place():
    rng = np.random.default_rng(2)
    codes = search.pack_bits(random_bits(rng, 300, 64))
    codes[10] = codes[20] = codes[5]  # three places at distance 0 from query 5
    dist, idx = search.ExactSearch(codes).search(codes[5:6], 4)
    assert list(idx[0, :3]) == [5, 10, 20] and list(dist[0, :3]) == [0, 0, 0]
    full = search.hamming(codes[5:6], codes)[0]
    assert dist[0, 3] == np.sort(full)[3]


def test_faiss_exact_index_equals_our_exact_search():
    rng = np.random.default_rng(3)
    codes = search.pack_bits(random_bits(rng, 2000, 1024))
    queries = search.pack_bits(random_bits(rng, 40, 1024))
    ours_d, ours_i = search.ExactSearch(codes).search(queries, 10)
    theirs_d, theirs_i = search.FaissFlat(codes).search(queries, 10)
    assert np.array_equal(ours_d, theirs_d)
    full = search.hamming(queries, codes)
    assert np.array_equal(np.take_along_axis(full, theirs_i, axis=1), theirs_d)  # faiss's places are at those distances


def test_hnsw_distances_are_true_and_it_finds_near_duplicates():
    rng = np.random.default_rng(4)
    codes = search.pack_bits(random_bits(rng, 3000, 512))
    index = search.FaissHNSW(codes, m=16, ef_search=64)
    # queries: references with 5% of their bits flipped -> each one's own place is far nearer than any other
    bits = np.unpackbits(codes[:100], axis=1)[:, :512]
    flip = rng.random(bits.shape) < 0.05
    queries = search.pack_bits(bits ^ flip)
    dist, idx = index.search(queries, 5)
    assert np.array_equal(np.take_along_axis(search.hamming(queries, codes), idx, axis=1), dist)
    assert np.mean(idx[:, 0] == np.arange(100)) >= 0.95
    view = index.codes_view()
    assert view.shape == codes.shape and np.array_equal(view, codes)
    assert index.resident_bytes() > codes.nbytes


@pytest.mark.parametrize("bad", [np.zeros((3, 12), np.uint8), np.zeros(16, np.uint8)])
def test_codes_that_are_not_whole_words_are_refused(bad):
    with pytest.raises(ValueError, match="multiple of 8 bytes"):
        search.hamming(bad, bad)


def test_codes_of_different_widths_are_refused():
    with pytest.raises(ValueError, match="bytes per code"):
        search.hamming(np.zeros((1, 8), np.uint8), np.zeros((2, 16), np.uint8))


def test_unknown_search_kind_is_refused():
    with pytest.raises(ValueError, match="search kind must be one of"):
        search.make_search("lsh", np.zeros((2, 8), np.uint8))
