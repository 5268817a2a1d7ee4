"""Metrics (thesis ch. 2.1.6): hand-worked small cases in both conventions, and the corridor figures."""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import auc as sklearn_auc
from sklearn.metrics import precision_recall_curve

from service.vpr.metrics import (
    GroundTruth,
    auc_standard,
    auc_vprbench,
    evaluate,
    evaluate_similarity,
    extended_precision,
    pmr,
    pr_curve_standard,
    pr_curve_vprbench,
    r_at_100p,
    recall_at_k,
    top1_correct,
)

EXACT = {"abs": 1e-12}

# ------------------------------------------------------------------ GroundTruth


def test_from_tolerance_clips_at_both_ends() -> None:
    gt = GroundTruth.from_tolerance(5, 5, 2)
    assert gt[0].tolist() == [0, 1, 2]
    assert gt[2].tolist() == [0, 1, 2, 3, 4]
    assert gt[4].tolist() == [2, 3, 4]
    assert gt.n_queries == 5 and gt.n_references == 5


def test_from_tolerance_queries_past_the_map_have_no_match() -> None:
    gt = GroundTruth.from_tolerance(5, 3, 1)
    assert gt[3].tolist() == [2]  # 3 - 1 = 2 is still on the map
    assert gt[4].tolist() == []
    assert gt.has_match.tolist() == [True, True, True, True, False]


def test_from_tolerance_rejects_negative_tolerance() -> None:
    with pytest.raises(ValueError, match="tolerance"):
        GroundTruth.from_tolerance(3, 3, -1)


def test_from_lists_sorts_and_deduplicates() -> None:
    gt = GroundTruth.from_lists([[2, 0, 2], [], range(1, 3)], n_references=3)
    assert gt[0].tolist() == [0, 2]
    assert gt[1].tolist() == []
    assert gt[2].tolist() == [1, 2]
    assert gt[0].dtype == np.int64


@pytest.mark.parametrize(
    ("lists", "message"),
    [
        ([[0], [3]], "query 1: reference index 3 out of range 0..2"),
        ([[-1]], "query 0: reference index -1 out of range"),
        ([[0.5]], "query 0: correct references must be a flat list of integers"),
        ([[[0, 1]]], "flat list of integers"),
        ([], "at least one query"),
    ],
)
def test_from_lists_rejects_bad_lists(lists: list, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(".", r"\.")):
        GroundTruth.from_lists(lists, n_references=3)


def test_is_correct_and_correct_mask() -> None:
    gt = GroundTruth.from_lists([[1, 2], [], [0]], n_references=3)
    assert gt.is_correct(0, 2) and not gt.is_correct(0, 0) and not gt.is_correct(1, 0)
    assert top1_correct([2, 0, 0], gt).tolist() == [True, False, True]
    # A candidate past the ground truth's map is simply wrong (it must not alias into the next query).
    assert gt.correct_mask([[1, 5], [3, 4], [0, 9]]).tolist() == [
        [True, False],
        [False, False],
        [True, False],
    ]
    with pytest.raises(IndexError):
        gt.is_correct(3, 0)
    with pytest.raises(ValueError, match=">= 0"):
        gt.correct_mask([-1, 0, 0])


def test_json_round_trip_and_file(tmp_path: Path) -> None:
    gt = GroundTruth.from_lists([[0, 1], [], [2]], n_references=4)
    data = gt.to_json(tmp_path / "gt.json")
    assert data == {"query_to_reference": [[0, 1], [], [2]], "n_references": 4}
    assert GroundTruth.from_json(tmp_path / "gt.json") == gt
    assert GroundTruth.from_json(data) == gt


def test_from_json_infers_n_references_from_the_largest_index() -> None:
    gt = GroundTruth.from_json({"query_to_reference": [[0], [3]]})
    assert gt.n_references == 4
    assert GroundTruth.from_json({"query_to_reference": [[0], [3]]}, n_references=10).n_references == 10


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"queries": []}, "'query_to_reference'"),
        ({"query_to_reference": [1, 2]}, "list of lists"),
        ({"query_to_reference": [[0], [5]], "n_references": 3}, "query 1: reference index 5"),
        ({"query_to_reference": [[], []]}, "pass n_references explicitly"),
    ],
)
def test_from_json_rejects_bad_content(data: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        GroundTruth.from_json(data)


def test_from_json_names_a_file_that_is_not_json(tmp_path: Path) -> None:
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="broken.json: not valid JSON"):
        GroundTruth.from_json(path)


