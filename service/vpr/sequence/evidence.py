"""Frames that carry no evidence about the place: a blank (constant or black) frame, a robot standing still.

SIC (thesis ch. 5.1.1, Eq. 5.1) rests on the sequential assumption: consecutive query frames are
consecutive places, so the history of frame q - f is read at place k - f. Two kinds of frame break it
without telling anything about where the robot is:

- a **blank** frame (a tunnel, a covered lens, a black map frame): its image has (almost) no contrast,
  so every technique's similarity to it, or from it, is noise;
- a **still** frame: the robot stands still, so the frame repeats the previous one and adds nothing to
  the sequence's evidence (Eq. 5.4-5.5's selection and Eq. 5.6's errors assume a new place per frame).

The sequence methods (``sic.py``, ``music.py``, ``a_music.py``) take a per-frame ``evidence`` flag
from the caller (``step(vectors, evidence=False)``; ``replay(..., evidence=)``), the map's void places
(``void=``, :func:`void_places`) and its repeats (``repeats=``, :func:`map_repeats`). On a frame
without evidence -- flagged so, or whose match lies on a void place --

- the reliability flag is held: the agreement run neither grows nor restarts, and a match within
  ``reliable_tol`` of the previous match or of the place after it keeps the flag it had, so a stopped
  robot stays reliable on its place (thesis ch. 6.2.3 asks for an online reliability signal);
- A-MuSIC's selection does not count the frame (rho, Eq. 5.5, is over frames with evidence; a
  selection stage lasts until it has seen ``select_frames`` of them), and its errors do not enter
  the t-test's windows (Eq. 5.6);
- the match: by default (``hold=False``) computed and stored as for any frame; with ``hold=True``
  the frame is not stored and the previous place is held, moving along the map's repeats (a map
  that stood still there too is one physical place over several indices).

Measured on the Nordland tuning block (``evidence.json``; RegionDrosoNet, HOG, SAD; the methods'
defaults otherwise): both traversals stand still together there (129..178, 221..229, 250..265,
341..366, 506..545 and more) and the ground truth is frame-aligned, so holding the place costs R@1
(MuSIC 0.992 -> 0.906..0.955): the winter train creeps on for a frame or two after the summer one
stopped, and a held place then lags the frame alignment. Matched as usual, R@1 is unchanged and the
flag's precision stays >= 0.999, but its mean coverage falls (0.965 -> 0.955: frames without
evidence no longer build it) and A-MuSIC runs 60 % of MuSIC's technique evaluations instead of 41 %
(its selection stages wait through the stops with every technique running). The rule fixed before
the run therefore chose ``off``: the methods take no evidence unless a caller passes it, and the
serving layer does not (yet) judge frames.

This module judges frames from their images, with nothing but NumPy: each image becomes a 32 x 16
grayscale thumbnail (block means); a frame is blank when its thumbnail's standard deviation is below
:data:`BLANK_STD` gray levels, still when its thumbnail differs from the previous frame's by less than
:data:`STILL_GRAY` gray levels on average: the grid's best with evidence on (``winner_with_evidence``
of ``benchmarks/tuning/evidence.py``, ``benchmarks/results/tuning/evidence.json``).
"""
from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

#: thumbnail size (width, height) a frame is judged at
THUMB = (32, 16)
#: a frame whose thumbnail's standard deviation is below this (gray levels, 0..255) is blank. On the
#: Nordland tuning block the black summer frames 0..16 have 3.0, every other frame of both traversals
#: more than 20.
BLANK_STD = 6.0
#: a frame whose thumbnail differs from the previous one by less than this on average (gray levels)
#: is still: on the tuning block 158 winter frames at 1.0, 178 at 2.0, 198 at 3.0 (the thresholds
#: gave the same objective and coverage; the rule then takes the smallest)
STILL_GRAY = 1.0


