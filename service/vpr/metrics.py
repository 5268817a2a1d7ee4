"""Evaluation metrics for single-best-match VPR (thesis ch. 2.1.6, Eq. 2.1 to 2.3).

Every query gets one match (a reference index) and a confidence. Sweeping a threshold over the
confidence accepts the queries whose confidence is at least the threshold; the accepted ones give a
precision (Eq. 2.1) and a recall (Eq. 2.2) per threshold: the PR curve. Two conventions for the recall
exist and their numbers are NOT comparable, so every name here says which one it is:

* VPR-Bench (Zaffar et al. 2021; used by the thesis's group): scikit-learn's
  ``precision_recall_curve(y_true=top1_correct, y_score=confidence)``. Its recall counts correct
  accepted matches among all *correct* matches, so a technique that is right on 10% of the queries can
  still reach recall 1. AUC is ``sklearn.metrics.auc(recall, precision)`` (trapezoids, including
  scikit-learn's final point precision 1, recall 0). PMR is the precision at the highest threshold
  (VPR-Bench's ``precision[-2]``), R@100P the largest recall whose precision is exactly 1, set to 0 when
  PMR < 1 (VPR-Bench's ``recall[min(argwhere(precision == 1))]`` is the same number: the thresholds
  with precision 1 are always the highest ones), and EP = (PMR + R@100P) / 2 (Eq. 2.3).
* Standard single-match (Schubert et al., "Visual Place Recognition: A Tutorial", ``createPR`` with
  ``matching="single"``): recall = correct accepted matches / queries that have a true match. Its
  largest recall is therefore R@1. The tutorial samples 100 equally spaced thresholds; here every
  distinct confidence is a threshold (the exact curve the sampling approximates), and the curve ends
  with the tutorial's starting point (recall 0, precision 1). Its AUC is named plain ``auc``.

Both conventions share the precision at every threshold, so ``auc_standard`` is ``auc_vprbench``
scaled by (correct matches / queries with a true match).

Details that matter for exact figures:

* Ties in confidence form one threshold (a tied group is accepted or rejected as a whole), as in
  scikit-learn.
* The final point (precision 1, recall 0) counts in both AUCs, as in VPR-Bench and in the tutorial
  (whose curve starts there). So a run whose confidences are all equal, a single point, still gets
  (precision + 1) / 2 in VPR-Bench's AUC; kept for comparability with published figures.
* No correct match at all: scikit-learn sets the recall to 1 everywhere (with a warning), which gives
  a technique that is never right an AUC of 0.5. Here the recall is 0 at every threshold instead, so
  AUC, R@100P and EP are 0 (PMR is 0 as well).
* A query whose ground-truth list is empty has no true match: its match is always wrong (VPR-Bench) and
  it is left out of the recall's denominator (standard). Recall@K also counts only queries with a true
  match, as the tutorial's ``recallAtK`` does (VPR-Bench divides by all queries; the two agree when every
  query has a match, as on corridor and Nordland).

With these rules the VPR-Bench similarity matrices of the corridor dataset (match = argmax,
confidence = max similarity) reproduce the published figures to 3 decimals, e.g. AUC HOG 0.697,
AMOSNet 0.954; EP HOG 0.519, CALC 0.611; R@1 NetVLAD 0.676 (see ``tests/vpr/test_metrics.py``).
"""
from __future__ import annotations

import json
import warnings
from collections.abc import Iterable, Mapping
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from sklearn.exceptions import UndefinedMetricWarning
from sklearn.metrics import auc as _sklearn_auc
from sklearn.metrics import precision_recall_curve as _sklearn_pr_curve

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
PRCurve = tuple[FloatArray, FloatArray, FloatArray]

RANKED_KS = (5, 10)
"""The K of the R@K values `evaluate` reports besides R@1."""


