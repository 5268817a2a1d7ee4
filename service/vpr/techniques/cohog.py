"""CoHOG: entropy-selected regional HOG descriptors, matched region against region.

Source: Zaffar, Ehsan, Milford & McDonald-Maier, "CoHOG: A Light-Weight, Compute-Efficient, and
Training-Free Visual Place Recognition Technique for Changing Environments", IEEE RA-L 5(2), 2020;
implemented as in VPR-Bench (Zaffar et al., IJCV 2021), ``VPR_Techniques/CoHOG_Python/CoHOG.py`` and
its ``Hog_feature/hog.pyx``; thesis ch. 2.1.1.

Descriptor (every image, reference or query):

1. grayscale, resized to 512x512;
2. gamma: ``I <- 255 sqrt(I / max I)`` (an all-black frame stays black instead of VPR-Bench's NaN);
3. gradients: 5x5 Sobel in x and y; VPR-Bench's "magnitude" is ``|0.5 gx + 0.5 gy|`` (an
   ``addWeighted`` where a norm was probably meant) and the angle is ``atan2(gy, gx)`` in [0, 360);
   both are reproduced by default (``magnitude="vprbench"``); ``magnitude="l2"`` uses
   ``sqrt(gx^2 + gy^2)`` instead;
4. 32 x 32 cells of 16x16 pixels, 8 signed orientation bins of 45 degrees: each pixel's magnitude is
   split linearly between the two bins whose centres (0, 45, ..., 315 degrees) bracket its angle (an
   angle of exactly 360, which ``cv2.phase`` returns for a tiny negative gy, counts as 0 degrees;
   hog.pyx sends it to bin 7 -- a few pixels per image, a change of a few 1e-3 in a block value);
5. 31 x 31 = 961 blocks of 2x2 cells at a one-cell stride, each the 32 values
   ``[cell(i, j), cell(i, j+1), cell(i+1, j), cell(i+1, j+1)]``, L2-normalised (a zero block stays zero).

Region goodness (query side only, as VPR-Bench):

- the 512x512 grayscale image is resized to 100x100 (bilinear, as ``cv2.resize``'s default);
- its local entropy (bits) in a disk of radius 5 (81 pixels; at the border only the pixels inside the
  image count, as ``skimage.filters.rank.entropy``) -- computed here by :func:`local_entropy`
  (skimage is not a dependency; the test suite checks it against a direct per-pixel histogram);
- the entropy map is resized back to 512x512 (bilinear) and region (a, b) gets the mean of the map over
  its 32x32-pixel block divided by 8 (VPR-Bench: ``sum / (8 * 16 * 4 * 16)``), i.e. the entropy in units
  of 8 bits; the region is *good* when this is >= ``entropy_threshold`` (0.4).

Score of a query against a reference: the mean, over the good query regions, of the best dot product
with any of the reference's 961 regions (VPR-Bench's ``conv_match_dotproduct``). Fallback (our
decision): when no query region is good (VPR-Bench divides by zero and returns NaN), all 961 regions
count.

Encoded query layout: a (961, 33) float32 array per image -- columns 0..31 the region descriptors,
column 32 the goodness (1.0 or 0.0) -- so a batch is one (Q, 961, 33) array.

Cost: a query's good regions (G of 961) against one reference are G x 961 x 32 multiply-adds (59 MFLOP
when all count), done as ``torch.matmul`` of the stacked good regions of all queries in the batch
against REF_BATCH references at a time, then a max over the reference regions. About 0.6 ms per
reference per full query on one idle core (AVX-512), so ~0.4 s per query at N = 1000 with Nordland's
~65% good regions. Memory stays bounded whatever N and the batch: the live product is at most
``max_rows`` x REF_BATCH x 961 floats and the maxima buffer REF_CHUNK_BYTES. A map stores 961 x 32
float32 values = 123 kB per place.

Threads: the products are small (~5 ms each), and torch's intra-op thread pool makes them *slower*
when the machine's cores are busy -- measured 4 to 10x slower with 2 threads than with 1 while other
processes used the second core. Serve CoHOG with ``torch.set_num_threads(1)`` and parallelise across
queries; the benchmark and the CI test do so. (This module does not change the process-wide setting.)

Checked against VPR-Bench's precomputed CoHOG matrix of the corridor dataset (computed with the real
skimage and hog.pyx): correlation 0.99983, largest difference 0.0028, same top-1 match on 96% of the
queries, R@1 0.631 against 0.622 (tests/vpr/test_baselines.py).

Measured on the Nordland validation block (winter vs summer, tolerance 1): all of it (places
1000..1999) R@1 0.080 against HOG's 0.500 (benchmarks/baselines_nordland.py); places 1000..1099 R@1
0.24 (HOG 0.73), ``magnitude="l2"`` 0.25, entropy threshold 0 (every region counts) 0.20. CoHOG's
best-match-anywhere regions discard the layout HOG keeps, and Nordland's 64x32 frames are blown up
8x before either sees them; nothing suggests an implementation error (see the corridor check).
"""
from __future__ import annotations

