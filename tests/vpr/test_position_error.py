"""Position error in metres: per query, its summary, ground truth from poses, and in an evaluation's results."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from service.vpr import evaluation
from service.vpr.metrics import GroundTruth
from service.vpr.poses import EARTH_RADIUS_M, Poses, PosesError
from service.vpr.position_error import (
    ground_truth_from_poses,
    position_error_metrics,
    position_error_summary,
    position_errors,
)


def along_x(n: int, spacing: float = 2.0, frame: str = "map") -> Poses:
    return Poses("xyz", np.stack([np.arange(n) * spacing, np.zeros(n), np.zeros(n)], axis=1), frame_id=frame)


def north(n: int, spacing: float = 2.0) -> Poses:
    lat = 63.0 + np.degrees(np.arange(n) * spacing / EARTH_RADIUS_M)
    return Poses("geo", np.stack([lat, np.full(n, 10.0), np.zeros(n)], axis=1))


def test_errors_are_the_distance_to_the_matched_place():
    refs, queries = along_x(10), along_x(4)
    errors = position_errors(refs, [0, 3, 1, -1], queries)
    assert errors[:3].tolist() == [0.0, 4.0, 2.0] and math.isinf(errors[3])


def test_geo_errors_use_haversine():
    errors = position_errors(north(10), [5, 0], north(2))
    np.testing.assert_allclose(errors, [10.0, 2.0], rtol=1e-9)


def test_summary_is_the_median_and_the_shares_within_5_10_25_m():
    summary = position_error_metrics([0.0, 4.0, 5.0, 9.0, 30.0, math.inf])
    assert summary == {"position_error_median_m": 7.0, "within_5m": 0.5, "within_10m": pytest.approx(4 / 6),
                       "within_25m": pytest.approx(4 / 6)}
    assert position_error_metrics([])["position_error_median_m"] is None


def test_a_distance_equal_to_a_threshold_up_to_rounding_is_within_it():
    # places 10 m apart, interpolated from time-stamped poses: 10.000000000000682 m between neighbours
    summary = position_error_metrics([10.000000000000682, 10.1])
    assert summary["within_10m"] == 0.5
    refs = Poses("xyz", [[0.0, 0, 0], [10.000000000000682, 0, 0]], frame_id="map")
    gt = ground_truth_from_poses(refs, Poses("xyz", [[0.0, 0, 0]], frame_id="map"), radius_m=10.0)
    assert gt.correct_mask(np.array([[1]]))[0, 0]


def test_incomparable_poses_are_refused():
    with pytest.raises(PosesError, match="frame 'map'.*'odom'"):
        position_errors(along_x(3), [0], along_x(1, frame="odom"))
    with pytest.raises(PosesError, match="xyz.*geo"):
        position_errors(along_x(3), [0], north(1))


@pytest.mark.parametrize("poses", [along_x, north])
def test_ground_truth_from_poses_is_every_place_within_the_radius(poses):
    gt = ground_truth_from_poses(poses(20, spacing=10.0), poses(3, spacing=50.0), radius_m=25.0)
    assert [gt.correct_mask(np.arange(20)[None, :].repeat(3, 0))[q].nonzero()[0].tolist() for q in range(3)] == \
        [[0, 1, 2], [3, 4, 5, 6, 7], [8, 9, 10, 11, 12]]


def test_ground_truth_with_no_place_in_reach_means_no_true_match():
    gt = ground_truth_from_poses(along_x(3), Poses("xyz", [[1000.0, 0, 0]], frame_id="map"), radius_m=5.0)
    assert gt.has_match.tolist() == [False]


def test_evaluation_reports_the_error_beside_recall_on_real_matrices(corridor_dir):
    """The corridor's precomputed matrices, with synthetic poses 2 m apart along a line (the dataset has
    none): every method gets the position error of its own matches."""
    matrices = {name: np.load(corridor_dir / "precomputed" / f"{name}.npy") for name in ("HOG", "NetVLAD")}
    gt = GroundTruth.from_json(json.loads((corridor_dir / "ground_truth.json").read_text()), n_references=111)
    refs, queries = along_x(111), along_x(111)
    results = evaluation.run_precomputed(["HOG", "NetVLAD", "sic(HOG)"], matrices, gt,
                                         reference_poses=refs, query_poses=queries)
    for name, res in results.items():
        expected = position_error_summary(refs, res.matches, queries)
        assert {k: res.metrics[k] for k in expected} == expected, name
        assert "recall_at_1" in res.metrics and "auc" in res.metrics
        # matches within the +-2-frame ground truth are within 4 m: R@1 bounds the 5 m share from below
        assert res.metrics["within_5m"] >= res.metrics["recall_at_1"] - 1e-12
    assert results["HOG"].to_dict(per_query=False)["position_error_median_m"] == \
        results["HOG"].metrics["position_error_median_m"]


def test_evaluation_without_poses_has_no_error_keys_and_refuses_half_or_wrong_counts(corridor_dir):
    matrices = {"HOG": np.load(corridor_dir / "precomputed" / "HOG.npy")}
    gt = GroundTruth.from_tolerance(111, 111, 2)
    results = evaluation.run_precomputed(["HOG"], matrices, gt)
    assert "position_error_median_m" not in results["HOG"].metrics
    with pytest.raises(PosesError, match="both"):
        evaluation.run_precomputed(["HOG"], matrices, gt, reference_poses=along_x(111))
    with pytest.raises(PosesError, match="110 query poses for 111 queries"):
        evaluation.run_precomputed(["HOG"], matrices, gt, reference_poses=along_x(111), query_poses=along_x(110))