class GroundTruth:
    """The correct reference indices of every query: a sorted, duplicate-free int array per query.

    A query with an empty array has no true match (e.g. it was taken off the mapped route).
    """

    def __init__(self, correct: Iterable[ArrayLike], n_references: int) -> None:
        if n_references < 1:
            raise ValueError(f"n_references must be at least 1, got {n_references}")
        self._n_references = int(n_references)
        self._lists = tuple(
            _as_reference_list(refs, q, self._n_references) for q, refs in enumerate(correct)
        )
        if not self._lists:
            raise ValueError("ground truth must have at least one query")
        # One sorted key per (query, reference) pair: whole arrays of candidates are looked up at once.
        self._keys = np.concatenate(
            [q * self._n_references + refs for q, refs in enumerate(self._lists)]
        )
        self._has_match = np.array([refs.size > 0 for refs in self._lists])

    @classmethod
    def from_tolerance(cls, n_queries: int, n_references: int, tolerance: int) -> GroundTruth:
        """Aligned traversals: query q matches references q - tolerance .. q + tolerance.

        The window is clipped to the map; a query past its end by more than the tolerance (possible
        when n_queries > n_references) gets no true match.
        """
        if n_queries < 1:
            raise ValueError(f"n_queries must be at least 1, got {n_queries}")
        if tolerance < 0:
            raise ValueError(f"tolerance must be >= 0, got {tolerance}")
        lists = [
            np.arange(max(0, q - tolerance), min(n_references, q + tolerance + 1))
            for q in range(n_queries)
        ]
        return cls(lists, n_references)

    @classmethod
    def from_lists(cls, lists: Iterable[ArrayLike], n_references: int) -> GroundTruth:
        """One list of correct reference indices per query (any order, duplicates allowed)."""
        return cls(lists, n_references)

    @classmethod
    def from_json(
        cls, path_or_dict: str | PathLike[str] | Mapping[str, Any], n_references: int | None = None
    ) -> GroundTruth:
        """Read ``{"query_to_reference": [[...], ...]}`` (optionally with ``"n_references": N``).

        ``n_references`` defaults to the file's ``"n_references"`` and, when that is absent too, to the
        largest listed index + 1, which is smaller than the map when the last references match no
        query. ``validate`` accepts such a ground truth for any larger map.
        """
        if isinstance(path_or_dict, Mapping):
            data: Mapping[str, Any] = path_or_dict
            source = "ground-truth dict"
        else:
            source = str(path_or_dict)
            try:
                data = json.loads(Path(path_or_dict).read_text(encoding="utf-8"))
            except json.JSONDecodeError as err:
                raise ValueError(f"{source}: not valid JSON ({err})") from err
        if not isinstance(data, Mapping) or "query_to_reference" not in data:
            raise ValueError(f"{source}: expected a JSON object with a 'query_to_reference' list")
        lists = data["query_to_reference"]
        if not isinstance(lists, list) or not all(isinstance(refs, list) for refs in lists):
            raise ValueError(f"{source}: 'query_to_reference' must be a list of lists of indices")
        stored_n = data.get("n_references")
        if n_references is not None and stored_n is not None and int(stored_n) != n_references:
            raise ValueError(
                f"{source}: file says n_references={stored_n}, caller says {n_references}"
            )
        if n_references is None:
            n_references = stored_n if stored_n is not None else _largest_index(lists) + 1
        try:
            return cls(lists, int(n_references))
        except ValueError as err:
            raise ValueError(f"{source}: {err}") from err

    def to_json(self, path: str | PathLike[str] | None = None) -> dict[str, Any]:
        """The JSON form read by `from_json` (with ``n_references``); written to ``path`` if given."""
        data = {
            "query_to_reference": [refs.tolist() for refs in self._lists],
            "n_references": self._n_references,
        }
        if path is not None:
            Path(path).write_text(json.dumps(data), encoding="utf-8")
        return data

    @property
    def n_queries(self) -> int:
        return len(self._lists)

    @property
    def n_references(self) -> int:
        return self._n_references

    @property
    def has_match(self) -> BoolArray:
        """Per query: does it have at least one correct reference?"""
        return self._has_match.copy()

    def __getitem__(self, query: int) -> IntArray:
        """The sorted correct reference indices of one query (a copy)."""
        return self._lists[query].copy()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GroundTruth):
            return NotImplemented
        return (
            self.n_queries == other.n_queries
            and self._n_references == other._n_references
            and np.array_equal(self._keys, other._keys)
        )

    __hash__ = None  # type: ignore[assignment]  # mutable-looking value type: not hashable

    def __repr__(self) -> str:
        return (
            f"GroundTruth(n_queries={self.n_queries}, n_references={self.n_references}, "
            f"queries_without_match={int((~self._has_match).sum())})"
        )

    def validate(self, n_queries: int, n_references: int) -> None:
        """Raise ValueError unless this ground truth fits a problem of n_queries x n_references.

        The query counts must be equal and every listed index must lie inside the map. The ground
        truth's own ``n_references`` may differ (e.g. one inferred from a JSON file).
        """
        if self.n_queries != n_queries:
            raise ValueError(
                f"ground truth has {self.n_queries} queries but the evaluated data has {n_queries}"
            )
        for q, refs in enumerate(self._lists):
            if refs.size and refs[-1] >= n_references:
                raise ValueError(
                    f"ground truth of query {q} lists reference {int(refs[-1])}, "
                    f"but the map has only {n_references} references (0..{n_references - 1})"
                )

    def is_correct(self, query: int, reference: int) -> bool:
        """Is ``reference`` a correct match for ``query``?"""
        if not 0 <= query < self.n_queries:
            raise IndexError(f"query {query} out of range 0..{self.n_queries - 1}")
        refs = self._lists[query]
        i = np.searchsorted(refs, reference)
        return bool(i < refs.size and refs[i] == reference)

    def correct_mask(self, candidates: ArrayLike) -> BoolArray:
        """Element-wise `is_correct` for a (n_queries,) or (n_queries, K) array of candidates.

        Row q holds candidates for query q. Indices past this ground truth's map are simply wrong.
        """
        cand = np.asarray(candidates)
        if cand.ndim not in (1, 2) or cand.shape[0] != self.n_queries:
            raise ValueError(
                f"candidates must have shape ({self.n_queries},) or ({self.n_queries}, K), "
                f"got {cand.shape}"
            )
        if cand.size and cand.dtype.kind not in "iu":
            raise ValueError(f"candidate indices must be integers, got dtype {cand.dtype}")
        cand = cand.astype(np.int64)
        if cand.size and cand.min() < 0:
            raise ValueError("candidate reference indices must be >= 0")
        inside = cand < self._n_references
        if not self._keys.size:
            return np.zeros(cand.shape, dtype=bool)
        rows = np.arange(self.n_queries).reshape((-1,) + (1,) * (cand.ndim - 1))
        keys = rows * self._n_references + np.where(inside, cand, 0)
        pos = np.minimum(np.searchsorted(self._keys, keys), self._keys.size - 1)
        return inside & (self._keys[pos] == keys)


