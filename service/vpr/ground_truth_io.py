"""Ground truth from other benchmarks' files, as `metrics.GroundTruth` (thesis ch. 2.1.6).

The thesis evaluates against a list of correct reference places per query (ch. 2.1.6, "Evaluation
Metrics"); two public tool chains store that list differently:

* VPR-Bench (Zaffar et al. 2021): ``ground_truth_new.npy``, an object array with one row
  ``[query_index, correct_reference_indices]`` per query, in query order (VPR-Bench reads row ``i``
  for query ``i``). Object arrays are pickled inside the ``.npy``, and unpickling a file can run
  arbitrary code, so `load_vprbench_npy` refuses such a file unless the caller passes ``trust=True``.
* The VPR tutorial (Schubert et al. 2023): an ``.npz`` with boolean matrices ``GThard`` and
  ``GTsoft``, shape (references, queries). ``GThard`` marks the true matches; ``GTsoft`` (a superset,
  e.g. a wider frame window) marks references that are not wrong either. The tutorial ignores matches
  that are soft but not hard (it lowers their similarity before picking the best match), which a list of
  correct references cannot express, so the caller chooses: ``use="hard"`` counts only ``GThard`` as
  correct (stricter than the tutorial), ``use="soft"`` counts ``GThard | GTsoft`` (more lenient; the
  same kind of tolerance window as VPR-Bench's and the thesis's).
"""
from __future__ import annotations

import pickle
import zipfile
from os import PathLike
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from .metrics import GroundTruth

TutorialUse = Literal["hard", "soft"]


def load_vprbench_npy(
    path: str | PathLike[str], *, trust: bool = False, n_references: int | None = None
) -> GroundTruth:
    """Read VPR-Bench's ``ground_truth_new.npy``.

    ``trust=True`` allows unpickling, which VPR-Bench's object arrays need; pass it only for files from
    a source you trust. ``n_references`` defaults to the largest listed index + 1 (the file does not
    store the map size).
    """
    if _stores_objects(path) and not trust:
        raise ValueError(
            f"{path}: this VPR-Bench ground truth is a pickled object array; unpickling a file can "
            "execute arbitrary code, so it is only loaded with trust=True. Pass trust=True if you "
            "trust where the file came from."
        )
    try:
        # encoding="latin1" reads the Python 2 pickles VPR-Bench's files were written with.
        rows = np.load(path, allow_pickle=trust, encoding="latin1")
    except (ValueError, OSError, EOFError, pickle.UnpicklingError) as err:
        raise ValueError(f"{path}: unreadable .npy file ({err})") from err
    try:
        return from_vprbench_array(rows, n_references)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err


def from_vprbench_array(rows: np.ndarray, n_references: int | None = None) -> GroundTruth:
    """Convert VPR-Bench rows ``[query_index, references]`` (references: a list or one index)."""
    if rows.ndim != 2 or rows.shape[1] != 2 or rows.shape[0] == 0:
        raise ValueError(
            f"expected VPR-Bench rows [query_index, references] of shape (queries, 2), got {rows.shape}"
        )
    lists = []
    for position, (query, refs) in enumerate(rows):
        if _as_index(query, f"row {position}: query index") != position:
            raise ValueError(
                f"row {position} is for query {query}: VPR-Bench reads row i as query i, "
                "so the rows must be in query order"
            )
        flat = np.asarray(refs, dtype=object).ravel()
        lists.append([_as_index(r, f"query {position}: reference") for r in flat])
    if n_references is None:
        largest = max((max(refs) for refs in lists if refs), default=None)
        if largest is None:
            raise ValueError("no query has a correct reference: pass n_references explicitly")
        n_references = largest + 1
    return GroundTruth.from_lists(lists, n_references)


def load_tutorial_npz(path: str | PathLike[str], *, use: TutorialUse) -> GroundTruth:
    """Read the VPR tutorial's ``GThard``/``GTsoft`` ``.npz`` (see the module docstring for ``use``)."""
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("not an .npz archive")
        with data:
            if "GThard" not in data:
                raise ValueError(f"no 'GThard' matrix (found: {', '.join(data.files) or 'none'})")
            gt_hard = data["GThard"]
            gt_soft = data["GTsoft"] if "GTsoft" in data else None
        return from_tutorial_matrices(gt_hard, gt_soft, use=use)
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: {err}") from err


def from_tutorial_matrices(
    gt_hard: ArrayLike, gt_soft: ArrayLike | None = None, *, use: TutorialUse
) -> GroundTruth:
    """Convert (references, queries) boolean matrices; ``use="soft"`` needs ``gt_soft``."""
    if use not in ("hard", "soft"):
        raise ValueError(f"use must be 'hard' or 'soft', got {use!r}")
    correct = _as_boolean_matrix(gt_hard, "GThard")
    if use == "soft":
        if gt_soft is None:
            raise ValueError("use='soft' needs the GTsoft matrix; pass use='hard' to use GThard alone")
        soft = _as_boolean_matrix(gt_soft, "GTsoft")
        if soft.shape != correct.shape:
            raise ValueError(f"GThard has shape {correct.shape} but GTsoft has {soft.shape}")
        correct = correct | soft
    n_references = correct.shape[0]
    return GroundTruth.from_lists([np.flatnonzero(column) for column in correct.T], n_references)


def _stores_objects(path: str | PathLike[str]) -> bool:
    """Does the ``.npy`` file hold Python objects (pickles)? Reads the header only."""
    with open(path, "rb") as f:
        try:
            major, _ = np.lib.format.read_magic(f)
            if major == 1:
                _, _, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                _, _, dtype = np.lib.format.read_array_header_2_0(f)
        except ValueError as err:
            raise ValueError(f"{path}: not a NumPy .npy file ({err})") from err
    return bool(dtype.hasobject)


def _as_index(value: Any, what: str) -> int:
    """An integral number (VPR-Bench files hold ints or integral floats) as an int."""
    is_number = isinstance(value, (int, float, np.integer, np.floating))
    if isinstance(value, (bool, np.bool_)) or not is_number or not float(value).is_integer():
        raise ValueError(f"{what} must be an integer, got {value!r}")
    return int(value)


def _as_boolean_matrix(matrix: ArrayLike, name: str) -> np.ndarray:
    arr = np.asarray(matrix)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"{name} must be a non-empty (references, queries) matrix, got {arr.shape}")
    if arr.dtype != bool:
        if arr.dtype.kind not in "iuf" or not np.isin(arr, (0, 1)).all():
            raise ValueError(f"{name} must hold only 0/1 or booleans")
        arr = arr.astype(bool)
    return arr
