"""A-MuSIC (thesis ch. 5.1.3, Eq. 5.4-5.6): selection, trigger, budget, failures, persistence."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from service.vpr.sequence import AMuSIC, MuSIC, build, from_matrices, replay
from service.vpr.sequence import a_music as am
from tests.vpr.sequence.helpers import correct_rate, noisy_diagonal

Q = N = 300
PATH = np.arange(Q)
F = 20
#: the settings these tests were written for (selection of F frames, zmargin, the unclipped SIC without
#: predicted places); the defaults are tested in test_the_default_selection_is_shorter_than_f... and
#: tests/vpr/test_defaults.py
OLD = dict(f=F, w=1, select_frames=F, rule="zmargin", confidence="score", clip="none", predict=False)


def three_techniques(degrade_at: int | None = None) -> dict[str, np.ndarray]:
    """'good' follows the route closely, 'ok' less so, 'bad' is noise. With ``degrade_at``, 'good'
    turns into noise from that frame on (a change of environment)."""
    good = noisy_diagonal(Q, N, 0.35, seed=1)
    if degrade_at is not None:
        rng = np.random.default_rng(5)
        good[degrade_at:] = rng.standard_normal((Q - degrade_at, N)).astype(np.float32)
    return {"good": good, "ok": noisy_diagonal(Q, N, 0.8, seed=2),
            "bad": np.random.default_rng(3).standard_normal((Q, N)).astype(np.float32)}


def test_thesis_preset_is_table_5_2_and_the_default_is_the_tuning_choice():
    t = build("a_music(x,y;preset=thesis)", 10)
    assert (t.params["k"], t.F, t.params["w"], t.E, t.P) == (200, 25, 3, 0.7, 0.01)  # Table 5.2, best ratio
    assert (t.params["rule"], t.params["confidence"], t.error) == ("theta", "theta", "theta")
    a = AMuSIC(["x", "y"], 10)
    assert (a.params["k"], a.F, a.params["w"], a.E, a.P, a.error) == (
        am.DEFAULT_K, am.DEFAULT_F, am.DEFAULT_W, am.DEFAULT_E, am.DEFAULT_P, am.DEFAULT_ERROR)
    assert a.params != t.params


def test_first_selection_runs_everything_then_only_the_useful():
    mats = three_techniques()
    a = AMuSIC(list(mats), N, **OLD, e=0.7, error="current")
    r = replay(a, from_matrices(mats), Q)
    for q in range(F):
        assert r.results[q].reselected and r.results[q].active == ("good", "ok", "bad")
    assert r.results[F - 1].next_wanted == ("good",)
    assert all(res.active == ("good",) for res in r.results[F:])
    assert r.reselections == 0 and r.reselection_frames == list(range(F))
    assert r.technique_runs == 3 * F + (Q - F)
    assert r.runs_per_technique == {"good": Q, "ok": F, "bad": F}
    assert correct_rate(r.matches, PATH) > 0.95


def test_degradation_triggers_a_reselection_with_all_techniques():
    mats = three_techniques(degrade_at=150)
    r = replay(AMuSIC(list(mats), N, **OLD, e=0.7, p=0.01, error="current"), from_matrices(mats), Q)
    assert r.reselections >= 1
    start = min(q for q in r.reselection_frames if q >= F)
    assert 150 <= start <= 150 + 2 * F          # noticed within two test windows
    assert r.results[start].active == ("good", "ok", "bad")
    assert "ok" in r.results[-1].active  # ("good" may stay: it still had its old history early in the re-selection)
    assert correct_rate(r.matches[start + F + 5:], PATH[start + F + 5:]) > 0.85


def test_thesis_error_also_finds_the_degradation_but_triggers_spuriously():
    """epsilon = -theta_m/(F+1) (docs/design.md, "A-MuSIC") is a moving sum over F+1 frames: consecutive errors
    are strongly autocorrelated, which the t-test does not know, so it also fires on a steady route.
    The ``current`` error (the f = 0 term only) does not have that problem."""
    steady = three_techniques()
    sf = from_matrices(steady)
    thesis = replay(AMuSIC(list(steady), N, **OLD, error="theta"), sf, Q)
    current = replay(AMuSIC(list(steady), N, **OLD, error="current"), sf, Q)
    assert thesis.reselections > current.reselections == 0
    changed = three_techniques(degrade_at=150)
    r = replay(AMuSIC(list(changed), N, **OLD, error="theta"), from_matrices(changed), Q)
    assert any(150 <= q <= 150 + 2 * F for q in r.reselection_frames)
    assert "good" not in r.results[-1].active


def test_fewer_runs_than_music_on_a_steady_route():
    mats = three_techniques()
    sf = from_matrices(mats)
    music = replay(MuSIC(list(mats), N, **{k: v for k, v in OLD.items() if k != "select_frames"}), sf, Q)
    adaptive = replay(AMuSIC(list(mats), N, **OLD, error="current"), sf, Q)
    assert adaptive.technique_runs <= 0.6 * music.technique_runs
    assert correct_rate(adaptive.matches, PATH) >= correct_rate(music.matches, PATH) - 0.02


def test_latency_budget_keeps_the_best_that_fits():
    mats = three_techniques()
    costs = {"good": 30.0, "ok": 5.0, "bad": 1.0}
    a = AMuSIC(list(mats), N, **OLD, e=0.9, costs=costs, budget_ms=10.0)
    # 'good' alone exceeds the budget: it is left out of selections too
    assert a.wanted() == ["ok", "bad"]
    r = replay(a, from_matrices(mats), 60)
    assert a.active == ("ok",)  # MuSIC chose 'ok' on every selection frame: rho = 1 >= E alone
    assert all(sum(costs[t] for t in res.active) <= 10.0 for res in r.results)
    # a measured cost that breaks the budget re-fits the subset at once
    a2 = AMuSIC(list(mats), N, **OLD, e=0.9, costs={"good": 5.0, "ok": 5.0, "bad": 1.0}, budget_ms=10.0)
    replay(a2, from_matrices(mats), F + 1)
    assert "good" in a2.active
    a2.update_cost("good", 50.0)
    assert "good" not in a2.active and a2.planned_cost_ms() <= 10.0
    with pytest.raises(ValueError, match="missing"):
        AMuSIC(["a", "b"], 10, costs={"a": 1.0}, budget_ms=5)
    with pytest.raises(ValueError):
        a2.update_cost("nope", 1.0)


def test_selection_never_empty_when_nothing_fits():
    a = AMuSIC(["a", "b"], 50, f=5, w=1, costs={"a": 20.0, "b": 30.0}, budget_ms=10.0)
    assert a.wanted() == ["a"]  # the cheapest one
    S = noisy_diagonal(20, 50, 0.3, seed=0)
    r = replay(a, lambda t, q: S[q], 20)
    assert all(res.active == ("a",) for res in r.results)


def test_an_active_technique_failing_keeps_the_session_going():
    mats = three_techniques()
    a = AMuSIC(list(mats), N, **OLD, e=0.99, error="current")   # keeps 'good' and 'ok' active

    def score(t, q):
        if t == "good" and 100 <= q < 110:
            return None
        return mats[t][q]

    r = replay(a, score, Q)
    active = r.results[99].active
    assert "good" in active and len(active) >= 2
    for q in range(100, 110):
        assert r.results[q].failed == ("good",) and r.results[q].technique != "good"
    assert correct_rate(r.matches, PATH) > 0.9


def test_all_active_failing_starts_a_reselection():
    mats = three_techniques()
    a = AMuSIC(list(mats), N, **OLD, e=0.7, error="current")

    def score(t, q):
        if t == "good" and q == 100:
            raise OSError("gpu lost")
        return mats[t][q]

    r = replay(a, score, Q)
    assert r.results[100].technique == "" and r.results[100].failed == ("good",)
    assert r.results[101].reselected and r.results[101].active == ("good", "ok", "bad")
    assert r.reselections == 1


def _assert_plain(obj):
    """JSON-able values and numpy arrays only."""
    if isinstance(obj, np.ndarray):
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            assert isinstance(k, str)
            _assert_plain(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _assert_plain(v)
    else:
        json.dumps(obj)


def test_state_dict_round_trip_resumes_identically():
    mats = three_techniques(degrade_at=150)
    sf = from_matrices(mats)
    kw = dict(f=F, w=1, e=0.7, costs={"good": 3.0, "ok": 2.0, "bad": 1.0})
    ref = AMuSIC(list(mats), N, **kw)
    full = replay(ref, sf, Q).results
    for cut in (5, F, 120, 170, 185):  # inside the first selection, steady, inside a re-selection
        a = AMuSIC(list(mats), N, **kw)
        first = replay(a, sf, cut).results
        state = copy.deepcopy(a.state_dict())
        _assert_plain(state)
        b = AMuSIC(list(mats), N, **kw)
        b.load_state_dict(state)
        rest = [b.step({t: mats[t][q] for t in b.wanted()}) for q in range(cut, Q)]
        assert first + rest == full, cut
    with pytest.raises(ValueError):
        AMuSIC(list(mats), N, f=F + 1, w=1).load_state_dict(state)


def test_batch_replay_equals_online():
    mats = three_techniques(degrade_at=150)
    batch = replay(AMuSIC(list(mats), N, **OLD), from_matrices(mats), Q)
    a = AMuSIC(list(mats), N, **OLD)
    online = []
    for q in range(Q):
        online.append(a.step({t: mats[t][q] for t in a.wanted()}))
    assert batch.results == online
    assert a.reselections == batch.reselections


def test_invalid_parameters():
    for bad in (dict(e=0.0), dict(e=1.5), dict(p=0.0), dict(p=1.0), dict(f=0), dict(budget_ms=-1)):
        with pytest.raises(ValueError):
            AMuSIC(["a", "b"], 10, costs={"a": 1, "b": 1}, **bad)
    with pytest.raises(ValueError):
        AMuSIC(["a"], 10, costs={"a": float("nan")})
    with pytest.raises(ValueError, match="unknown"):
        AMuSIC(["a"], 10, colour="red")
    with pytest.raises(ValueError, match="error"):
        AMuSIC(["a"], 10, error="guess")


def test_robot_carried_away_recovers_and_small_maps_work():
    path = np.concatenate([np.arange(0, 150), np.arange(220, 290)])
    mats = {t: noisy_diagonal(220, N, noise, seed=s, path=path)
            for s, (t, noise) in enumerate((("good", 0.35), ("ok", 0.8)))}
    r = replay(AMuSIC(list(mats), N, **OLD, error="current"), from_matrices(mats), 220)
    ok = np.abs(r.matches - path) <= 1
    assert int(np.argmax(ok[150:])) <= F and ok[150 + F:].mean() > 0.95
    small = {t: noisy_diagonal(60, 8, 0.2, seed=s, path=np.arange(60) % 8) for s, t in enumerate("ab")}
    rs = replay(AMuSIC(["a", "b"], 8, f=10, w=1), from_matrices(small), 60)   # N = 8 < K = 200
    assert rs.ranked.shape == (60, 10) and (rs.ranked[:, 8:] == -1).all()


def test_the_default_selection_is_shorter_than_f_and_the_first_test_waits_two_windows():
    """The defaults (no options): a selection of DEFAULT_SELECT_FRAMES frames with every technique,
    then only the chosen ones; ``ch`` stays empty for the first F steady frames (the selection is
    shorter than F, so it cannot pair with them), and only the F after those can trigger a re-selection.
    With 'good' degraded from the end of the selection on, the re-selection starts exactly at frame
    select_frames + 2F (the first t-test), not before."""
    S, f = am.DEFAULT_SELECT_FRAMES, am.DEFAULT_F
    assert S is not None and S < f  # the path this test covers
    q = S + 2 * f + 40
    good = noisy_diagonal(q, N, 0.35, seed=1)
    good[S + f:] = np.random.default_rng(5).standard_normal((q - S - f, N)).astype(np.float32)
    mats = {"good": good, "bad": np.random.default_rng(3).standard_normal((q, N)).astype(np.float32)}
    a = AMuSIC(list(mats), N)
    assert (a.F, a.select_frames) == (f, S)
    r = replay(a, from_matrices(mats), q)
    assert [res.reselected for res in r.results[:S]] == [True] * S
    assert r.results[S - 1].next_wanted == ("good",)
    first = next(i for i in range(S, q) if r.results[i].reselected)
    assert first == S + 2 * f, first
