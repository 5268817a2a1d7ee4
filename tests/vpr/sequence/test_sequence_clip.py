"""One SIC at every map size (sic.py ``clip``): with ``clip="floor"`` the whole-vector kernel and the
candidate-set kernel compute the same theta, on real similarity vectors at a size where both run."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.vpr.sequence.sic import SIC, SICBank

CORRIDOR = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "corridor" / "precomputed"


def _matrices() -> dict[str, np.ndarray]:
    if not CORRIDOR.is_dir():
        pytest.skip(f"real similarity matrices not found at {CORRIDOR} (../shared/data is absent)")
    return {name: np.load(CORRIDOR / f"{name}.npy") for name in ("HOG", "NetVLAD", "CALC")}


@pytest.mark.parametrize("m,k,w", [(20, 20, 1), (40, 20, 1), (30, 10, 2)])
def test_whole_and_candidate_kernels_agree_on_real_vectors(m, k, w):
    """Corridor's real HOG / NetVLAD / CALC vectors (111 places): whole vectors clipped at their m-th
    best value against candidate sets of m places, frame by frame, exactly (same float32 values)."""
    differs = 0
    for name, sim in _matrices().items():
        n = sim.shape[1]
        whole = SICBank(n, 1, k=k, f=10, w=w, candidates=0, clip="floor", clip_places=m)
        kept = SICBank(n, 1, k=k, f=10, w=w, candidates=m, clip="floor")
        unclipped = SICBank(n, 1, k=k, f=10, w=w, candidates=0, clip="none")
        for t, v in enumerate(sim):
            a = whole.observe(t, [0], [v])
            b = kept.observe(t, [0], [v])
            c = unclipped.observe(t, [0], [v])
            assert a.match[0] == b.match[0], (name, t)
            np.testing.assert_allclose(a.theta_m, b.theta_m, rtol=1e-12, atol=1e-12)
            np.testing.assert_array_equal(a.ranked, b.ranked)
            np.testing.assert_allclose(a.margin, b.margin, rtol=1e-12, atol=1e-12)
            differs += int(not np.isclose(a.theta_m[0], c.theta_m[0]))
    assert differs > 0  # the clip is not a no-op on these vectors


def test_clip_raises_windows_to_the_floor_by_hand():
    """Frame 0: places 0..2 high, the rest low; frame 1 peaks at place 8, so frame 0's window at
    place 7 (places 6..8) holds only low values and reads frame 0's 3rd best value instead."""
    n = 12
    v0 = np.array([9, 8, 7, 1, 2, 0, -5, -6, -4, 0, 1, 2], dtype=np.float32)
    v1 = np.zeros(n, dtype=np.float32)
    v1[8] = 10.0
    v1[3] = 1.0
    for clip, window_value in (("none", -4.0), ("floor", 7.0)):
        method = SIC("a", n, k=3, f=1, w=1, rule="theta", confidence="theta", clip=clip, candidates=0)
        method._bank.clip_m = 3 if clip == "floor" else 0  # 3 places (the default, 200, exceeds N here)
        method.step({"a": v0})
        got = method.step({"a": v1})
        assert got.match == 8
        m0, s0 = v0.astype(np.float64).mean(), v0.astype(np.float64).std()
        m1, s1 = v1.astype(np.float64).mean(), v1.astype(np.float64).std()
        assert got.confidence == pytest.approx((10.0 - m1) / s1 + (window_value - m0) / s0, rel=1e-9)


def test_bad_clip_is_refused():
    with pytest.raises(ValueError, match="clip must be one of"):
        SIC("a", 10, clip="zero")


def test_both_kernels_agree_with_predicted_places_on_real_vectors():
    sim = _matrices()["HOG"]
    n = sim.shape[1]
    whole = SICBank(n, 1, k=10, f=10, w=1, candidates=0, clip="floor", clip_places=20, predict=True)
    kept = SICBank(n, 1, k=10, f=10, w=1, candidates=20, clip="floor", predict=True)
    for t, v in enumerate(sim):
        a, b = whole.observe(t, [0], [v]), kept.observe(t, [0], [v])
        assert a.match[0] == b.match[0], t
        np.testing.assert_allclose(a.theta_m, b.theta_m, rtol=1e-12, atol=1e-12)


def test_predicted_places_recover_a_true_place_outside_the_top_k():
    """A route 0, 1, 2, ...: the true place is the best of every frame but frames 10..14 (fog), where
    it sits below K decoys. Without prediction SIC can only choose among the decoys there; with the
    previous match + 1 +- W among the candidates, the history carries the true place through."""
    rng = np.random.default_rng(3)
    n, k = 300, 5
    frames = []
    for t in range(25):
        v = rng.normal(0, 1, n).astype(np.float32)
        if 10 <= t <= 14:
            v[t] = 1.0
            v[200 + rng.choice(50, size=k, replace=False)] = 4.0  # K decoys, far away
        else:
            v[t] = 6.0
        frames.append(v)
    for predict, want in ((False, False), (True, True)):
        method = SIC("a", n, k=k, f=8, w=1, predict=predict)
        got = [method.step({"a": v}).match for v in frames]
        assert all(abs(got[t] - t) <= 1 for t in range(10)), got
        assert all(abs(got[t] - t) <= 1 for t in range(10, 15)) is want, got


@pytest.mark.parametrize("predict", [False, True])
def test_a_truncated_history_equals_a_method_that_saw_only_those_frames(predict):
    """``evaluate(history=h)`` (A-MuSIC's equal-history selection) gives what a fresh MuSIC fed only
    the last h frames gives; evaluating the same frame ``again`` in full then gives the full result."""
    from service.vpr.sequence import MuSIC

    mats = _matrices()
    names = list(mats)
    n = mats["HOG"].shape[1]
    full = MuSIC(names, n, f=12, predict=predict)
    ref = MuSIC(names, n, f=12, predict=predict)
    h = 5
    for t in range(40):
        row = {k: m[t] for k, m in mats.items()}
        fresh = MuSIC(names, n, f=12, predict=predict)
        for s in range(max(0, t - h + 1), t):  # the frames before t within the history
            fresh.evaluate({k: m[s] for k, m in mats.items()}, names)
        got = fresh.evaluate(row, names)
        short = full.evaluate(row, names, history=h)
        if not predict or t < h:  # with prediction, the fresh method's first frame has no previous match
            assert (short.technique, short.match) == (got.technique, got.match), t
            assert short.scores == pytest.approx(got.scores, rel=1e-9)
        again = full.evaluate(row, names, again=True)
        whole = ref.evaluate(row, names)
        assert (again.technique, again.match, again.scores) == (whole.technique, whole.match, whole.scores), t


def test_a_music_equal_history_selection_runs_and_bad_values_are_refused():
    from service.vpr.sequence import AMuSIC, build

    mats = _matrices()
    n = mats["HOG"].shape[1]
    a = AMuSIC(list(mats), n, f=10, select_frames=5, select_history="equal")
    for t in range(30):
        a.step({k: m[t] for k, m in mats.items()})
    assert a.params["select_history"] == "equal"
    assert build("a_music(HOG,CALC;select_history=equal)", n).select_history == "equal"
    with pytest.raises(ValueError, match="select_history must be one of"):
        AMuSIC(list(mats), n, select_history="longest")