from typing import Any, Sequence

import cv2
import numpy as np
import torch

from ..images import ImageInput, check_image, resize_gray
from .base import Param, Technique, as_similarity, require

SIZE = 512
CELL = 16
BINS = 8
ANGLE_UNIT = 360.0 / BINS
N_CELLS = SIZE // CELL  # 32
GRID = N_CELLS - 1  # 31
N_REGIONS = GRID * GRID  # 961
DEPTH = 4 * BINS  # 32 values per region
ENTROPY_SIZE = 100
ENTROPY_RADIUS = 5
ENTROPY_THRESHOLD = 0.4
DEFAULT_MAX_ROWS = 1024
REF_BATCH = 4  # references per matrix product (measured best on one core: 1.04 ms/ref against 1.2 for 1)
REF_CHUNK_BYTES = 4 * 2**20  # bound on the buffer of per-reference maxima
MAGNITUDES = ("vprbench", "l2")


# -- local entropy -----------------------------------------------------------------------------
def disk_offsets(radius: int) -> np.ndarray:
    """(K, 2) (dy, dx) offsets of a disk footprint: dy^2 + dx^2 <= radius^2 (skimage's ``disk``)."""
    r = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(r, r, indexing="ij")
    inside = dy * dy + dx * dx <= radius * radius
    return np.stack([dy[inside], dx[inside]], axis=1)


