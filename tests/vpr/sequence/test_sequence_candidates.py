"""SIC, MuSIC and A-MuSIC keeping candidate sets (``service/vpr/candidates.py``): equal to keeping
whole vectors wherever every window holds a kept place, checked inputs, state, defaults."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr.candidates import Candidates, check_candidates, moments
from service.vpr.sequence import SIC, AMuSIC, MuSIC
from service.vpr.sequence.sic import DEFAULT_CANDIDATES, KEEP_WHOLE_UP_TO, resolve_candidates
from service.vpr.sequence.spec import build, check, parse
from tests.vpr.sequence.helpers import correct_rate, noisy_diagonal

N = 400


def frames(n_q: int, n: int = N, seed: int = 0, constant_every: int = 0, techniques=("a", "b")):
    """Per frame, one vector per technique with a unique minimum away from the map's ends (so the
    only place a kept set of N - 1 leaves out never decides a window of W >= 1, even one clipped at
    an end); every ``constant_every``-th frame constant."""
    mats = {t: noisy_diagonal(n_q, n, 0.4 + 0.2 * i, seed + i) for i, t in enumerate(techniques)}
    out = []
    for q in range(n_q):
        row = {}
        for t, m in mats.items():
            v = m[q].copy()
            v[n // 2] = v.min() - 1.0
            if constant_every and q % constant_every == constant_every - 1:
                v[:] = 0.5
            row[t] = v
        out.append(row)
    return out


# -- the reduction -------------------------------------------------------------------------------------
def test_the_reduction_keeps_the_m_best_places_and_the_whole_vectors_statistics():
    v = noisy_diagonal(1, 1000, 0.5, 3)[0]
    c = Candidates.from_vector(v, 50)
    assert c.size == 50 and c.n_places == 1000
    assert np.all(np.diff(c.ids) > 0)
    assert np.array_equal(c.values, v[c.ids])
    rest = np.setdiff1d(np.arange(1000), c.ids)
    assert c.floor == c.values.min() and v[rest].max() <= c.floor
    assert (c.mean, c.std) == moments(v)
    assert abs(c.mean - v.mean(dtype=np.float64)) < 1e-9 and abs(c.std - v.std(dtype=np.float64)) < 1e-6
    whole = Candidates.from_vector(v, 5000)
    assert whole.size == 1000 and np.array_equal(whole.dense(), v)
    d = c.dense()
    assert np.array_equal(d[c.ids], c.values) and np.all(d[rest] == c.floor)


@pytest.mark.parametrize("vector, m, word", [
    (np.zeros((2, 3), np.float32), 1, "1-d"),
    (np.zeros(0, np.float32), 1, "non-empty"),
    (np.zeros(5, np.float32), 0, "at least one"),
])
def test_a_bad_reduction_is_refused(vector, m, word):
    with pytest.raises(ValueError, match=word):
        Candidates.from_vector(vector, m)


def _c(ids, values, n=10, mean=0.0, std=1.0, floor=None):
    values = np.asarray(values, np.float32)
    return Candidates(np.asarray(ids), values, n, mean, std, float(values.min()) if floor is None else floor)


@pytest.mark.parametrize("cands, word", [
    (_c([1, 2], [1, 2], n=11), "over 11 places"),
    (_c([2, 1], [1, 2]), "strictly increasing"),
    (_c([1, 1], [1, 2]), "strictly increasing"),
    (_c([-1, 2], [1, 2]), "strictly increasing places in"),
    (_c([1, 10], [1, 2]), "strictly increasing places in"),
    (_c([1, 2], [1, np.nan]), "non-finite"),
    (_c([1, 2], [1, 2], mean=np.inf), "non-finite"),
    (_c([1, 2], [1, 2], std=-1.0), "negative std"),
    (_c([1, 2], [1, 2], floor=1.5), "floor 1.5 is above"),
    (Candidates(np.array([1, 2]), np.array([1.0], np.float32), 10, 0.0, 1.0, 0.0), "one value per id"),
    (Candidates(np.array([], np.int64), np.array([], np.float32), 10, 0.0, 1.0, 0.0), "one value per id"),
    (Candidates(np.array([1.0, 2.0]), np.array([1, 2], np.float32), 10, 0.0, 1.0, 0.0), "must be integers"),
])
def test_bad_candidates_fail_the_technique_for_that_frame_and_the_next_frame_is_used(cands, word):
    ok, note = check_candidates("t", cands, 10)
    assert ok is None and word in note
    sic = SIC("t", 10, candidates=5)
    r = sic.step({"t": cands})
    assert r.failed == ("t",) and any(word in n for n in r.notes)
    good = sic.step({"t": _c([3, 4, 5], [0.2, 0.9, 0.1])})
    assert good.failed == () and good.match == 4


# -- equal to whole vectors --------------------------------------------------------------------------
@pytest.mark.parametrize("w", [1, 2])
@pytest.mark.parametrize("directions", ["forward", "both"])
@pytest.mark.parametrize("refine", [False, True])
def test_keeping_all_but_the_minimum_gives_the_whole_vector_results_exactly(w, directions, refine):
    kw = dict(k=60, f=12, w=w, directions=directions, refine=refine, clip="none")  # the unclipped method
    whole = MuSIC(["a", "b"], N, candidates=0, **kw)
    kept = MuSIC(["a", "b"], N, candidates=N - 1, **kw)
    assert (whole.candidates, kept.candidates) == (0, N - 1)
    for row in frames(150, constant_every=23):
        assert kept.step(row).to_dict() == whole.step(row).to_dict()


def test_a_music_keeping_candidates_equals_whole_vectors_and_the_reduction_can_be_the_callers():
    whole = AMuSIC(["a", "b"], N, candidates=0, f=10, select_frames=5, clip="none")
    kept = AMuSIC(["a", "b"], N, candidates=N - 1, f=10, select_frames=5, clip="none")
    for row in frames(120, seed=4):
        handed = {t: Candidates.from_vector(v, N - 1) for t, v in row.items()}
        assert kept.step(handed).to_dict() == whole.step(row).to_dict()


def test_a_whole_vector_method_takes_candidates_of_every_place_as_the_vector():
    a, b = SIC("a", N), SIC("a", N)
    for row in frames(60, techniques=("a",)):
        assert a.step({"a": Candidates.from_vector(row["a"], N)}).to_dict() == b.step(row).to_dict()


def test_few_kept_places_follow_the_route_as_whole_vectors_do():
    n, path = 3000, np.arange(200) + 1000
    sim = noisy_diagonal(200, n, 0.35, 9, path=path)
    assert correct_rate(sim.argmax(axis=1), path) < 0.5  # single frames get most of it wrong
    kept, whole = SIC("a", n, candidates=100), SIC("a", n, k=100, candidates=0)
    assert kept._bank.K == 100  # K is capped at the kept places
    got = [kept.step({"a": Candidates.from_vector(v, 100)}).match for v in sim]
    ref = [whole.step({"a": v}).match for v in sim]
    assert correct_rate(got[30:], path[30:]) > 0.95
    assert correct_rate(got[30:], path[30:]) >= correct_rate(ref[30:], path[30:]) - 0.01


def test_a_technique_handing_fewer_places_than_k_gets_a_ranked_list_of_them():
    sic = SIC("a", 50, k=200, candidates=20)
    r = sic.step({"a": _c([3, 7, 9], [0.5, 2.0, 1.0], n=50)})
    assert r.match == 7 and r.ranked[:3] == (7, 9, 3) and set(r.ranked[3:]) == {-1}
    more = Candidates.from_vector(noisy_diagonal(1, 50, 0.3, 1)[0], 40)  # more than kept: the 20 best
    assert sic.step({"a": more}).failed == ()


# -- state and defaults --------------------------------------------------------------------------------
def test_a_kept_state_round_trips_and_is_small():
    rows = frames(80)
    a = MuSIC(["a", "b"], N, candidates=50)
    for row in rows[:40]:
        a.step(row)
    state = a.state_dict()
    b = MuSIC(["a", "b"], N, candidates=50)
    b.load_state_dict(state)
    for row in rows[40:]:
        assert a.step(row).to_dict() == b.step(row).to_dict()
    kept_bytes = sum(v.nbytes for v in state.values() if isinstance(v, np.ndarray))
    whole_bytes = sum(v.nbytes for v in MuSIC(["a", "b"], N, candidates=0).state_dict().values()
                      if isinstance(v, np.ndarray))
    assert kept_bytes < whole_bytes / 4
    with pytest.raises(ValueError, match="params"):
        MuSIC(["a", "b"], N, candidates=0).load_state_dict(state)


def test_by_default_small_maps_keep_whole_vectors_and_large_maps_candidate_sets():
    assert resolve_candidates(None, KEEP_WHOLE_UP_TO) == 0
    assert resolve_candidates(None, KEEP_WHOLE_UP_TO + 1) == DEFAULT_CANDIDATES
    assert resolve_candidates(50, 40) == 0 and resolve_candidates(0, 10**6) == 0
    assert SIC("a", 1000).candidates == 0 and "candidates" not in SIC("a", 1000).params
    big = SIC("a", KEEP_WHOLE_UP_TO + 1)
    assert big.candidates == DEFAULT_CANDIDATES and not hasattr(big._bank, "raw")
    with pytest.raises(ValueError, match="candidates must be >= 0"):
        SIC("a", 100, candidates=-1)


def test_the_method_string_takes_candidates_and_checks_them():
    m = build("music(a,b;candidates=30)", N)
    assert m.candidates == 30 and m.params["candidates"] == 30
    assert build("a_music(a,b;candidates=30)", N).candidates == 30
    assert parse("sic(a;candidates=0)").params == {"candidates": 0}
    with pytest.raises(ValueError, match="candidates=100001 is out of range"):
        check("sic(a;candidates=100001)", N)
    with pytest.raises(ValueError):
        parse("sic(a;candidates=-3)")


@pytest.mark.parametrize("fill", ["expected", "floor"])
def test_a_window_with_no_kept_place_reads_the_fill(fill, monkeypatch):
    """Frame 0 keeps places 0..4; frame 1 peaks at place 30, so its trajectory's window in frame 0
    (places 28..30) holds no kept place and reads the fill of frame 0's other places."""
    from service.vpr.sequence import bank

    monkeypatch.setattr(bank, "FILL", fill)
    rng = np.random.default_rng(5)
    n = 50
    v0 = rng.normal(0, 1, n).astype(np.float32)
    v0[:5] = 10 + np.arange(5, dtype=np.float32)
    v1 = rng.normal(0, 1, n).astype(np.float32)
    v1[30] = 20.0
    method = SIC("a", n, k=5, f=1, w=1, rule="theta", confidence="theta", candidates=5, clip="none")
    method.step({"a": v0})
    got = method.step({"a": v1})
    assert got.match == 30
    c0 = Candidates.from_vector(v0, 5)
    assert list(c0.ids) == [0, 1, 2, 3, 4]
    rest = np.delete(v0, c0.ids).astype(np.float64)
    # E[max of 3 standard normals] = 3 / (2 sqrt(pi)) (closed form), not the code's own table
    value = min(c0.floor, rest.mean() + 1.5 / np.sqrt(np.pi) * rest.std()) if fill == "expected" else c0.floor
    m1, s1 = moments(v1)
    assert got.confidence == pytest.approx((20.0 - m1) / s1 + (value - c0.mean) / c0.std, rel=1e-9)


def test_expected_maxima_are_the_normal_order_statistics():
    """Closed forms for k = 2, 3 (1 / sqrt(pi), 3 / (2 sqrt(pi))) and Harter's (1961) table for
    k = 4..7; Blom's approximation, used before, was 0.025 above at k = 2."""
    from service.vpr.sequence.sic import expected_maxima

    e = expected_maxima(7)
    assert e[0] == e[1] == 0.0
    np.testing.assert_allclose(e[2:4], [1 / np.sqrt(np.pi), 1.5 / np.sqrt(np.pi)], atol=1e-9)
    np.testing.assert_allclose(e[4:], [1.029375, 1.162964, 1.267206, 1.352178], atol=2e-6)
