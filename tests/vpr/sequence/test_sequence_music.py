"""MuSIC (thesis ch. 5.1.2): choice rules, failures, online == batch, persistence."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from service.vpr.sequence import MuSIC, build, from_matrices, replay
from tests.vpr.sequence.helpers import correct_rate, noisy_diagonal

Q = N = 300
PATH = np.arange(Q)


def heavy_tailed_pair() -> dict[str, np.ndarray]:
    """'good': Gaussian noise around the route; 'spiky': a weak route plus rare large spikes."""
    rng = np.random.default_rng(2)
    good = noisy_diagonal(Q, N, 0.6, seed=1)
    spiky = noisy_diagonal(Q, N, 0.3, seed=3) * 0.3
    spiky = spiky + (rng.random((Q, N)) < 0.01) * rng.exponential(3.0, (Q, N))
    return {"good": good, "spiky": spiky.astype(np.float32)}


def test_default_rule_is_the_tuning_choice_and_the_preset_the_thesis():
    """The rules' quality is measured on real data (tests/vpr/test_quality_realdata.py); here only
    which rule each parameter set uses."""
    from service.vpr.sequence import sic

    assert MuSIC(["a"], 10).rule == sic.DEFAULT_RULE  # tests/vpr/test_defaults.py: the tuning winner
    t = build("music(a,b;preset=thesis)", 10)
    assert (t.rule, t.clip, t.params["predict"], t.F) == ("theta", "none", False, 20)


def test_a_failing_technique_mid_sequence_is_skipped_and_reported():
    mats = {"a": noisy_diagonal(Q, N, 0.5, seed=1), "b": noisy_diagonal(Q, N, 0.5, seed=2)}

    def score(t, q):
        if t == "b" and 100 <= q < 140:
            raise RuntimeError("camera unplugged")
        if t == "b" and 140 <= q < 150:
            return None
        return mats[t][q]

    r = replay(MuSIC(["a", "b"], N), score, Q)
    for q in range(100, 150):
        assert r.results[q].failed == ("b",)
        assert r.results[q].technique == "a"
    assert "camera unplugged" in r.results[100].notes[0]
    assert r.results[99].failed == () and r.results[150].failed == ()
    assert correct_rate(r.matches[100:150], PATH[100:150]) > 0.9
    assert correct_rate(r.matches, PATH) > 0.9


def test_every_technique_failing_gives_a_predicted_match_with_no_confidence():
    mats = {"a": noisy_diagonal(50, 80, 0.3, seed=1)}
    m = MuSIC(["a"], 80)
    for q in range(20):
        m.step({"a": mats["a"][q]})
    r = m.step({"a": None})
    assert r.technique == "" and r.failed == ("a",) and r.confidence == float("-inf")
    assert r.match == 20 and not r.reliable
    r = m.step({})  # a wanted technique that is missing counts as failed too
    assert r.failed == ("a",) and "no vector" in r.notes[0]


def test_constant_vector_technique_is_not_chosen():
    mats = {"a": noisy_diagonal(60, 100, 0.5, seed=1), "b": noisy_diagonal(60, 100, 0.5, seed=2)}
    mats["b"][30] = 1.0
    r = replay(MuSIC(["a", "b"], 100, rule="theta"), from_matrices(mats), 60)
    assert r.techniques[30] == "a"
    assert any("constant" in n for n in r.results[30].notes)


def test_robot_carried_away_recovers():
    path = np.concatenate([np.arange(0, 100), np.arange(250, 300)])
    mats = {t: noisy_diagonal(150, 300, 0.6, seed=s, path=path) for s, t in enumerate("ab")}
    r = replay(MuSIC(["a", "b"], 300, f=20), from_matrices(mats), 150)
    ok = np.abs(r.matches - path) <= 1
    assert int(np.argmax(ok[100:])) <= 20 and ok[125:].mean() > 0.95


def test_batch_equals_online_and_state_round_trip():
    mats = heavy_tailed_pair()
    batch = replay(MuSIC(list(mats), N, f=15), from_matrices(mats), Q)
    m = MuSIC(list(mats), N, f=15)
    online = [m.step({t: mats[t][q] for t in m.wanted()}) for q in range(150)]
    state = copy.deepcopy(m.state_dict())
    online += [m.step({t: mats[t][q] for t in m.wanted()}) for q in range(150, Q)]
    assert batch.results == online
    resumed = MuSIC(list(mats), N, f=15)
    resumed.load_state_dict(state)
    assert [resumed.step({t: mats[t][q] for t in mats}) for q in range(150, Q)] == online[150:]
    with pytest.raises(ValueError):
        MuSIC(list(mats), N, f=15, rule="zmargin").load_state_dict(state)


def test_scores_and_result_fields():
    mats = heavy_tailed_pair()
    r = replay(MuSIC(list(mats), N), from_matrices(mats), 40)
    res = r.results[-1]
    assert set(res.scores) == {"good", "spiky"}
    assert res.active == ("good", "spiky") == res.next_wanted and not res.reselected
    d = res.to_dict()
    assert d["match"] == res.match and isinstance(d["ranked"], (list, tuple))
    assert r.technique_runs == 80


def test_reliability_flag_is_more_precise_than_the_matches():
    """The "agree" flag recomputed here from the matches alone (the definition: AGREE_FRAMES frames in
    a row within AGREE_TOL of the previous match + 1), and its precision on this route: measured
    0.987 at coverage 0.52 against 0.873 for all matches (margins 0.02 and 0.1)."""
    from service.vpr.sequence.base import AGREE_FRAMES, AGREE_TOL

    mats = {"a": noisy_diagonal(Q, N, 0.9, seed=4)}
    r = replay(MuSIC(["a"], N, f=10, reliable_frames=20, reliable_tol=1), from_matrices(mats), Q)
    ok = np.abs(r.matches - PATH) <= 1
    assert r.reliable.mean() >= 0.42 and ok[r.reliable].mean() >= 0.967 and ok.mean() <= 0.9
    for frames, tol in ((20, 1), (AGREE_FRAMES, AGREE_TOL), (5, 2)):
        r = replay(MuSIC(["a"], N, f=10, reliable_frames=frames, reliable_tol=tol), from_matrices(mats), Q)
        run, expect = 0, []
        for t, m in enumerate(r.matches.tolist()):
            run = run + 1 if t > 0 and abs(m - min(r.matches[t - 1] + 1, N - 1)) <= tol else 0
            expect.append(run >= frames)
        np.testing.assert_array_equal(r.reliable, expect)


def test_invalid_options():
    with pytest.raises(ValueError, match="rule"):
        MuSIC(["a"], 10, rule="vote")
    with pytest.raises(ValueError, match="duplicate"):
        MuSIC(["a", "a"], 10)
    with pytest.raises(ValueError):
        MuSIC([], 10)
    with pytest.raises(ValueError):
        MuSIC(["a"], 10, reliable_rule="gut")


def test_reversed_traversal_with_both_directions():
    path = np.arange(N - 1, -1, -1)
    mats = {t: noisy_diagonal(Q, N, 0.7, seed=s, path=path) for s, t in enumerate("ab")}
    r = replay(MuSIC(["a", "b"], N, directions="both"), from_matrices(mats), Q)
    assert correct_rate(r.matches, path) > 0.9