def local_entropy(gray: np.ndarray, radius: int = ENTROPY_RADIUS) -> np.ndarray:
    """(H, W) float64 Shannon entropy (bits) of the grey levels in a disk around every pixel.

    Pixels outside the image are not counted (the neighbourhood shrinks at the border), as in
    ``skimage.filters.rank.entropy(gray, disk(radius))``. Vectorised: every pixel's neighbourhood is
    gathered into a row (out-of-image pixels get a sentinel that sorts last), rows are sorted, the runs
    of equal values are their histogram, and ``H = log2 n - (1/n) sum_runs c log2 c``. About 6 ms for
    the 100x100 map on one core.
    """
    if gray.dtype != np.uint8 or gray.ndim != 2:
        raise ValueError(f"local_entropy needs a 2-D uint8 image, got {gray.dtype} {gray.shape}")
    h, w = gray.shape
    offsets = disk_offsets(radius)
    k = len(offsets)
    sentinel = 256  # sorts after every grey level; marks "outside the image"
    padded = np.full((h + 2 * radius, w + 2 * radius), sentinel, dtype=np.int16)
    padded[radius:radius + h, radius:radius + w] = gray
    windows = np.lib.stride_tricks.sliding_window_view(padded, (2 * radius + 1, 2 * radius + 1))
    neigh = np.sort(windows[:, :, offsets[:, 0] + radius, offsets[:, 1] + radius].reshape(h * w, k), axis=1)
    flat = neigh.ravel()
    starts = np.empty(flat.size, dtype=bool)
    starts[0] = True
    np.not_equal(flat[1:], flat[:-1], out=starts[1:])
    starts[::k] = True  # a run never crosses a row
    first = np.flatnonzero(starts)
    length = np.diff(first, append=flat.size)
    clogc = np.zeros(k + 1)
    clogc[1:] = np.arange(1, k + 1) * np.log2(np.arange(1, k + 1))
    weight = np.where(flat[first] != sentinel, clogc[length], 0.0)
    sum_clogc = np.bincount(first // k, weights=weight, minlength=h * w)
    # n = in-image pixels of every footprint: the footprint's overlap with the image
    inside = np.zeros((2 * radius + 1, 2 * radius + 1), dtype=np.float32)
    inside[offsets[:, 0] + radius, offsets[:, 1] + radius] = 1.0
    n = cv2.filter2D(np.ones((h, w), np.float32), -1, inside, borderType=cv2.BORDER_CONSTANT)
    n = np.rint(n).astype(np.float64).reshape(h * w)
    ent = np.log2(n) - sum_clogc / n
    return np.maximum(ent, 0.0).reshape(h, w)


def region_entropy(gray512: np.ndarray) -> np.ndarray:
    """(961,) normalised entropy of every region of a 512x512 grayscale image, as VPR-Bench maps it."""
    small = cv2.resize(gray512, (ENTROPY_SIZE, ENTROPY_SIZE), interpolation=cv2.INTER_LINEAR)
    ent = cv2.resize(local_entropy(small), (SIZE, SIZE), interpolation=cv2.INTER_LINEAR)
    cells = ent.reshape(N_CELLS, CELL, N_CELLS, CELL).sum(axis=(1, 3))
    blocks = cells[:-1, :-1] + cells[:-1, 1:] + cells[1:, :-1] + cells[1:, 1:]
    return (blocks / (8.0 * (2 * CELL) ** 2)).reshape(N_REGIONS)


# -- regional HOG ------------------------------------------------------------------------------
def regional_hog(gray512: np.ndarray, magnitude: str = "vprbench") -> np.ndarray:
    """(961, 32) float32 L2-normalised 2x2-cell block descriptors of a 512x512 grayscale image."""
    img = gray512.astype(np.float32)
    top = float(img.max())
    if top > 0:
        img = np.sqrt(img * np.float32(1.0 / top)) * np.float32(255.0)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=5)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=5)
    if magnitude == "vprbench":
        mag = np.abs(cv2.addWeighted(gx, 0.5, gy, 0.5, 0.0))
    else:
        mag = cv2.magnitude(gx, gy)
    angle = cv2.phase(gx, gy, angleInDegrees=True)  # [0, 360]
    t = angle * np.float32(1.0 / ANGLE_UNIT)
    lower = t.astype(np.int32)  # floor for t >= 0
    frac = t - lower
    lower &= BINS - 1  # t == 8 (an angle of exactly 360) wraps to bin 0
    upper = (lower + 1) & (BINS - 1)
    w_up = mag * frac
    w_low = mag - w_up
    weights = np.zeros((SIZE * SIZE, BINS), dtype=np.float32)
    rows = np.arange(SIZE * SIZE)
    weights[rows, lower.ravel()] = w_low.ravel()
    weights[rows, upper.ravel()] = w_up.ravel()  # upper != lower: no overwrite
    # Cell histograms up to a common factor (256): area-averaging by 16 in both directions. The
    # factor cancels in the block normalisation.
    cells = cv2.resize(weights.reshape(SIZE, SIZE, BINS), (N_CELLS, N_CELLS), interpolation=cv2.INTER_AREA)
    blocks = np.concatenate(
        [cells[:-1, :-1], cells[:-1, 1:], cells[1:, :-1], cells[1:, 1:]], axis=2
    ).reshape(N_REGIONS, DEPTH)
    norms = np.linalg.norm(blocks, axis=1, keepdims=True)
    return np.divide(blocks, norms, out=np.zeros_like(blocks), where=norms > 0)