def test_from_json_rejects_conflicting_n_references() -> None:
    with pytest.raises(ValueError, match="n_references=3, caller says 5"):
        GroundTruth.from_json({"query_to_reference": [[0]], "n_references": 3}, n_references=5)


def test_validate_reports_mismatches_clearly() -> None:
    gt = GroundTruth.from_lists([[0], [4]], n_references=5)
    gt.validate(2, 5)
    gt.validate(2, 8)  # compatible with a larger map
    with pytest.raises(ValueError, match="ground truth has 2 queries but the evaluated data has 3"):
        gt.validate(3, 5)
    with pytest.raises(ValueError, match="query 1 lists reference 4, but the map has only 4"):
        gt.validate(2, 4)


# ------------------------------------------------------------------ hand-worked curves
#
# Ground truth "query q matches reference q" on 4 places; matches [0, 1, 3, 3] are correct for
# queries 0, 1 and 3 (query 2 matched 3 instead of 2).

GT4 = GroundTruth.from_tolerance(4, 4, 0)
MATCHES4 = np.array([0, 1, 3, 3])


def test_mixed_case_both_conventions() -> None:
    # By decreasing confidence: q0 (0.9, right), q2 (0.8, wrong), q1 (0.5, right), q3 (0.3, right).
    conf = np.array([0.9, 0.5, 0.8, 0.3])
    # thresholds     0.3   0.5   0.8   0.9   (final point)
    # correct/accepted 3/4   2/3   1/2   1/1
    # VPR-Bench recall (of 3 correct): 1, 2/3, 1/3, 1/3, 0
    precision, recall, thresholds = pr_curve_vprbench(MATCHES4, conf, GT4)
    assert thresholds.tolist() == [0.3, 0.5, 0.8, 0.9]
    np.testing.assert_allclose(precision, [3 / 4, 2 / 3, 1 / 2, 1, 1])
    np.testing.assert_allclose(recall, [1, 2 / 3, 1 / 3, 1 / 3, 0])
    # Trapezoids, recall 1 -> 0: 1/3*(3/4+2/3)/2 + 1/3*(2/3+1/2)/2 + 0 + 1/3*(1+1)/2 = 55/72
    assert auc_vprbench(MATCHES4, conf, GT4) == pytest.approx(55 / 72, **EXACT)
    assert pmr(MATCHES4, conf, GT4) == 1.0
    assert r_at_100p(MATCHES4, conf, GT4) == pytest.approx(1 / 3, **EXACT)
    assert extended_precision(MATCHES4, conf, GT4) == pytest.approx(2 / 3, **EXACT)

    # Standard: recall over the 4 queries that have a true match: 3/4, 1/2, 1/4, 1/4, 0.
    precision, recall, thresholds = pr_curve_standard(MATCHES4, conf, GT4)
    assert thresholds.tolist() == [0.3, 0.5, 0.8, 0.9]
    np.testing.assert_allclose(precision, [3 / 4, 2 / 3, 1 / 2, 1, 1])
    np.testing.assert_allclose(recall, [3 / 4, 1 / 2, 1 / 4, 1 / 4, 0])
    # 1/4*(3/4+2/3)/2 + 1/4*(2/3+1/2)/2 + 0 + 1/4*(1+1)/2 = 55/96
    assert auc_standard(MATCHES4, conf, GT4) == pytest.approx(55 / 96, **EXACT)

    assert evaluate(MATCHES4, conf, GT4) == pytest.approx(
        {
            "auc_vprbench": 55 / 72,
            "auc": 55 / 96,
            "pmr": 1.0,
            "r_at_100p": 1 / 3,
            "ep": 2 / 3,
            "recall_at_1": 3 / 4,
            "recall_at_5": None,
            "recall_at_10": None,
        }
    )


def test_vprbench_curve_is_scikit_learns() -> None:
    conf = np.array([0.9, 0.5, 0.8, 0.3])
    ours = pr_curve_vprbench(MATCHES4, conf, GT4)
    theirs = precision_recall_curve([1, 1, 0, 1], conf)
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(a, b)
    assert auc_vprbench(MATCHES4, conf, GT4) == pytest.approx(sklearn_auc(theirs[1], theirs[0]))


