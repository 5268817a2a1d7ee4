"""Localization error in metres, for queries whose poses are known (beside thesis ch. 2.1.6's metrics).

The thesis scores a match as correct or not against a list of correct places (ch. 2.1.6); robotics
papers also report how far the answer is from where the robot really was: the distance between the
matched place's pose and the query's own pose. :func:`position_errors` gives it per query (metres;
Euclidean in 3D for ``xyz`` poses, haversine for latitude/longitude, see :mod:`service.vpr.poses`),
:func:`position_error_metrics` its summary: the median and the share of queries within 5, 10 and
25 m (:data:`THRESHOLDS_M`). A query whose match is not a place (an index outside the map) counts
as infinitely far: it is never within a threshold, and it raises the median.

:func:`ground_truth_from_poses` turns poses into the thesis's ground truth: the correct places of a
query are the references within ``radius_m`` of it (25 m by default, the usual radius of the
field's city-scale benchmarks), so R@1 and the AUCs can be computed for recordings whose frames are
not aligned one to one.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from .metrics import GroundTruth
from .poses import EARTH_RADIUS_M, FloatArray, Poses, PosesError, check_comparable, distances, unit_sphere

THRESHOLDS_M: tuple[float, ...] = (5.0, 10.0, 25.0)
GROUND_TRUTH_RADIUS_M = 25.0
#: Relative slack of every distance comparison: a distance equal to a threshold or radius up to float
#: rounding (e.g. 10.000000000000682 m between places 10 m apart) counts as within it.
ROUNDING = 1e-9


def position_errors(reference: Poses, matches: ArrayLike, queries: Poses) -> FloatArray:
    """(Q,) metres between each query's pose and its matched place's pose (``inf`` for a match that
    is not an index of ``reference``)."""
    check_comparable(reference, queries)
    m = np.asarray(matches)
    if m.ndim != 1 or len(m) != len(queries):
        raise PosesError(f"{m.size} matches for {len(queries)} query poses")
    valid = (m >= 0) & (m < len(reference))
    errors = np.full(len(m), np.inf)
    if valid.any():
        errors[valid] = distances(reference.take(m[valid].astype(np.int64)), queries.take(valid))
    return errors


def position_error_metrics(errors: ArrayLike, thresholds: tuple[float, ...] = THRESHOLDS_M) -> dict[str, float | None]:
    """``position_error_median_m`` (None for no query) and ``within_<t>m`` (share of queries with an
    error of at most t metres, up to :data:`ROUNDING`) for each threshold."""
    e = np.asarray(errors, dtype=np.float64)
    out: dict[str, float | None] = {"position_error_median_m": float(np.median(e)) if e.size else None}
    for t in thresholds:
        out[f"within_{t:g}m"] = float(np.mean(e <= t * (1 + ROUNDING))) if e.size else None
    return out


def position_error_summary(reference: Poses, matches: ArrayLike, queries: Poses,
                           thresholds: tuple[float, ...] = THRESHOLDS_M) -> dict[str, float | None]:
    """:func:`position_error_metrics` of :func:`position_errors`."""
    return position_error_metrics(position_errors(reference, matches, queries), thresholds)


def ground_truth_from_poses(reference: Poses, queries: Poses, radius_m: float = GROUND_TRUTH_RADIUS_M) -> GroundTruth:
    """The references within ``radius_m`` metres of each query, up to :data:`ROUNDING` (none: the query
    has no true match)."""
    check_comparable(reference, queries)
    if not radius_m > 0:
        raise PosesError(f"the ground-truth radius must be positive, got {radius_m}")
    if len(queries) == 0 or len(reference) == 0:
        raise PosesError("ground truth from poses needs at least one reference and one query pose")
    if reference.kind == "geo":
        ref, qry = unit_sphere(reference), unit_sphere(queries)
        # a great-circle distance d is a chord of 2 R sin(d / 2R); widened a little for float rounding
        radius = 2 * EARTH_RADIUS_M * np.sin(min(radius_m / (2 * EARTH_RADIUS_M), np.pi / 2)) * (1 + ROUNDING)
    else:
        ref, qry, radius = reference.position, queries.position, radius_m * (1 + ROUNDING)
    lists = cKDTree(ref).query_ball_point(qry, r=radius)
    return GroundTruth.from_lists([np.asarray(sorted(refs), dtype=np.int64) for refs in lists], len(reference))
