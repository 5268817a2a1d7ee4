"""Vote rules of an ensemble (service/vpr/votes.py): expected values worked out by hand or by a
plain Python loop written here, never by the functions under test."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr import votes
from service.vpr.techniques import make_technique

from .test_drosonet import FAST, blob_images, noisy


def _loop_rank_vote(a: np.ndarray, rule: str, k: int, offset: float = 0.0) -> np.ndarray:
    """The definition, one place at a time: rank = how many places of the net score strictly more."""
    t, n = a.shape
    out = np.zeros(n)
    for row in a.tolist():
        kth = sorted(row, reverse=True)[min(k, n) - 1]
        for i, x in enumerate(row):
            if x >= kth:
                r = sum(1 for y in row if y > x)
                out[i] += (k - r) / k if rule == "borda" else 1.0 / (offset + r + 1)
    return out


def test_borda_by_hand():
    # net 0 ranks places 2 > 0 > 3 > 1, net 1 ranks 1 > 2 > 0 = 3 (tie); K = 2
    a = np.array([[5, 1, 9, 3], [2, 8, 4, 2]], dtype=np.int16)
    # net 0 keeps 2 (rank 0: 2/2) and 0 (rank 1: 1/2); net 1 keeps 1 (2/2) and 2 (1/2)
    np.testing.assert_allclose(votes.rank_vote(a, "borda", 2), [0.5, 1.0, 1.5, 0.0])
    # K = 3: net 1's third value is a tie of places 0 and 3 at rank 2, both kept with (3 - 2) / 3
    np.testing.assert_allclose(votes.rank_vote(a, "borda", 3), [2 / 3 + 1 / 3, 1.0, 1.0 + 2 / 3, 1 / 3 + 1 / 3])
    # reciprocal rank, offset 1: rank r adds 1 / (r + 2)
    np.testing.assert_allclose(votes.rank_vote(a, "reciprocal", 2, offset=1.0), [1 / 3, 1 / 2, 1 / 2 + 1 / 3, 0.0])


@pytest.mark.parametrize("dtype", [np.int16, np.float32])
@pytest.mark.parametrize("rule", ["borda", "reciprocal"])
def test_rank_vote_equals_the_loop_with_ties(dtype, rule):
    rng = np.random.default_rng(4)
    a = rng.integers(-6, 7, size=(3, 5, 40)).astype(dtype)  # many ties
    got = votes.rank_vote(a, rule, 7, offset=2.0)
    for q in range(3):
        np.testing.assert_allclose(got[q], _loop_rank_vote(a[q], rule, 7, offset=2.0), rtol=1e-12)


def test_softmax_vote_by_hand():
    a = np.array([[0, 1, 2], [3, 0, 0]], dtype=np.int16)
    scale = np.array([1.0, 0.5])
    e0 = np.exp([0.0, 1.0, 2.0]) / np.exp([0.0, 1.0, 2.0]).sum()
    e1 = np.exp([1.5, 0.0, 0.0]) / np.exp([1.5, 0.0, 0.0]).sum()
    # K = 1: net 0 keeps place 2, net 1 place 0
    np.testing.assert_allclose(votes.softmax_vote(a, scale, 1), [e1[0], 0.0, e0[2]])
    # T = 0.5 doubles every logit; K = 2: net 0 keeps places 1 and 2, net 1 keeps all three (its
    # second value is a tie of places 1 and 2)
    f0 = np.exp([0.0, 2.0, 4.0]) / np.exp([0.0, 2.0, 4.0]).sum()
    f1 = np.exp([3.0, 0.0, 0.0]) / np.exp([3.0, 0.0, 0.0]).sum()
    np.testing.assert_allclose(votes.softmax_vote(a, scale, 2, 0.5), [f1[0], f0[1] + f1[1], f0[2] + f1[2]])


@pytest.mark.parametrize("bad", [{"vote": "median"}, {"vote_offset": -1.0}, {"top_k": 0}])
def test_bad_vote_is_refused(bad):
    with pytest.raises(ValueError, match="vote|top_k"):
        make_technique("region_drosonet", **bad)


def test_region_drosonet_borda_single_and_batch_agree_and_follow_the_definition():
    """The served path (one frame, from the single-frame kernels' logits) and the batch path (the
    exact integer logits) give the same vote, equal to the loop over the nets' integer logits."""
    refs = blob_images(40)
    queries = noisy(refs)
    tech = make_technique("region_drosonet", seed=2, vote="borda", top_k=5, **FAST).fit(refs)
    batch = tech.score_batch(queries[:6])
    ints = tech.ensemble.int_logits_batch(tech.encode_batch(queries[:6])).numpy()
    for q in range(6):
        np.testing.assert_allclose(tech.score(queries[q]), batch[q], rtol=1e-6)
        np.testing.assert_allclose(batch[q], _loop_rank_vote(ints[q], "borda", 5), rtol=1e-6)
    assert tech.params()["vote"] == "borda"
    # the rule changes the ranking somewhere: softmax and borda differ on these queries
    soft = make_technique("region_drosonet", seed=2, vote="softmax", top_k=5, **FAST).fit(refs)
    assert not np.allclose(np.argsort(-soft.score_batch(queries[:6]), axis=1)[:, :5],
                           np.argsort(-batch, axis=1)[:, :5])


@pytest.mark.parametrize("rule", ["borda", "reciprocal"])
def test_compiled_rank_vote_equals_the_loop_with_ties(rule):
    """The served kernels (service/vpr/_kernels.py's rank vote) against the definition, with many ties and
    K both below and above the number of distinct values."""
    from service.vpr import _kernels

    rng = np.random.default_rng(9)
    a = rng.integers(-6, 7, size=(3, 5, 300)).astype(np.int16)
    for k in (1, 7, 50, 400):
        out = np.empty((3, 300))
        code = _kernels.BORDA if rule == "borda" else _kernels.RECIPROCAL
        got = _kernels.int_votes_batch(a, np.ones(5, np.float32), k, code, 2.0, out)
        for q in range(3):
            np.testing.assert_allclose(got[q], _loop_rank_vote(a[q], rule, min(k, 300), offset=2.0), rtol=1e-12)


def test_region_drosonet_default_vote_served_path_equals_the_definition():
    """The default vote (reciprocal rank, K = VOTE_TOP_K) on one frame goes through the fused kernel
    (projection, binarisation, Wq O, rank vote per net); it equals the loop over the exact integer
    logits of the batch path, and the batch path's own compiled vote."""
    from service.vpr.techniques.droso import VOTE_OFFSET, VOTE_RULE, VOTE_TOP_K

    refs = blob_images(60)
    queries = noisy(refs)
    tech = make_technique("region_drosonet", seed=3, **FAST).fit(refs)
    assert (tech.vote, tech.top_k, tech.vote_offset) == (VOTE_RULE, VOTE_TOP_K, VOTE_OFFSET)
    ints = tech.ensemble.int_logits_batch(tech.encode_batch(queries[:5])).numpy()
    batch = tech.score_batch(queries[:5])
    for q in range(5):
        want = _loop_rank_vote(ints[q], VOTE_RULE, min(VOTE_TOP_K, 60), offset=VOTE_OFFSET)
        np.testing.assert_allclose(tech.score(queries[q]), want, rtol=1e-6)
        np.testing.assert_allclose(batch[q], want, rtol=1e-6)