def _as_reference_list(refs: ArrayLike, query: int, n_references: int) -> IntArray:
    arr = np.asarray(refs)
    if arr.size == 0:
        return np.empty(0, dtype=np.int64)
    if arr.ndim != 1 or arr.dtype.kind not in "iu":
        raise ValueError(
            f"query {query}: correct references must be a flat list of integers, got {refs!r}"
        )
    arr = np.unique(arr.astype(np.int64))
    if arr[0] < 0 or arr[-1] >= n_references:
        bad = int(arr[0] if arr[0] < 0 else arr[-1])
        raise ValueError(
            f"query {query}: reference index {bad} out of range 0..{n_references - 1}"
        )
    return arr


def _largest_index(lists: list[list[Any]]) -> int:
    indices = [int(i) for refs in lists for i in refs]
    if not indices:
        raise ValueError("no query has a correct reference: pass n_references explicitly")
    return max(indices)


# ---------------------------------------------------------------- input checks


def _check_matches(
    matches: ArrayLike, confidences: ArrayLike, gt: GroundTruth
) -> tuple[IntArray, FloatArray]:
    m = np.asarray(matches)
    c = np.asarray(confidences)
    if m.ndim != 1 or c.ndim != 1:
        raise ValueError(
            f"matches and confidences must be 1-D (one per query), got shapes {m.shape} and {c.shape}"
        )
    if m.shape != c.shape:
        raise ValueError(f"{m.size} matches but {c.size} confidences")
    if m.size != gt.n_queries:
        raise ValueError(f"{m.size} matches but the ground truth has {gt.n_queries} queries")
    if m.dtype.kind not in "iu":
        raise ValueError(f"matches must be integer reference indices, got dtype {m.dtype}")
    if c.dtype.kind not in "iuf":
        raise ValueError(f"confidences must be real numbers, got dtype {c.dtype}")
    c = c.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(c))
    if bad.size:
        raise ValueError(
            f"confidences must be finite: query {int(bad[0])} has {c[bad[0]]} "
            f"({bad.size} non-finite in total)"
        )
    return m.astype(np.int64), c