class CoHOG(Technique):
    """Zaffar et al.'s CoHOG as VPR-Bench: 961 regional HOGs, entropy-selected query regions."""

    name = "cohog"
    params_spec = {
        "entropy_threshold": Param(ENTROPY_THRESHOLD, float, 0.0, 1.0),
        "magnitude": Param("vprbench", str, choices=MAGNITUDES),
        "max_rows": Param(DEFAULT_MAX_ROWS, int, 1, 1 << 20),
    }
    input = ImageInput(size=(SIZE, SIZE), exact=True)  # exact: VPR-Bench parity

    def __init__(
        self,
        entropy_threshold: float = ENTROPY_THRESHOLD,
        magnitude: str = "vprbench",
        max_rows: int = DEFAULT_MAX_ROWS,
    ) -> None:
        super().__init__()
        if magnitude not in MAGNITUDES:
            raise ValueError(f"cohog: magnitude must be one of {MAGNITUDES}, got {magnitude!r}")
        if int(max_rows) < 1:
            raise ValueError("cohog: max_rows must be >= 1")
        self.entropy_threshold = float(entropy_threshold)
        self.magnitude = magnitude
        self.max_rows = int(max_rows)
        # (N, 32, 961) float32: reference regions as columns, the layout torch.mm reads fastest
        self._refs_t: np.ndarray | None = None

    # -- encoding ------------------------------------------------------------------------------
    def _describe(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gray = resize_gray(check_image(image), (SIZE, SIZE))
        return regional_hog(gray, self.magnitude), gray

    def encode_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, 961, 33) float32: region descriptors in columns 0..31, goodness (0/1) in column 32."""
        out = np.empty((len(images), N_REGIONS, DEPTH + 1), dtype=np.float32)
        for i, image in enumerate(images):
            desc, gray = self._describe(image)
            out[i, :, :DEPTH] = desc
            out[i, :, DEPTH] = region_entropy(gray) >= self.entropy_threshold
        return out

    # -- fitting and matching ------------------------------------------------------------------
    def _fit(self, references: list[np.ndarray], progress) -> None:
        refs_t = np.empty((len(references), DEPTH, N_REGIONS), dtype=np.float32)
        for i, image in enumerate(references):
            refs_t[i] = self._describe(image)[0].T
            if progress is not None:
                progress((i + 1) / len(references), f"{i + 1}/{len(references)} references")
        self._refs_t = refs_t

    @staticmethod
    def good_regions(encoded_query: np.ndarray) -> np.ndarray:
        """Indices of the regions that count for one encoded (961, 33) query (all if none is good)."""
        good = np.flatnonzero(encoded_query[:, DEPTH] > 0.5)
        return good if good.size else np.arange(N_REGIONS)

    def match_batch(self, encoded: Any) -> np.ndarray:
        """(Q, N): mean over good query regions of the best dot product with any reference region."""
        if self._refs_t is None:
            self.n_places  # raises NotFittedError
        assert self._refs_t is not None
        q = np.asarray(encoded)
        if q.ndim != 3 or q.shape[1:] != (N_REGIONS, DEPTH + 1):
            raise ValueError(f"cohog: encoded queries must have shape (Q, {N_REGIONS}, {DEPTH + 1}), got {q.shape}")
        assert self._refs_t is not None
        n_q, n = q.shape[0], self._refs_t.shape[0]
        if n_q == 0:
            return np.empty((0, n), dtype=np.float32)
        # The good regions of all queries, stacked; owner[i] = the query row i belongs to.
        goods = [self.good_regions(q[i]) for i in range(n_q)]
        rows = np.ascontiguousarray(np.concatenate([q[i, g, :DEPTH] for i, g in enumerate(goods)]), dtype=np.float32)
        owner = np.concatenate([np.full(g.size, i) for i, g in enumerate(goods)])
        counts = np.array([g.size for g in goods], dtype=np.float64)
        sums = np.zeros((n_q, n), dtype=np.float64)
        refs = torch.from_numpy(self._refs_t)
        with torch.inference_mode():
            # Row blocks of at most max_rows query regions; each product takes REF_BATCH references,
            # so the live product is max_rows x REF_BATCH x 961 floats (16 MB at the defaults) and
            # the per-reference maxima are reduced to per-query sums every ref_chunk references.
            for r0 in range(0, rows.shape[0], self.max_rows):
                block = torch.from_numpy(rows[r0:r0 + self.max_rows])
                m = block.shape[0]
                own = owner[r0:r0 + m]  # ascending, so each query's rows are one run
                starts = np.concatenate([[0], np.flatnonzero(np.diff(own)) + 1])
                ref_chunk = max(REF_BATCH, REF_CHUNK_BYTES // (4 * m) // REF_BATCH * REF_BATCH)
                best = torch.empty((min(ref_chunk, n), m), dtype=torch.float32)
                for c0 in range(0, n, ref_chunk):
                    c1 = min(n, c0 + ref_chunk)
                    for b0 in range(c0, c1, REF_BATCH):
                        b1 = min(c1, b0 + REF_BATCH)
                        torch.amax(torch.matmul(block, refs[b0:b1]), dim=2, out=best[b0 - c0:b1 - c0])
                    part = np.add.reduceat(best[:c1 - c0].numpy(), starts, axis=1, dtype=np.float64)
                    sums[own[starts], c0:c1] += part.T
        return as_similarity(sums / counts[:, None])

    # -- persistence ---------------------------------------------------------------------------
    def params(self) -> dict[str, Any]:
        return {"entropy_threshold": self.entropy_threshold, "magnitude": self.magnitude, "max_rows": self.max_rows}

    def arrays(self) -> dict[str, np.ndarray]:
        """``regions``: (N, 961, 32) float32 region descriptors (a transposed view of the match layout)."""
        if self._refs_t is None:
            self.n_places  # raises NotFittedError
        assert self._refs_t is not None
        return {"regions": self._refs_t.transpose(0, 2, 1)}

    def _load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        regions = require(arrays, "regions", (n_places, N_REGIONS, DEPTH), np.float32)
        self._refs_t = np.ascontiguousarray(regions.transpose(0, 2, 1))
