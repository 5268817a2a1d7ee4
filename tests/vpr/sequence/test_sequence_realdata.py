"""The sequence layer on real technique outputs: corridor (VPR-Bench's precomputed HOG, CoHOG, CALC
and NetVLAD similarity matrices, read in place from ../shared/data; skipped when absent).

The same figures, and more configurations, are printed by ``benchmarks/sequence_corridor.py``.
"""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr.metrics import GroundTruth, evaluate_similarity
from service.vpr.sequence import MPF, SIC, AMuSIC, MuSIC, SeqSLAM, build, from_matrices, replay

pytestmark = pytest.mark.realdata

TECHNIQUES = ("HOG", "CoHOG", "CALC", "NetVLAD")
METRICS = ("recall_at_1", "auc_vprbench", "auc")


@pytest.fixture(scope="module")
def corridor():
    from tests.support import shared_data

    root = shared_data("corridor")
    mats = {t: np.load(root / "precomputed" / f"{t}.npy") for t in TECHNIQUES}
    gt = GroundTruth.from_json(root / "ground_truth.json")
    return mats, gt


def _eval(method, mats, gt):
    r = replay(method, from_matrices(mats), gt.n_queries)
    return r, r.evaluate(gt)


def test_sic_raises_every_technique_above_single_frame(corridor):
    mats, gt = corridor
    n = gt.n_references
    for t in TECHNIQUES:
        single = evaluate_similarity(mats[t], gt)
        for kw in (dict(k=200, f=20, w=1), dict()):   # the thesis's K, F, W; the defaults
            _, seq = _eval(SIC(t, n, **kw), mats, gt)
            for key in METRICS:
                assert seq[key] > single[key], (t, kw, key, seq[key], single[key])


def test_music_at_least_as_good_as_the_best_sic(corridor):
    mats, gt = corridor
    n = gt.n_references
    for kw in (dict(k=200, f=20, w=1), dict(k=200, f=25, w=1)):
        best = {key: max(_eval(SIC(t, n, **kw), mats, gt)[1][key] for t in TECHNIQUES) for key in METRICS}
        for rule in ("theta", "zmargin"):
            _, m = _eval(MuSIC(TECHNIQUES, n, rule=rule, **kw), mats, gt)
            for key in METRICS:
                assert m[key] >= best[key] - 1e-12, (kw, rule, key)


def test_a_music_saves_technique_runs(corridor):
    """The defaults (selection stages of DEFAULT_SELECT_FRAMES = 10 frames with all four techniques,
    then the chosen ones) run 242 of MuSIC's 444 technique evaluations on this 111-frame route (55%),
    at MuSIC's quality (R@1 1.000 both); F = 25 instead of 80 changes nothing here. Thresholds: the
    measured share + 0.05, MuSIC's quality - 0.02."""
    mats, gt = corridor
    n = gt.n_references
    music_r, music = _eval(MuSIC(TECHNIQUES, n), mats, gt)
    assert music_r.technique_runs == 4 * gt.n_queries
    for kw in (dict(), dict(f=25)):
        a_r, a = _eval(AMuSIC(TECHNIQUES, n, **kw), mats, gt)
        assert a_r.technique_runs <= 0.60 * music_r.technique_runs, (kw, a_r.technique_runs)
        for key in METRICS:
            assert a[key] >= music[key] - 0.02, (kw, key)
    # the thesis's own configuration (Table 5.2) runs more on this short route: 111 frames against a
    # 25-frame selection window with all four techniques
    thesis_r, _ = _eval(build("a_music(HOG,CoHOG,CALC,NetVLAD;preset=thesis)", n), mats, gt)
    assert thesis_r.technique_runs < music_r.technique_runs


def test_baselines_beside_them(corridor):
    mats, gt = corridor
    n = gt.n_references
    _, music = _eval(MuSIC(TECHNIQUES, n, k=200, f=25, w=1), mats, gt)
    _, mpf = _eval(MPF(TECHNIQUES, n), mats, gt)
    best_single = max(evaluate_similarity(mats[t], gt)["recall_at_1"] for t in TECHNIQUES)
    assert mpf["recall_at_1"] > best_single
    assert music["recall_at_1"] >= mpf["recall_at_1"]
    seqslam, single = {}, {}
    for t in TECHNIQUES:
        _, seq = _eval(SeqSLAM(t, n), mats, gt)
        _, sic = _eval(SIC(t, n, k=200, f=20, w=1), mats, gt)
        seqslam[t], single[t] = seq["recall_at_1"], evaluate_similarity(mats[t], gt)["recall_at_1"]
        assert sic["recall_at_1"] >= seq["recall_at_1"], t   # thesis Table 5.3's finding, here too
    # SeqSLAM's own gain (measured: mean R@1 0.613 against 0.525 single frame; NetVLAD 0.883)
    assert np.mean(list(seqslam.values())) >= np.mean(list(single.values())) + 0.05, (seqslam, single)
    assert seqslam["NetVLAD"] >= 0.85


def test_budget_on_real_costs(corridor):
    mats, gt = corridor
    costs = {"HOG": 13.5, "CoHOG": 133.8, "CALC": 53.5, "NetVLAD": 3069.7}  # VPR-Bench timings.json
    a = AMuSIC(TECHNIQUES, gt.n_references, costs=costs, budget_ms=200.0)
    r, m = _eval(a, mats, gt)
    assert "NetVLAD" not in r.runs_per_technique or r.runs_per_technique["NetVLAD"] == 0
    assert sum(costs[t] for t in a.active) <= 200.0
    assert m["recall_at_1"] > 0.95


def test_keeping_candidate_sets_keeps_the_real_techniques_quality(corridor):
    """SIC and MuSIC keeping each frame's best fifth of the places (candidates, K the same) against
    the same methods keeping whole vectors, on VPR-Bench's real similarity matrices."""
    mats, gt = corridor
    n = gt.n_references
    m = max(10, n // 5)
    for make in (lambda c: SIC("NetVLAD", n, k=m, candidates=c), lambda c: SIC("HOG", n, k=m, candidates=c),
                 lambda c: MuSIC(TECHNIQUES, n, k=m, candidates=c)):
        kept_method, whole_method = make(m), make(0)
        assert kept_method.candidates == m and whole_method.candidates == 0
        kept_run, kept = _eval(kept_method, mats, gt)
        whole_run, whole = _eval(whole_method, mats, gt)
        for key in METRICS:
            assert kept[key] >= whole[key] - 0.01, (key, kept[key], whole[key])
        assert np.mean(kept_run.matches == whole_run.matches) >= 0.9
