"""SIC (thesis Eq. 5.1-5.3): definition, edge cases, online == batch, persistence."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from service.vpr.sequence import MuSIC, SIC, SICBank, from_matrices, replay
from service.vpr.sequence.base import FrameResult
from tests.vpr.sequence.helpers import brute_sic, correct_rate, noisy_diagonal


def _run_bank(bank: SICBank, frames: list[np.ndarray | None]):
    out = []
    for t, v in enumerate(frames):
        out.append(None if v is None else bank.observe(t, [0], [v]))
    return out


@pytest.mark.parametrize("n,k,f,w,both", [
    (50, 200, 5, 1, False),    # N < K
    (300, 20, 8, 1, False),
    (300, 20, 8, 3, False),
    (300, 20, 8, 0, False),
    (120, 15, 6, 2, True),     # both directions
    (40, 40, 12, 1, False),    # F longer than parts of the map (empty windows at the start)
])
@pytest.mark.parametrize("use_wmax", [True, False])
def test_bank_matches_the_definition(n, k, f, w, both, use_wmax):
    rng = np.random.default_rng(n + k + f + w)
    frames: list[np.ndarray | None] = [rng.standard_normal(n) for _ in range(30)]
    frames[7] = None   # the technique did not run on these frames: their terms are skipped
    frames[8] = None
    bank = SICBank(n, 1, k=k, f=f, w=w, directions="both" if both else "forward")
    bank.use_wmax = use_wmax
    bank.reset()
    outs = _run_bank(bank, frames)
    for t, out in enumerate(outs):
        if out is None:
            continue
        m, theta_m, _ = brute_sic(frames[:t + 1], k, f, w, both)
        assert out.match[0] == m, t
        assert out.theta_m[0] == pytest.approx(theta_m, rel=1e-9, abs=1e-9)
        assert out.ranked[0, 0] == m
        assert out.n_frames[0] == sum(1 for v in frames[max(0, t - f):t + 1] if v is not None)


def test_both_gather_paths_are_identical():
    S = noisy_diagonal(80, 400, 0.8, seed=3)
    results = []
    for use_wmax in (True, False):
        bank = SICBank(400, 1, k=50, f=10, w=2)
        bank.use_wmax = use_wmax
        bank.reset()
        outs = _run_bank(bank, list(S))
        results.append([(o.match[0], o.theta_m[0], tuple(o.ranked[0])) for o in outs])
    assert results[0] == results[1]


def test_first_frame_is_the_best_current_similarity():
    rng = np.random.default_rng(0)
    v = rng.standard_normal(500)
    for w in (0, 1, 3):
        r = SIC("t", 500, w=w).step({"t": v})
        assert r.match == int(np.argmax(v))  # ties in theta go to the better current similarity
        assert r.frame == 0 and r.ranked[0] == r.match and len(r.ranked) == 10


def test_sic_beats_single_frame_on_a_noisy_route():
    S = noisy_diagonal(200, 200, 0.7, seed=5)
    path = np.arange(200)
    single = correct_rate(S.argmax(1), path)
    r = replay(SIC("t", 200), from_matrices({"t": S}), 200)
    assert single < 0.5
    assert correct_rate(r.matches, path) > 0.9
    # ranked: top-10 by theta, first is the match, all distinct
    assert (r.ranked[:, 0] == r.matches).all()
    assert all(len(set(row)) == 10 for row in r.ranked)


def test_n_smaller_than_k_and_than_ten():
    S = noisy_diagonal(30, 7, 0.1, seed=1, path=np.arange(30) % 7)
    r = replay(SIC("t", 7, k=200), from_matrices({"t": S}), 30)
    assert r.ranked.shape == (30, 10)
    assert (r.ranked[:, 7:] == -1).all()                    # padded: only 7 places exist
    assert all(sorted(row[:7]) == list(range(7)) for row in r.ranked)


def test_k_below_ten_pads_ranked_with_current_similarity():
    S = noisy_diagonal(40, 100, 0.3, seed=2)
    r = replay(SIC("t", 100, k=3), from_matrices({"t": S}), 40)
    assert all(len(set(row)) == 10 and -1 not in row for row in r.ranked)


def test_refine_recovers_the_place_inside_a_wide_window():
    S = noisy_diagonal(300, 300, 0.5, seed=7, width=0.7)
    path = np.arange(300)
    plain = replay(SIC("t", 300, w=3, f=25, clip="none", predict=False), from_matrices({"t": S}), 300)
    refined = replay(SIC("t", 300, w=3, f=25, refine=True, clip="none", predict=False), from_matrices({"t": S}), 300)
    assert np.all(np.abs(refined.matches - plain.matches) <= 3)  # never leaves the window
    assert correct_rate(refined.matches, path, tol=0) > correct_rate(plain.matches, path, tol=0)


def test_nan_and_constant_vectors():
    S = noisy_diagonal(60, 100, 0.3, seed=4).astype(np.float64)
    S[20, :50] = np.nan          # partly NaN: repaired (NaN = least similar)
    S[30] = 0.5                  # constant: no information, history carries the match
    S[40] = np.nan               # all NaN: the technique failed on that frame
    sic = SIC("t", 100)
    res = [sic.step({"t": S[q]}) for q in range(60)]
    assert any("non-finite" in n for n in res[20].notes) and res[20].failed == ()
    assert abs(res[20].match - 20) <= 1
    assert any("constant" in n for n in res[30].notes)
    assert abs(res[30].match - 30) <= 1   # predicted from the previous frames
    assert res[40].failed == ("t",) and res[40].confidence == float("-inf")
    assert res[40].match == 40            # previous match moved one place forward
    assert abs(res[41].match - 41) <= 1 and abs(res[59].match - 59) <= 1


def test_constant_vector_on_the_first_frame_is_flagged_not_crashing():
    r = SIC("t", 50).step({"t": np.ones(50)})
    assert r.technique == "t" and 0 <= r.match < 50 and not r.reliable


def test_wrong_shape_is_a_failure_and_unknown_technique_an_error():
    sic = SIC("t", 50)
    r = sic.step({"t": np.zeros(49)})
    assert r.failed == ("t",) and "shape" in r.notes[0]
    with pytest.raises(ValueError, match="unknown technique"):
        sic.step({"other": np.zeros(50)})


def test_robot_carried_to_a_distant_place_recovers_within_f_frames():
    path = np.concatenate([np.arange(0, 60), np.arange(200, 260)])
    S = noisy_diagonal(120, 300, 0.6, seed=11, path=path)
    f = 20
    r = replay(SIC("t", 300, f=f), from_matrices({"t": S}), 120)
    ok = np.abs(r.matches - path) <= 1
    assert ok[30:60].mean() > 0.9
    assert ok[60 + f:].all() or ok[60 + f:].mean() > 0.95   # back on track within ~F frames
    first_ok = 60 + int(np.argmax(ok[60:]))
    assert first_ok - 60 <= f


def test_reversed_traversal_needs_both_directions():
    path = np.arange(199, -1, -1)
    S = noisy_diagonal(200, 200, 0.7, seed=13, path=path)
    single = correct_rate(S.argmax(1), path)
    fwd = replay(SIC("t", 200), from_matrices({"t": S}), 200)
    both = replay(SIC("t", 200, directions="both"), from_matrices({"t": S}), 200)
    # forward-only SIC (the thesis) gets no help from the sequence on a reversed route
    assert correct_rate(fwd.matches, path) < single + 0.15
    assert correct_rate(both.matches, path) > 0.9


def test_batch_replay_equals_online_steps():
    S = noisy_diagonal(80, 150, 0.6, seed=21)
    batch = replay(SIC("t", 150, f=10), from_matrices({"t": S}), 80)
    sic = SIC("t", 150, f=10)
    online = [sic.step({"t": S[q]}) for q in range(80)]
    assert batch.results == online
    assert batch.technique_runs == 80 and batch.reselections == 0


def test_sic_is_music_over_one_technique():
    S = noisy_diagonal(60, 120, 0.6, seed=8)
    a = replay(SIC("t", 120, f=12, w=2), from_matrices({"t": S}), 60)
    b = replay(MuSIC(["t"], 120, f=12, w=2), from_matrices({"t": S}), 60)
    assert a.results == b.results


def test_state_dict_round_trip_resumes_identically():
    S = noisy_diagonal(90, 150, 0.6, seed=9)
    ref = SIC("t", 150, f=10)
    first = [ref.step({"t": S[q]}) for q in range(40)]
    state = copy.deepcopy(ref.state_dict())
    rest = [ref.step({"t": S[q]}) for q in range(40, 90)]
    resumed = SIC("t", 150, f=10)
    resumed.load_state_dict(state)
    assert [resumed.step({"t": S[q]}) for q in range(40, 90)] == rest
    assert isinstance(first[0], FrameResult)
    with pytest.raises(ValueError):
        SIC("t", 150, f=11).load_state_dict(state)
    with pytest.raises(ValueError):
        SIC("t", 151, f=10).load_state_dict(state)


def test_reset_starts_a_new_sequence():
    S = noisy_diagonal(30, 80, 0.5, seed=2)
    sic = SIC("t", 80)
    a = [sic.step({"t": S[q]}) for q in range(30)]
    sic.reset()
    b = [sic.step({"t": S[q]}) for q in range(30)]
    assert a == b


def test_invalid_parameters():
    with pytest.raises(ValueError):
        SIC("t", 10, k=0)
    with pytest.raises(ValueError):
        SIC("t", 10, directions="sideways")
    with pytest.raises(ValueError):
        SIC("t", 0)