def test_pmr_below_one_without_ties_gives_zero_r_at_100p() -> None:
    # The most confident match (q2, 0.9) is wrong: precision 0 at the highest threshold.
    conf = np.array([0.8, 0.5, 0.9, 0.3])
    precision, recall, _ = pr_curve_vprbench(MATCHES4, conf, GT4)
    np.testing.assert_allclose(precision, [3 / 4, 2 / 3, 1 / 2, 0, 1])
    np.testing.assert_allclose(recall, [1, 2 / 3, 1 / 3, 0, 0])
    assert pmr(MATCHES4, conf, GT4) == 0.0
    assert r_at_100p(MATCHES4, conf, GT4) == 0.0
    assert extended_precision(MATCHES4, conf, GT4) == 0.0
    # 1/3*(3/4+2/3)/2 + 1/3*(2/3+1/2)/2 + 1/3*(1/2+0)/2 + 0 = 37/72
    assert auc_vprbench(MATCHES4, conf, GT4) == pytest.approx(37 / 72, **EXACT)
    # Standard: recall 3/4, 1/2, 1/4, 0, 0 -> a quarter of each VPR-Bench width: 37/96.
    assert auc_standard(MATCHES4, conf, GT4) == pytest.approx(37 / 96, **EXACT)


def test_tied_confidences_form_one_threshold() -> None:
    # q0 (right) and q2 (wrong) tie at 0.9: accepted together, so PMR = 1/2 and R@100P = 0.
    conf = np.array([0.9, 0.5, 0.9, 0.3])
    for curve in (pr_curve_vprbench, pr_curve_standard):
        precision, _, thresholds = curve(MATCHES4, conf, GT4)
        assert thresholds.tolist() == [0.3, 0.5, 0.9]
        np.testing.assert_allclose(precision, [3 / 4, 2 / 3, 1 / 2, 1])
    _, recall, _ = pr_curve_vprbench(MATCHES4, conf, GT4)
    np.testing.assert_allclose(recall, [1, 2 / 3, 1 / 3, 0])
    _, recall, _ = pr_curve_standard(MATCHES4, conf, GT4)
    np.testing.assert_allclose(recall, [3 / 4, 1 / 2, 1 / 4, 0])
    assert pmr(MATCHES4, conf, GT4) == 0.5
    assert r_at_100p(MATCHES4, conf, GT4) == 0.0
    assert extended_precision(MATCHES4, conf, GT4) == 0.25
    # 1/3*(3/4+2/3)/2 + 1/3*(2/3+1/2)/2 + 1/3*(1/2+1)/2 = 49/72; standard: 49/96
    assert auc_vprbench(MATCHES4, conf, GT4) == pytest.approx(49 / 72, **EXACT)
    assert auc_standard(MATCHES4, conf, GT4) == pytest.approx(49 / 96, **EXACT)


def test_all_tied_confidences_give_a_single_point() -> None:
    # One threshold accepting everything (precision 3/4), then scikit-learn's final point (1, 0):
    # the AUC is one trapezoid, (3/4 + 1) / 2 in VPR-Bench's recall, 3/4 * that in the standard one.
    conf = np.ones(4)
    assert auc_vprbench(MATCHES4, conf, GT4) == pytest.approx(7 / 8, **EXACT)
    assert auc_standard(MATCHES4, conf, GT4) == pytest.approx(3 / 4 * 7 / 8, **EXACT)
    assert pmr(MATCHES4, conf, GT4) == 0.75


def test_all_correct() -> None:
    gt = GroundTruth.from_tolerance(3, 3, 0)
    matches, conf = np.array([0, 1, 2]), np.array([0.2, 0.9, 0.5])
    precision, recall, _ = pr_curve_vprbench(matches, conf, gt)
    np.testing.assert_allclose(precision, [1, 1, 1, 1])
    np.testing.assert_allclose(recall, [1, 2 / 3, 1 / 3, 0])
    result = evaluate(matches, conf, gt, ranked=np.array([[0, 1, 2, 0, 0]] * 3))
    assert result == {
        "auc_vprbench": 1.0,
        "auc": 1.0,
        "pmr": 1.0,
        "r_at_100p": 1.0,
        "ep": 1.0,
        "recall_at_1": 1.0,
        "recall_at_5": 1.0,
        "recall_at_10": None,
    }


