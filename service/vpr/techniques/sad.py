"""SAD: SeqSLAM's single-frame front end -- patch-normalised thumbnails compared by mean absolute difference.

Source: Milford & Wyeth, "SeqSLAM: Visual Route-Based Navigation for Sunny Summer Days and Stormy
Winter Nights", ICRA 2012 (sec. III.A: down-sampled, patch-normalised images compared by the sum of
absolute differences); OpenSeqSLAM2 defaults (64x32, patch side 8); thesis ch. 2.1.1.

Pipeline: grayscale, resized to 64x32 (width x height; area interpolation when shrinking), cut into
the 8 x 4 = 32 non-overlapping 8x8 patches; every patch is shifted to zero mean and scaled to unit
(population) standard deviation. The similarity of a query q and a reference r is
``-mean(|q - r|)`` over the 2048 pixels (higher = more similar, 0 for identical thumbnails).

Decisions recorded here:

- A flat patch (standard deviation below ``1e-6`` grey levels, e.g. a black tunnel frame) becomes all
  zeros rather than NaN.
- ``mode="minmax"`` offers OpenSeqSLAM's other normalisation (``normalization.mode = 0``: each patch
  stretched linearly to [0, 1], a flat patch to zeros), because it measured much better on Nordland.
- OpenSeqSLAM rounds the normalised patches back to integers around 127 (``127 + round(z)``), which
  quantises z-scores to whole units; we keep them as float32. The population standard deviation is
  used (MATLAB's ``std`` uses N - 1): that scales every value by the same constant and changes no ranking.
- Measured on the Nordland validation block (places 1000..1999, winter queries against the summer map,
  tolerance 1, single-frame R@1): z-score 8x8 (the default) 0.118; the same rounded as OpenSeqSLAM does
  0.086; min-max 8x8 0.314; z-score 16x16 0.202; raw grey levels without normalisation 0.045.
  A figure of 0.22 sometimes quoted for SAD there is the one with the roles swapped (summer queries
  against a winter map: the argmax along the other axis of the same matrix gives 0.222; for HOG the
  swap gives 0.395 against the 0.50 of the right orientation). The default stays the specified z-score;
  the better ``minmax`` mode is available.
- Matching is vectorised over queries and references with ``torch.cdist(p=1)`` (no
  queries x references x 2048 intermediate; about 1.3 ms per query at N = 1000 on one core, against
  2 ms for numpy broadcasting), over chunks of ``chunk`` references so the output block stays bounded.
- ``dtype="float16"`` stores the thumbnails in half the space (4 kB per place); each chunk is widened
  to float32 for ``cdist``. Nordland validation block (``benchmarks/map_scale.py``,
  ``reference_dtype``): R@1 0.118 either way, standard AUC 0.03441 both.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch

from ..images import ImageInput, check_image, resize_gray
from .base import REFERENCE_DTYPES, Param, Technique, as_similarity, require

SIZE = (64, 32)  # (width, height)
PATCH = 8
DIM = SIZE[0] * SIZE[1]
FLAT_STD = 1e-6
DEFAULT_CHUNK = 4096  # references per cdist call


MODES = ("zscore", "minmax")


def patch_normalise(gray: np.ndarray, patch: int = PATCH, mode: str = "zscore") -> np.ndarray:
    """(..., H, W) grayscale -> float32, every ``patch`` x ``patch`` block normalised on its own.

    ``zscore``: zero mean, unit (population) standard deviation; ``minmax``: linearly onto [0, 1].
    H and W must be multiples of ``patch``. Flat blocks become zeros.
    """
    if mode not in MODES:
        raise ValueError(f"patch normalisation mode must be one of {MODES}, got {mode!r}")
    x = np.asarray(gray, dtype=np.float32)
    *lead, h, w = x.shape
    if h % patch or w % patch:
        raise ValueError(f"image size {w}x{h} is not a multiple of the patch side {patch}")
    blocks = x.reshape(*lead, h // patch, patch, w // patch, patch)
    axes = (-3, -1)
    if mode == "zscore":
        shifted = blocks - blocks.mean(axis=axes, keepdims=True)
        scale = np.sqrt((shifted * shifted).mean(axis=axes, keepdims=True))
    else:
        low = blocks.min(axis=axes, keepdims=True)
        shifted = blocks - low
        scale = blocks.max(axis=axes, keepdims=True) - low
    out = np.divide(shifted, scale, out=np.zeros_like(shifted), where=scale > FLAT_STD)
    return out.reshape(*lead, h, w)


class SAD(Technique):
    """SeqSLAM's front end: 64x32 grayscale, 8x8 patch normalisation, minus the mean absolute difference."""

    name = "sad"
    appendable = True
    batch_exact = True  # each query's differences are reduced on their own, in the same order
    params_spec = {"mode": Param("zscore", str, choices=MODES), "chunk": Param(DEFAULT_CHUNK, int, 1, 1 << 20),
                   "dtype": Param("float32", str, choices=REFERENCE_DTYPES)}
    input = ImageInput(size=SIZE)

    def __init__(self, mode: str = "zscore", chunk: int = DEFAULT_CHUNK, dtype: str = "float32") -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"sad: mode must be one of {MODES}, got {mode!r}")
        if dtype not in REFERENCE_DTYPES:
            raise ValueError(f"sad: dtype must be one of {REFERENCE_DTYPES}, got {dtype!r}")
        self.dtype = dtype
        if int(chunk) < 1:
            raise ValueError("sad: chunk must be >= 1")
        self.mode = mode
        self.chunk = int(chunk)
        self._refs: np.ndarray | None = None  # (N, 2048) float32 or float16

    def encode_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, 2048) float32 patch-normalised 64x32 thumbnails."""
        if len(images) == 0:
            return np.empty((0, DIM), dtype=np.float32)
        thumbs = np.stack([resize_gray(check_image(im), SIZE) for im in images])
        return patch_normalise(thumbs, PATCH, self.mode).reshape(len(images), DIM)

    def _fit(self, references: list[np.ndarray], progress) -> None:
        self._refs = self.encode_batch(references).astype(self.dtype)
        if progress is not None:
            progress(1.0, f"{len(references)}/{len(references)} references")

    def _extend(self, references: list[np.ndarray], progress) -> None:
        self._refs = np.concatenate([self._fitted_refs(), self.encode_batch(references).astype(self.dtype)])
        if progress is not None:
            progress(1.0, f"{len(references)}/{len(references)} references appended")

    def match_batch(self, encoded: Any) -> np.ndarray:
        """(Q, N) similarities ``-mean|q - r|``: ``torch.cdist(p=1)`` over chunks of references."""
        refs = self._fitted_refs()
        q = np.asarray(encoded)
        if q.ndim != 2 or q.shape[1] != DIM:
            raise ValueError(f"sad: encoded queries must have shape (Q, {DIM}), got {q.shape}")
        qt = torch.from_numpy(np.ascontiguousarray(q, dtype=np.float32))
        out = np.empty((qt.shape[0], refs.shape[0]), dtype=np.float32)
        with torch.inference_mode():
            for r0 in range(0, refs.shape[0], self.chunk):
                block = torch.from_numpy(refs[r0:r0 + self.chunk]).to(torch.float32)  # float16: widened per chunk
                out[:, r0:r0 + self.chunk] = torch.cdist(qt, block, p=1).numpy()
        out *= np.float32(-1.0 / DIM)
        return as_similarity(out)

    def _fitted_refs(self) -> np.ndarray:
        if self._refs is None:
            self.n_places  # raises NotFittedError
        assert self._refs is not None
        return self._refs

    def params(self) -> dict[str, Any]:
        return {"mode": self.mode, "chunk": self.chunk, "dtype": self.dtype}

    def arrays(self) -> dict[str, np.ndarray]:
        return {"thumbnails": self._fitted_refs()}

    def _load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        # a writable copy: safetensors hands out read-only buffers, which torch.from_numpy warns about
        self._refs = np.array(require(arrays, "thumbnails", (n_places, DIM), self.dtype))