def thumbnail(image: Any) -> np.ndarray:
    """(16, 32) float32 grayscale block means of an (H, W) or (H, W, C) image of any size >= 16 x 32
    (colour channels averaged; the image cropped to a multiple of the block size)."""
    a = np.asarray(image)
    if a.ndim == 3:
        a = a.astype(np.float32).mean(axis=2)
    elif a.ndim != 2:
        raise ValueError(f"an image is (H, W) or (H, W, C), got shape {a.shape}")
    w, h = THUMB
    if a.shape[0] < h or a.shape[1] < w:
        raise ValueError(f"an image of {a.shape[1]}x{a.shape[0]} is smaller than the {w}x{h} thumbnail")
    by, bx = a.shape[0] // h, a.shape[1] // w
    a = a[:by * h, :bx * w].astype(np.float32)
    return a.reshape(h, by, w, bx).mean(axis=(1, 3))


def is_blank(thumb: np.ndarray, blank_std: float = BLANK_STD) -> bool:
    return bool(float(np.std(thumb)) < blank_std)


def change(prev: np.ndarray, cur: np.ndarray) -> float:
    """Mean absolute difference of two thumbnails, gray levels."""
    return float(np.mean(np.abs(np.asarray(cur, np.float32) - np.asarray(prev, np.float32))))


class FrameEvidence:
    """Online judge of a sequence of frames: :meth:`observe` says whether a frame carries evidence
    (False for a blank frame and for one that repeats the previous frame). One per robot, like the
    sequence method it feeds; :meth:`reset` when a new traversal starts."""

    def __init__(self, still_gray: float = STILL_GRAY, blank_std: float = BLANK_STD) -> None:
        if not (still_gray >= 0 and blank_std >= 0):
            raise ValueError(f"still_gray and blank_std must be >= 0, got {still_gray}, {blank_std}")
        self.still_gray, self.blank_std = float(still_gray), float(blank_std)
        self.reset()

    def reset(self) -> None:
        self._prev: np.ndarray | None = None

    def observe(self, image: Any) -> bool:
        thumb = thumbnail(image)
        prev, self._prev = self._prev, thumb
        if is_blank(thumb, self.blank_std):
            return False
        return prev is None or change(prev, thumb) >= self.still_gray

    def state(self) -> dict[str, Any]:
        return {"prev_thumb": None if self._prev is None else self._prev.copy()}

    def load(self, state: dict[str, Any]) -> None:
        prev = state.get("prev_thumb")
        self._prev = None if prev is None else np.asarray(prev, np.float32).reshape(THUMB[1], THUMB[0])


def frame_evidence(images: Iterable[Any], still_gray: float = STILL_GRAY, blank_std: float = BLANK_STD) -> np.ndarray:
    """(Q,) bool: :class:`FrameEvidence` over a whole query sequence (for replays and evaluation)."""
    judge = FrameEvidence(still_gray, blank_std)
    return np.array([judge.observe(im) for im in images], dtype=bool)


def void_places(map_images: Sequence[Any], blank_std: float = BLANK_STD) -> np.ndarray:
    """(N,) bool: the map places whose reference image is blank (no technique can recognise them)."""
    return np.array([is_blank(thumbnail(im), blank_std) for im in map_images], dtype=bool)


def map_repeats(map_images: Sequence[Any], still_gray: float = STILL_GRAY) -> np.ndarray:
    """(N,) bool: True where a map frame repeats the one before it (the map's own traversal stood
    still there: one physical place); place 0 never does."""
    thumbs = [thumbnail(im) for im in map_images]
    out = np.zeros(len(thumbs), dtype=bool)
    for i in range(1, len(thumbs)):
        out[i] = change(thumbs[i - 1], thumbs[i]) < still_gray
    return out


def check_places(mask: Any, n_places: int, name: str = "void") -> np.ndarray | None:
    """A ``void=`` / ``repeats=`` argument as an (N,) bool array (None: no such place); a clear error
    otherwise."""
    if mask is None:
        return None
    v = np.asarray(mask)
    if v.dtype != bool:
        if v.ndim == 1 and v.size and np.issubdtype(v.dtype, np.integer):  # place indices
            if v.min() < 0 or v.max() >= n_places:
                raise ValueError(f"{name} place indices must be in 0..{n_places - 1}")
            mask = np.zeros(n_places, dtype=bool)
            mask[v] = True
            return mask
        if v.size == 0:
            return None
        raise ValueError(f"{name} must be a bool mask of the N places or a list of place indices")
    if v.shape != (n_places,):
        raise ValueError(f"{name} mask has shape {v.shape}, expected ({n_places},)")
    return v.copy() if v.any() else None