def test_none_correct_scores_zero_not_scikit_learns_half() -> None:
    gt = GroundTruth.from_tolerance(3, 3, 0)
    matches, conf = np.array([1, 2, 0]), np.array([0.2, 0.9, 0.5])
    # scikit-learn sets the recall to 1 when nothing is positive, which would give AUC 0.5:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p, r, _ = precision_recall_curve([0, 0, 0], conf)
    assert sklearn_auc(r, p) == pytest.approx(0.5)
    precision, recall, _ = pr_curve_vprbench(matches, conf, gt)
    np.testing.assert_allclose(precision, [0, 0, 0, 1])
    np.testing.assert_allclose(recall, [0, 0, 0, 0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no scikit-learn warning leaks out
        result = evaluate(matches, conf, gt)
    assert result == {
        "auc_vprbench": 0.0,
        "auc": 0.0,
        "pmr": 0.0,
        "r_at_100p": 0.0,
        "ep": 0.0,
        "recall_at_1": 0.0,
        "recall_at_5": None,
        "recall_at_10": None,
    }


def test_queries_without_a_true_match() -> None:
    # 4 queries on a 3-place map; query 3 has no true match, and its match (2) is always wrong.
    gt = GroundTruth.from_tolerance(4, 3, 0)
    matches = np.array([0, 1, 0, 2])  # right, right, wrong, wrong (no true match)
    conf = np.array([0.9, 0.7, 0.8, 0.6])
    # thresholds 0.6, 0.7, 0.8, 0.9: correct/accepted 2/4, 2/3, 1/2, 1/1
    precision, recall, _ = pr_curve_vprbench(matches, conf, gt)
    np.testing.assert_allclose(precision, [1 / 2, 2 / 3, 1 / 2, 1, 1])
    np.testing.assert_allclose(recall, [1, 1, 1 / 2, 1 / 2, 0])  # of 2 correct matches
    # 0 + 1/2*(2/3+1/2)/2 + 0 + 1/2*(1+1)/2 = 19/24
    assert auc_vprbench(matches, conf, gt) == pytest.approx(19 / 24, **EXACT)
    precision, recall, _ = pr_curve_standard(matches, conf, gt)
    np.testing.assert_allclose(recall, [2 / 3, 2 / 3, 1 / 3, 1 / 3, 0])  # of 3 queries with a match
    # 0 + 1/3*(2/3+1/2)/2 + 0 + 1/3*(1+1)/2 = 19/36
    assert auc_standard(matches, conf, gt) == pytest.approx(19 / 36, **EXACT)
    # R@K counts the 3 queries with a match: q2 finds its place 2 at rank 2.
    ranked = np.array([[0, 1, 2], [1, 0, 2], [0, 2, 1], [2, 1, 0]])
    assert recall_at_k(ranked, gt, 1) == pytest.approx(2 / 3)
    assert recall_at_k(ranked, gt, 2) == 1.0
    assert evaluate(matches, conf, gt)["recall_at_1"] == pytest.approx(2 / 3)
    assert evaluate(matches, conf, gt)["ep"] == pytest.approx(3 / 4)


def test_no_query_has_a_true_match() -> None:
    gt = GroundTruth.from_lists([[], []], n_references=2)
    result = evaluate(np.array([0, 1]), np.array([0.5, 0.4]), gt, ranked=np.zeros((2, 5), int))
    assert result["auc"] == 0.0 and result["auc_vprbench"] == 0.0 and result["recall_at_5"] == 0.0


def test_recall_at_k_counts_any_correct_candidate_in_the_first_k() -> None:
    gt = GroundTruth.from_tolerance(3, 10, 1)  # q0: 0,1  q1: 0,1,2  q2: 1,2,3
    ranked = np.array([[5, 1, 7], [9, 8, 7], [9, 3, 2]])
    assert recall_at_k(ranked, gt, 1) == 0.0
    assert recall_at_k(ranked, gt, 2) == pytest.approx(2 / 3)
    assert recall_at_k(ranked, gt, 3) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="recall@4 needs at least 4 ranked candidates, got 3"):
        recall_at_k(ranked, gt, 4)
    with pytest.raises(ValueError, match="k must be >= 1"):
        recall_at_k(ranked, gt, 0)


def test_evaluate_similarity_matches_evaluate_by_hand() -> None:
    gt = GroundTruth.from_tolerance(3, 12, 0)
    s = np.zeros((3, 12))
    s[0, [0, 5]] = [0.9, 0.8]  # right, confidence 0.9
    s[1, [4, 1]] = [0.7, 0.6]  # wrong (4), the right place second
    s[2, [2, 3]] = [0.5, 0.5]  # tie: argmax takes the lower index, 2, which is right
    result = evaluate_similarity(s, gt)
    expected = evaluate(np.array([0, 4, 2]), np.array([0.9, 0.7, 0.5]), gt)
    for key in ("auc_vprbench", "auc", "pmr", "r_at_100p", "ep", "recall_at_1"):
        assert result[key] == expected[key]
    assert result["recall_at_1"] == pytest.approx(2 / 3)
    assert result["recall_at_5"] == 1.0 and result["recall_at_10"] == 1.0


def test_evaluate_similarity_with_fewer_than_ten_references() -> None:
    gt = GroundTruth.from_tolerance(2, 6, 0)
    s = np.eye(2, 6)[::-1] + 0.1 * np.eye(2, 6)  # query 0 prefers reference 1 and vice versa
    result = evaluate_similarity(s, gt)
    assert result["recall_at_1"] == 0.0
    assert result["recall_at_5"] == 1.0
    assert result["recall_at_10"] is None


# ------------------------------------------------------------------ input validation


@pytest.mark.parametrize(
    ("matches", "conf", "message"),
    [
        ([0, 1, 2, 3], [0.1, np.nan, 0.3, 0.4], "confidences must be finite: query 1 has nan"),
        ([0, 1, 2, 3], [0.1, np.inf, 0.3, 0.4], "confidences must be finite"),
        ([0, 1, 2], [0.1, 0.2, 0.3], "3 matches but the ground truth has 4 queries"),
        ([0, 1, 2, 3], [0.1, 0.2, 0.3], "4 matches but 3 confidences"),
        ([0.0, 1.0, 2.0, 3.0], [0.1, 0.2, 0.3, 0.4], "matches must be integer"),
        ([[0, 1, 2, 3]], [[0.1, 0.2, 0.3, 0.4]], "must be 1-D"),
        ([0, 1, 2, -3], [0.1, 0.2, 0.3, 0.4], ">= 0"),
    ],
)
def test_bad_inputs_raise_clear_errors(matches: list, conf: list, message: str) -> None:
    for metric in (auc_vprbench, auc_standard, evaluate):
        with pytest.raises(ValueError, match=message):
            metric(np.array(matches), np.array(conf), GT4)


def test_evaluate_similarity_rejects_nan_and_mismatched_shapes() -> None:
    s = np.eye(4)
    s[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN .*query 2"):
        evaluate_similarity(s, GT4)
    with pytest.raises(ValueError, match="4 queries but the evaluated data has 3"):
        evaluate_similarity(np.eye(3, 4), GT4)
    with pytest.raises(ValueError, match="query 3 lists reference 3, but the map has only 3"):
        evaluate_similarity(np.eye(4, 3), GT4)


def test_evaluate_rejects_ranked_of_the_wrong_shape() -> None:
    with pytest.raises(ValueError, match="ranked must have shape"):
        evaluate(MATCHES4, np.ones(4), GT4, ranked=np.zeros((3, 10), int))


# ------------------------------------------------------------------ corridor (real VPR-Bench outputs)

# data/README.md: VPR-Bench AUC, EP and R@1 from the precomputed similarity matrices.
CORRIDOR_AUC = {
    "HOG": 0.697,
    "CoHOG": 0.687,
    "CALC": 0.788,
    "NetVLAD": 0.822,
    "HybridNet": 0.937,
    "AMOSNet": 0.954,
}
CORRIDOR_EP = {"HOG": 0.519, "CALC": 0.611, "NetVLAD": 0.553}
CORRIDOR_R1 = {
    "HOG": 0.477,
    "CoHOG": 0.622,
    "CALC": 0.324,
    "NetVLAD": 0.676,
    "HybridNet": 0.901,
    "AMOSNet": 0.847,
}


@pytest.mark.realdata
@pytest.mark.parametrize("technique", sorted(CORRIDOR_AUC))
def test_corridor_reproduces_the_published_figures(corridor_dir: Path, technique: str) -> None:
    gt = GroundTruth.from_json(corridor_dir / "ground_truth.json")
    similarity = np.load(corridor_dir / "precomputed" / f"{technique}.npy")
    result = evaluate_similarity(similarity, gt)
    assert round(result["auc_vprbench"], 3) == CORRIDOR_AUC[technique]
    assert round(result["recall_at_1"], 3) == CORRIDOR_R1[technique]
    if technique in CORRIDOR_EP:
        assert round(result["ep"], 3) == CORRIDOR_EP[technique]
    # Same precision in both conventions: the standard AUC is the VPR-Bench one scaled by R@1
    # (every corridor query has a true match).
    assert result["auc"] == pytest.approx(result["auc_vprbench"] * result["recall_at_1"])


@pytest.mark.realdata
def test_corridor_ground_truth_is_the_documented_window(corridor_dir: Path) -> None:
    data = json.loads((corridor_dir / "ground_truth.json").read_text())
    gt = GroundTruth.from_json(data, n_references=111)
    assert gt == GroundTruth.from_tolerance(111, 111, 2)