def top1_correct(matches: ArrayLike, gt: GroundTruth) -> BoolArray:
    """Per query: is its match one of its correct references?"""
    return gt.correct_mask(np.asarray(matches))


# ---------------------------------------------------------------- PR curves


def pr_curve_vprbench(matches: ArrayLike, confidences: ArrayLike, gt: GroundTruth) -> PRCurve:
    """VPR-Bench PR curve: scikit-learn's curve of (top-1 correct?, confidence).

    Returns ``(precision, recall, thresholds)`` in scikit-learn's order: thresholds ascending, recall
    descending, and one extra last point (precision 1, recall 0) without a threshold. With no correct
    match at all the recall is 0 everywhere (see the module docstring).
    """
    m, c = _check_matches(matches, confidences, gt)
    correct = top1_correct(m, gt)
    with warnings.catch_warnings():
        # Raised only when no match is correct; that case is overridden just below.
        warnings.simplefilter("ignore", UndefinedMetricWarning)
        warnings.filterwarnings("ignore", message="No positive class found in y_true")
        precision, recall, thresholds = _sklearn_pr_curve(correct, c)
    if not correct.any():
        recall = np.zeros_like(recall)
    return precision.astype(np.float64), recall.astype(np.float64), thresholds.astype(np.float64)


def pr_curve_standard(matches: ArrayLike, confidences: ArrayLike, gt: GroundTruth) -> PRCurve:
    """The VPR tutorial's single-match PR curve, at every distinct confidence.

    precision = correct accepted / accepted; recall = correct accepted / queries with a true match
    (0 when no query has one). Same order and final point (precision 1, recall 0) as
    `pr_curve_vprbench`.
    """
    m, c = _check_matches(matches, confidences, gt)
    correct = top1_correct(m, gt)
    order = np.argsort(-c, kind="stable")
    sorted_conf = c[order]
    # Queries by decreasing confidence; each threshold is read at the last query of its tie group.
    group_end = np.append(np.flatnonzero(np.diff(sorted_conf)), c.size - 1)
    tp = np.cumsum(correct[order])[group_end][::-1].astype(np.float64)
    accepted = (group_end + 1)[::-1].astype(np.float64)
    thresholds = sorted_conf[group_end][::-1]
    n_positive = int(gt.has_match.sum())
    precision = tp / accepted
    recall = tp / n_positive if n_positive else np.zeros_like(tp)
    return np.append(precision, 1.0), np.append(recall, 0.0), thresholds


def _area(curve: PRCurve) -> float:
    precision, recall, _ = curve
    return float(_sklearn_auc(recall, precision))


def _pmr(curve: PRCurve) -> float:
    return float(curve[0][-2])


def _r_at_100p(curve: PRCurve) -> float:
    precision, recall, _ = curve
    return float(recall[precision == 1.0].max())


# ---------------------------------------------------------------- scalar metrics


def auc_vprbench(matches: ArrayLike, confidences: ArrayLike, gt: GroundTruth) -> float:
    """Area under the VPR-Bench PR curve, ``sklearn.metrics.auc(recall, precision)``."""
    return _area(pr_curve_vprbench(matches, confidences, gt))


def auc_standard(matches: ArrayLike, confidences: ArrayLike, gt: GroundTruth) -> float:
    """Area under the standard (tutorial) PR curve, trapezoids; reported as ``auc``."""
    return _area(pr_curve_standard(matches, confidences, gt))


def pmr(matches: ArrayLike, confidences: ArrayLike, gt: GroundTruth) -> float:
    """Precision at Minimal Recall: the precision at the highest confidence threshold."""
    return _pmr(pr_curve_vprbench(matches, confidences, gt))


