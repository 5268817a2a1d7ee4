"""SeqSLAM and MPF baselines: online, past frames only, edge cases, persistence."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from service.vpr.sequence import MPF, SeqSLAM, from_matrices, replay
from service.vpr.sequence.seqslam import contrast_enhance
from tests.vpr.sequence.helpers import correct_rate, noisy_diagonal

Q = N = 250
PATH = np.arange(Q)


def test_contrast_enhancement_is_a_local_zscore():
    rng = np.random.default_rng(0)
    d = rng.random(40)
    out = contrast_enhance(d, 10)
    for i in (0, 3, 20, 39):
        win = d[max(0, i - 5):min(39, i + 5) + 1]
        assert out[i] == pytest.approx((d[i] - win.mean()) / win.std(ddof=1))
    assert (contrast_enhance(np.ones(30), 10) == 0).all()


def test_seqslam_beats_single_frame_and_uses_only_the_past():
    S = noisy_diagonal(Q, N, 0.7, seed=1)
    single = correct_rate(S.argmax(1), PATH)
    r = replay(SeqSLAM("sad", N), from_matrices({"sad": S}), Q)
    assert correct_rate(r.matches, PATH) > single + 0.3
    # past only: the result of frame q does not change when later frames change
    S2 = S.copy()
    S2[150:] = np.random.default_rng(9).standard_normal((Q - 150, N))
    r2 = replay(SeqSLAM("sad", N), from_matrices({"sad": S2}), Q)
    assert r2.results[:150] == r.results[:150]


def test_seqslam_velocity_range():
    path = np.minimum((np.arange(Q) * 1.2).astype(int), N - 1)  # faster than the map
    S = noisy_diagonal(Q, N, 0.5, seed=2, path=path)
    r = replay(SeqSLAM("t", N), from_matrices({"t": S}), 200)
    single = correct_rate(S[:200].argmax(1), path[:200], tol=2)
    assert correct_rate(r.matches, path[:200], tol=2) > single + 0.25


def test_seqslam_first_frames_failures_and_state():
    S = noisy_diagonal(60, 80, 0.4, seed=3)
    s = SeqSLAM("t", 80)
    r0 = s.step({"t": S[0]})
    assert 0 <= r0.match < 80 and r0.frame == 0 and r0.failed == ()
    for q in range(1, 30):
        s.step({"t": S[q]})
    bad = s.step({"t": None})
    assert bad.failed == ("t",) and bad.confidence == float("-inf")
    state = copy.deepcopy(s.state_dict())
    rest = [s.step({"t": S[q]}) for q in range(31, 60)]
    s2 = SeqSLAM("t", 80)
    s2.load_state_dict(state)
    assert [s2.step({"t": S[q]}) for q in range(31, 60)] == rest
    assert abs(rest[-1].match - 59) <= 1
    with pytest.raises(ValueError):
        SeqSLAM("t", 80, ds=5).load_state_dict(state)
    with pytest.raises(ValueError):
        s.step({"u": S[0]})


def test_mpf_fuses_techniques():
    mats = {t: noisy_diagonal(Q, N, 1.0, seed=s) for s, t in enumerate("abc")}
    singles = [correct_rate(m.argmax(1), PATH) for m in mats.values()]
    r = replay(MPF(list(mats), N), from_matrices(mats), Q)
    assert correct_rate(r.matches, PATH) > max(singles) + 0.3
    assert r.technique_runs == 3 * Q
    assert r.results[-1].technique == "a+b+c"


def test_mpf_failures_carried_robot_and_state():
    path = np.concatenate([np.arange(0, 100), np.arange(180, 230)])
    mats = {t: noisy_diagonal(150, N, 0.6, seed=s, path=path) for s, t in enumerate("ab")}

    def score(t, q):
        if t == "b" and 40 <= q < 60:
            raise RuntimeError("down")
        return mats[t][q]

    m = MPF(["a", "b"], N)
    r = replay(m, score, 150)
    assert all(r.results[q].failed == ("b",) for q in range(40, 60))
    ok = np.abs(r.matches - path) <= 1
    assert ok[40:60].mean() > 0.7
    assert int(np.argmax(ok[100:])) <= 20 and ok[125:].mean() > 0.9
    m2 = MPF(["a", "b"], N)
    replay(m2, score, 70)
    state = copy.deepcopy(m2.state_dict())
    m3 = MPF(["a", "b"], N)
    m3.load_state_dict(state)
    assert [m3.step({t: score(t, q) for t in "ab"}) for q in range(70, 150)] == r.results[70:]
    # every technique failing: no confidence, the session goes on
    m4 = MPF(["a"], N)
    assert m4.step({"a": None}).confidence == float("-inf")
    assert m4.step({"a": mats["a"][1]}).failed == ()


@pytest.mark.parametrize("method", [lambda: SeqSLAM("a", N), lambda: MPF(["a"], N)])
def test_batch_equals_online(method):
    S = noisy_diagonal(80, N, 0.6, seed=4)
    batch = replay(method(), from_matrices({"a": S}), 80)
    m = method()
    assert [m.step({"a": S[q]}) for q in range(80)] == batch.results
    m.reset()
    assert [m.step({"a": S[q]}) for q in range(80)] == batch.results


def test_invalid_parameters():
    with pytest.raises(ValueError):
        SeqSLAM("a", 10, ds=0)
    with pytest.raises(ValueError):
        SeqSLAM("a", 10, vmin=1.3, vmax=1.2)
    with pytest.raises(ValueError):
        MPF(["a", "a"], 10)
    with pytest.raises(ValueError):
        MPF(["a"], 10, seq_len=0)


def test_agreement_flag_of_the_baselines():
    S = noisy_diagonal(Q, N, 0.5, seed=6)
    for method in (SeqSLAM("a", N), MPF(["a"], N)):
        r = replay(method, from_matrices({"a": S}), Q)
        ok = np.abs(r.matches - PATH) <= 1
        assert 0.3 < r.reliable.mean() < 1.0 and ok[r.reliable].mean() >= ok.mean()
        assert not r.reliable[:5].any()   # needs 5 agreeing frames first
