"""SAD: SeqSLAM's single-frame front end -- patch-normalised thumbnails compared by mean absolute difference.

Source: Milford & Wyeth, "SeqSLAM: Visual Route-Based Navigation for Sunny Summer Days and Stormy
Winter Nights", ICRA 2012 (sec. III.A: down-sampled, patch-normalised images compared by the sum of
absolute differences); OpenSeqSLAM2 defaults (64x32, patch side 8); thesis ch. 2.1.1; ALGORITHMS.md,
"Baseline techniques, training-free".

Pipeline: grayscale, resized to 64x32 (width x height; area interpolation when shrinking), cut into
the 8 x 4 = 32 non-overlapping 8x8 patches; every patch is shifted to zero mean and scaled to unit
(population) standard deviation. The similarity of a query q and a reference r is
``-mean(|q - r|)`` over the 2048 pixels (higher = more similar, 0 for identical thumbnails).

Decisions recorded here:

- A flat patch (standard deviation below ``1e-6`` grey levels, e.g. a black tunnel frame) becomes all
  zeros rather than NaN.
- OpenSeqSLAM rounds the normalised patches back to integers around 127 (``127 + round(z)``), which
  quantises z-scores to whole units; we keep them as float32. The population standard deviation is
  used (MATLAB's ``std`` uses N - 1): that scales every value by the same constant and changes no ranking.
- Matching is vectorised over queries and references and chunked over references so that the
  (queries x references x 2048) difference block stays below ``chunk_bytes``.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..images import check_image, resize_gray
from .base import Technique, as_similarity, require

SIZE = (64, 32)  # (width, height)
PATCH = 8
DIM = SIZE[0] * SIZE[1]
FLAT_STD = 1e-6
DEFAULT_CHUNK_BYTES = 32 * 2**20


def patch_normalise(gray: np.ndarray, patch: int = PATCH) -> np.ndarray:
    """(..., H, W) grayscale -> float32, each ``patch`` x ``patch`` block to zero mean, unit std.

    H and W must be multiples of ``patch``. Flat blocks become zeros.
    """
    x = np.asarray(gray, dtype=np.float32)
    *lead, h, w = x.shape
    if h % patch or w % patch:
        raise ValueError(f"image size {w}x{h} is not a multiple of the patch side {patch}")
    blocks = x.reshape(*lead, h // patch, patch, w // patch, patch)
    mean = blocks.mean(axis=(-3, -1), keepdims=True)
    centred = blocks - mean
    std = np.sqrt((centred * centred).mean(axis=(-3, -1), keepdims=True))
    out = np.divide(centred, std, out=np.zeros_like(centred), where=std > FLAT_STD)
    return out.reshape(*lead, h, w)


class SAD(Technique):
    """SeqSLAM's front end: 64x32 grayscale, 8x8 patch normalisation, minus the mean absolute difference."""

    name = "sad"

    def __init__(self, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> None:
        super().__init__()
        if int(chunk_bytes) < DIM * 4:
            raise ValueError(f"chunk_bytes must be at least {DIM * 4}")
        self.chunk_bytes = int(chunk_bytes)
        self._refs: np.ndarray | None = None  # (N, 2048) float32

    def encode_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, 2048) float32 patch-normalised 64x32 thumbnails."""
        if len(images) == 0:
            return np.empty((0, DIM), dtype=np.float32)
        thumbs = np.stack([resize_gray(check_image(im), SIZE) for im in images])
        return patch_normalise(thumbs).reshape(len(images), DIM)

    def _fit(self, references: list[np.ndarray], progress) -> None:
        self._refs = self.encode_batch(references)
        if progress is not None:
            progress(len(references), len(references))

    def match_batch(self, encoded: Any) -> np.ndarray:
        """(Q, N) similarities ``-mean|q - r|``, chunked over references."""
        refs = self._fitted_refs()
        q = np.asarray(encoded)
        if q.ndim != 2 or q.shape[1] != DIM:
            raise ValueError(f"sad: encoded queries must have shape (Q, {DIM}), got {q.shape}")
        q = q.astype(np.float32, copy=False)
        n = refs.shape[0]
        out = np.empty((q.shape[0], n), dtype=np.float32)
        # Bound the (queries, refs, 2048) float32 block: chunk queries too if one query x all refs is large.
        per_ref = DIM * 4
        q_step = max(1, min(q.shape[0], self.chunk_bytes // (per_ref * min(n, 64))))
        for q0 in range(0, q.shape[0], q_step):
            qb = q[q0:q0 + q_step]
            r_step = max(1, self.chunk_bytes // (per_ref * qb.shape[0]))
            for r0 in range(0, n, r_step):
                diff = np.abs(qb[:, None, :] - refs[None, r0:r0 + r_step, :])
                out[q0:q0 + q_step, r0:r0 + r_step] = -diff.mean(axis=2)
        return as_similarity(out)

    def _fitted_refs(self) -> np.ndarray:
        if self._refs is None:
            self.n_places  # raises NotFittedError
        return self._refs

    def params(self) -> dict[str, Any]:
        return {"chunk_bytes": self.chunk_bytes}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"thumbnails": self._fitted_refs()}

    def _load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        self._refs = require(arrays, "thumbnails", (n_places, DIM), np.float32)