def r_at_100p(matches: ArrayLike, confidences: ArrayLike, gt: GroundTruth) -> float:
    """VPR-Bench recall at 100% precision: the largest recall with precision 1; 0 if PMR < 1."""
    return _r_at_100p(pr_curve_vprbench(matches, confidences, gt))


def extended_precision(matches: ArrayLike, confidences: ArrayLike, gt: GroundTruth) -> float:
    """EP = (PMR + R@100P) / 2 (Eq. 2.3), VPR-Bench convention."""
    curve = pr_curve_vprbench(matches, confidences, gt)
    return (_pmr(curve) + _r_at_100p(curve)) / 2.0


def recall_at_k(ranked: ArrayLike, gt: GroundTruth, k: int) -> float:
    """Share of the queries with a true match that have a correct reference among their first k.

    ``ranked`` is (n_queries, >= k), candidate reference indices best first. 0 when no query has a
    true match.
    """
    r = np.asarray(ranked)
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if r.ndim != 2 or r.shape[0] != gt.n_queries:
        raise ValueError(f"ranked must have shape ({gt.n_queries}, >= {k}), got {r.shape}")
    if r.shape[1] < k:
        raise ValueError(f"recall@{k} needs at least {k} ranked candidates, got {r.shape[1]}")
    hit = np.asarray(gt.correct_mask(r[:, :k]).any(axis=1))
    has_match = gt.has_match
    n_positive = int(has_match.sum())
    return float(hit[has_match].sum() / n_positive) if n_positive else 0.0


def evaluate(
    matches: ArrayLike,
    confidences: ArrayLike,
    gt: GroundTruth,
    ranked: ArrayLike | None = None,
) -> dict[str, float | None]:
    """All metrics of one run.

    Keys: ``auc_vprbench``, ``auc`` (standard convention), ``pmr``, ``r_at_100p``, ``ep`` (the last
    three VPR-Bench), ``recall_at_1`` (from ``matches``), ``recall_at_5`` and ``recall_at_10`` (from
    ``ranked``, whose first column should be the match; None without ``ranked`` or when it has fewer
    columns).
    """
    vprbench = pr_curve_vprbench(matches, confidences, gt)
    standard = pr_curve_standard(matches, confidences, gt)
    m = np.asarray(matches)[:, None]
    result: dict[str, float | None] = {
        "auc_vprbench": _area(vprbench),
        "auc": _area(standard),
        "pmr": _pmr(vprbench),
        "r_at_100p": _r_at_100p(vprbench),
        "ep": (_pmr(vprbench) + _r_at_100p(vprbench)) / 2.0,
        "recall_at_1": recall_at_k(m, gt, 1),
    }
    r = None if ranked is None else np.asarray(ranked)
    if r is not None and (r.ndim != 2 or r.shape[0] != gt.n_queries):
        raise ValueError(f"ranked must have shape ({gt.n_queries}, K), got {r.shape}")
    for k in RANKED_KS:
        enough = r is not None and r.shape[1] >= k
        result[f"recall_at_{k}"] = recall_at_k(r, gt, k) if r is not None and enough else None
    return result


def evaluate_similarity(similarity: ArrayLike, gt: GroundTruth) -> dict[str, float | None]:
    """`evaluate` on a (queries, references) similarity matrix, higher = more similar.

    match = argmax of the row (lowest index on ties), confidence = the row's maximum, ranked = the
    row's top 10 (argpartition, then sorted by decreasing similarity).
    """
    s = np.asarray(similarity)
    if s.ndim != 2 or s.size == 0:
        raise ValueError(f"similarity must be a non-empty (queries, references) matrix, got {s.shape}")
    if s.dtype.kind not in "iuf":
        raise ValueError(f"similarity must be real-valued, got dtype {s.dtype}")
    if np.isnan(s).any():
        q = int(np.flatnonzero(np.isnan(s).any(axis=1))[0])
        raise ValueError(f"similarity contains NaN (first in query {q})")
    gt.validate(*s.shape)
    matches = s.argmax(axis=1)
    confidences = s.max(axis=1)
    k = min(max(RANKED_KS), s.shape[1])
    top = np.argpartition(-s, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(s, top, axis=1), axis=1, kind="stable")
    ranked = np.take_along_axis(top, order, axis=1)
    return evaluate(matches, confidences, gt, ranked)
