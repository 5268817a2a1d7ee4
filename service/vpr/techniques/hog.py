"""HOG: one global histogram-of-oriented-gradients descriptor per image, cosine similarity.

Source: VPR-Bench (Zaffar et al., "VPR-Bench: An Open-Source Visual Place Recognition Evaluation
Framework with Quantifiable Viewpoint and Appearance Change", IJCV 2021), ``VPR_Techniques/HOG_VPR.py``;
thesis ch. 2.1.1 (handcrafted global descriptors).

Pipeline (as VPR-Bench): the image is resized to 512x512 and described by
``cv2.HOGDescriptor(winSize=(512, 512), blockSize=(16, 16), blockStride=(8, 8), cellSize=(16, 16),
nbins=9)`` -- 63 x 63 one-cell blocks at half-cell stride, 9 unsigned orientation bins, L2-Hys block
normalisation: D = 35721 values. The similarity of a query q and a reference r is
``q . r / (|q| |r|)``.

Decisions recorded here:

- Grayscale by default (the service brief). VPR-Bench itself feeds the BGR frame read by
  ``cv2.imread`` (OpenCV's HOG then takes, per pixel, the channel with the largest gradient);
  ``grayscale=False`` reproduces that. Measured against VPR-Bench's precomputed corridor matrix
  (111 x 111): colour correlation 0.996, largest difference 0.009, R@1 0.486 (VPR-Bench 0.477);
  grayscale correlation 0.949, R@1 0.505. Nordland validation block (places 1000..1999, winter vs summer,
  tolerance 1): R@1 0.500 either way.
- Resizing uses :func:`service.vpr.images.resize_gray` (area interpolation when shrinking, bilinear
  when enlarging); VPR-Bench always uses ``cv2.resize``'s default bilinear. For frames smaller than
  512x512 (Nordland's 64x32, the corridor's 160x120) the two are identical.
- Reference descriptors are stored L2-normalised (float32, (N, D)), so matching a batch of queries is
  one matrix product. An all-zero descriptor (a constant image) stays zero and scores 0 everywhere.
- One ``cv2.HOGDescriptor`` is built per thread and reused (VPR-Bench builds one per image). Encoding
  one 512x512 frame takes about 3 ms on one core (OpenCV 4.x; measured in
  ``benchmarks/baselines_nordland.py``), nearly all of it in ``HOGDescriptor.compute``.

Memory: 35721 float32 values = 143 kB per place (143 MB for a 1000-place map); ``dtype="float16"``
stores them in half the space (71 kB per place). Nordland validation block (places 1000..1999,
winter vs summer, tolerance 1; ``benchmarks/map_scale.py``, ``reference_dtype``): R@1 0.500 either
way, standard AUC 0.3582 (float32) against 0.3575, VPR-Bench AUC 0.7164 against 0.7150. It is not
faster: torch's float16 product on the CPU runs at about the float32 speed here.
"""
from __future__ import annotations

import threading
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from ..images import ImageInput, check_image, resize_gray
from .base import REFERENCE_DTYPES, Param, Technique, as_similarity, require

