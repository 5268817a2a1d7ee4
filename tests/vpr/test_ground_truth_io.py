"""Ground-truth imports: VPR-Bench's pickled .npy and the VPR tutorial's GThard/GTsoft .npz."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.vpr.ground_truth_io import (
    from_tutorial_matrices,
    from_vprbench_array,
    load_tutorial_npz,
    load_vprbench_npy,
)
from service.vpr.metrics import GroundTruth


def vprbench_rows(*refs: object) -> np.ndarray:
    """Rows [query_index, references] as VPR-Bench stores them (an object array)."""
    rows = np.empty((len(refs), 2), dtype=object)
    for q, r in enumerate(refs):
        rows[q, 0] = q
        rows[q, 1] = r
    return rows


# ------------------------------------------------------------------ VPR-Bench .npy


def test_vprbench_npy_needs_trust_and_then_loads(tmp_path: Path) -> None:
    path = tmp_path / "ground_truth_new.npy"
    np.save(path, vprbench_rows([0, 1], range(0, 3), np.array([1, 2, 3]), [], 2))
    with pytest.raises(ValueError, match="pickled object array.*arbitrary code.*trust=True") as err:
        load_vprbench_npy(path)
    assert str(path) in str(err.value)
    gt = load_vprbench_npy(path, trust=True)
    assert [gt[q].tolist() for q in range(5)] == [[0, 1], [0, 1, 2], [1, 2, 3], [], [2]]
    assert gt.n_references == 4  # largest index + 1
    assert load_vprbench_npy(path, trust=True, n_references=10).n_references == 10


def test_vprbench_rows_with_integral_floats(tmp_path: Path) -> None:
    # A numeric (queries, 2) array (one reference per query) holds no objects: no trust needed.
    path = tmp_path / "gt.npy"
    np.save(path, np.array([[0.0, 1.0], [1.0, 1.0], [2.0, 0.0]]))
    gt = load_vprbench_npy(path)
    assert gt == GroundTruth.from_lists([[1], [1], [0]], n_references=2)


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (np.zeros((3, 3), dtype=object), r"shape \(queries, 2\), got \(3, 3\)"),
        (vprbench_rows([0], [1.5]), "query 1: reference must be an integer, got 1.5"),
        (vprbench_rows([0], ["a"]), "query 1: reference must be an integer"),
        (vprbench_rows([], []), "pass n_references explicitly"),
    ],
)
def test_vprbench_rejects_bad_rows(rows: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        from_vprbench_array(rows)


def test_vprbench_rows_must_be_in_query_order() -> None:
    rows = vprbench_rows([0], [1])
    rows[:, 0] = [1, 0]
    with pytest.raises(ValueError, match="row 0 is for query 1: .*query order"):
        from_vprbench_array(rows)


def test_vprbench_index_out_of_range_names_the_query_and_file(tmp_path: Path) -> None:
    path = tmp_path / "gt.npy"
    np.save(path, vprbench_rows([0], [5]))
    with pytest.raises(ValueError, match="gt.npy: query 1: reference index 5 out of range 0..2"):
        load_vprbench_npy(path, trust=True, n_references=3)


def test_vprbench_rejects_files_that_are_not_npy(tmp_path: Path) -> None:
    path = tmp_path / "gt.npy"
    path.write_bytes(b"not numpy at all")
    with pytest.raises(ValueError, match="gt.npy: not a NumPy .npy file"):
        load_vprbench_npy(path, trust=True)


def test_vprbench_truncated_file_is_named(tmp_path: Path) -> None:
    path = tmp_path / "gt.npy"
    np.save(path, vprbench_rows([0, 1], [1, 2], [2, 3]))
    path.write_bytes(path.read_bytes()[:-20])
    with pytest.raises(ValueError, match="gt.npy: unreadable .npy file"):
        load_vprbench_npy(path, trust=True)


# ------------------------------------------------------------------ VPR tutorial .npz

# 4 references x 3 queries: hard = the aligned place, soft = +-1 place.
GT_HARD = np.eye(4, 3, dtype=bool)
GT_SOFT = np.array(
    [
        [1, 1, 0],
        [1, 1, 1],
        [0, 1, 1],
        [0, 0, 1],
    ],
    dtype=bool,
)


def test_tutorial_npz_hard_and_soft(tmp_path: Path) -> None:
    path = tmp_path / "GT.npz"
    np.savez(path, GThard=GT_HARD, GTsoft=GT_SOFT)
    hard = load_tutorial_npz(path, use="hard")
    assert hard == GroundTruth.from_lists([[0], [1], [2]], n_references=4)
    soft = load_tutorial_npz(path, use="soft")
    assert soft == GroundTruth.from_lists([[0, 1], [0, 1, 2], [1, 2, 3]], n_references=4)


def test_tutorial_soft_includes_hard_even_when_gtsoft_misses_it() -> None:
    soft_without_diagonal = GT_SOFT & ~GT_HARD
    gt = from_tutorial_matrices(GT_HARD, soft_without_diagonal, use="soft")
    assert gt[1].tolist() == [0, 1, 2]


def test_tutorial_accepts_0_1_integers_and_queries_without_match() -> None:
    hard = np.array([[1, 0], [0, 0]])
    gt = from_tutorial_matrices(hard, use="hard")
    assert gt[0].tolist() == [0] and gt[1].tolist() == []
    assert gt.has_match.tolist() == [True, False]


@pytest.mark.parametrize(
    ("hard", "soft", "use", "message"),
    [
        (GT_HARD, None, "soft", "use='soft' needs the GTsoft matrix"),
        (GT_HARD, GT_SOFT[:3], "soft", r"GThard has shape \(4, 3\) but GTsoft has \(3, 3\)"),
        (np.full((2, 2), 2), None, "hard", "GThard must hold only 0/1"),
        (np.ones(3, dtype=bool), None, "hard", "GThard must be a non-empty"),
        (GT_HARD, None, "strict", "use must be 'hard' or 'soft'"),
    ],
)
def test_tutorial_rejects_bad_matrices(
    hard: np.ndarray, soft: np.ndarray | None, use: str, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        from_tutorial_matrices(hard, soft, use=use)  # type: ignore[arg-type]


def test_tutorial_npz_errors_name_the_file(tmp_path: Path) -> None:
    missing_key = tmp_path / "other.npz"
    np.savez(missing_key, GT=GT_HARD)
    with pytest.raises(ValueError, match="other.npz: no 'GThard' matrix \\(found: GT\\)"):
        load_tutorial_npz(missing_key, use="hard")
    plain_npy = tmp_path / "plain.npy"
    np.save(plain_npy, GT_HARD)
    with pytest.raises(ValueError, match="plain.npy: not an .npz archive"):
        load_tutorial_npz(plain_npy, use="hard")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"PK\x03\x04 broken zip")
    with pytest.raises(ValueError, match="garbage.npz"):
        load_tutorial_npz(garbage, use="hard")