WIN_SIZE = (512, 512)
BLOCK_SIZE = (16, 16)
BLOCK_STRIDE = (8, 8)
CELL_SIZE = (16, 16)
N_BINS = 9
#: 63 x 63 blocks of one 16x16 cell, 9 bins each
DESCRIPTOR_SIZE = (
    ((WIN_SIZE[0] - BLOCK_SIZE[0]) // BLOCK_STRIDE[0] + 1)
    * ((WIN_SIZE[1] - BLOCK_SIZE[1]) // BLOCK_STRIDE[1] + 1)
    * (BLOCK_SIZE[0] // CELL_SIZE[0]) * (BLOCK_SIZE[1] // CELL_SIZE[1]) * N_BINS
)

_local = threading.local()


def _descriptor() -> cv2.HOGDescriptor:
    """This thread's HOGDescriptor (``compute`` is not documented as thread-safe)."""
    hog = getattr(_local, "hog", None)
    if hog is None:
        if not hasattr(cv2, "HOGDescriptor"):  # opencv-python-headless 5.x dropped it
            raise RuntimeError("this OpenCV build has no cv2.HOGDescriptor: install opencv-python-headless 4.x")
        hog = cv2.HOGDescriptor(WIN_SIZE, BLOCK_SIZE, BLOCK_STRIDE, CELL_SIZE, N_BINS)
        _local.hog = hog
    return hog


def l2_normalise(x: np.ndarray) -> np.ndarray:
    """Rows of ``x`` scaled to unit L2 norm (float32); all-zero rows stay zero."""
    x = np.asarray(x, dtype=np.float32)
    norms = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, norms, out=np.zeros_like(x), where=norms > 0)


class HOG(Technique):
    """VPR-Bench's HOG: 512x512, cell 16, block 16 stride 8, 9 bins; cosine similarity."""

    name = "hog"
    appendable = True
    params_spec = {"grayscale": Param(True, bool), "dtype": Param("float32", str, choices=REFERENCE_DTYPES)}
    # exact: VPR-Bench parity (its published AUC/EP are reproduced from full-resolution decodes)
    input = ImageInput(size=WIN_SIZE, exact=True)

    def input_spec(self) -> ImageInput:
        return ImageInput(color=not self.grayscale, size=WIN_SIZE, exact=True)

    def __init__(self, grayscale: bool = True, dtype: str = "float32") -> None:
        super().__init__()
        if dtype not in REFERENCE_DTYPES:
            raise ValueError(f"hog: dtype must be one of {REFERENCE_DTYPES}, got {dtype!r}")
        self.grayscale = bool(grayscale)
        self.dtype = dtype
        self._refs: np.ndarray | None = None  # (N, D) float32 or float16, rows L2-normalised

    # -- encoding ------------------------------------------------------------------------------
    def _prepare(self, image: np.ndarray) -> np.ndarray:
        if self.grayscale:
            return resize_gray(image, WIN_SIZE)
        if image.ndim == 2:
            return cv2.resize(image, WIN_SIZE, interpolation=cv2.INTER_LINEAR)
        if image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        h, w = image.shape[:2]
        interp = cv2.INTER_AREA if w >= WIN_SIZE[0] and h >= WIN_SIZE[1] else cv2.INTER_LINEAR
        return cv2.resize(image, WIN_SIZE, interpolation=interp)

    def describe(self, image: np.ndarray) -> np.ndarray:
        """The raw (not re-normalised) (D,) float32 HOG descriptor of one image."""
        image = check_image(image)
        return np.asarray(_descriptor().compute(self._prepare(image))).reshape(-1)

    def encode_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, D) float32 L2-normalised descriptors."""
        out = np.empty((len(images), DESCRIPTOR_SIZE), dtype=np.float32)
        for i, image in enumerate(images):
            out[i] = self.describe(image)
        return l2_normalise(out)

    # -- fitting and matching ------------------------------------------------------------------
    def _fit(self, references: list[np.ndarray], progress) -> None:
        refs = np.empty((len(references), DESCRIPTOR_SIZE), dtype=np.float32)
        for i, image in enumerate(references):
            refs[i] = self.describe(image)
            if progress is not None:
                progress((i + 1) / len(references), f"{i + 1}/{len(references)} references")
        self._refs = l2_normalise(refs).astype(self.dtype)

    def _extend(self, references: list[np.ndarray], progress) -> None:
        new = HOG(self.grayscale, self.dtype)
        new._fit(references, progress)
        self._refs = np.concatenate([self._refs, new._refs])

    def match_batch(self, encoded: Any) -> np.ndarray:
        """(Q, N) cosine similarities: one matrix product of normalised descriptors (with float16
        references, torch's float16 product: float32 accumulation, the result rounded to float16)."""
        if self._refs is None:
            self.n_places  # raises NotFittedError
        assert self._refs is not None
        q = _check_encoded(encoded, DESCRIPTOR_SIZE, self.name)
        if self._refs.dtype == np.float16:
            with torch.inference_mode():
                prod = torch.from_numpy(np.ascontiguousarray(q, np.float16)) @ torch.from_numpy(self._refs).T
            return as_similarity(prod.numpy())
        return as_similarity(q @ self._refs.T)

    # -- persistence ---------------------------------------------------------------------------
    def params(self) -> dict[str, Any]:
        return {"grayscale": self.grayscale, "dtype": self.dtype}

    def arrays(self) -> dict[str, np.ndarray]:
        if self._refs is None:
            self.n_places  # raises NotFittedError
        assert self._refs is not None
        return {"descriptors": self._refs}

    def _load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        refs = require(arrays, "descriptors", (n_places, DESCRIPTOR_SIZE), self.dtype)
        self._refs = refs if refs.dtype == np.float32 else np.array(refs)  # torch wants a writable buffer


def _check_encoded(encoded: Any, dim: int, name: str) -> np.ndarray:
    """``encoded`` as a (Q, dim) float32 array; ValueError when it is something else."""
    q = np.asarray(encoded)
    if q.ndim != 2 or q.shape[1] != dim:
        raise ValueError(f"{name}: encoded queries must have shape (Q, {dim}), got {q.shape}")
    return q.astype(np.float32, copy=False)
