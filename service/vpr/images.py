"""Image handling shared by every technique: validation, decoding, grayscale, resizing, region grids.

Thesis references:
- ch. 3.1.1 (Fig. 3.1): DrosoNet sees a 64x32 (width x height) grayscale image;
- ch. 4.1.2 (Eq. 4.1, 4.5): RegionDrosoNet cuts the image into the cells of several (rows, cols)
  grids, converts each cell to grayscale and resizes it to 64x32 on its own.

Images are numpy ``uint8`` arrays, either ``(H, W)`` grayscale or ``(H, W, 3)`` BGR (OpenCV's order).

Region cropping (a decision recorded here): every grid of Eq. 4.5 has 1, 2 or 4 rows and 1, 2 or 4
columns, so every cell is a union of cells of the 4x4 grid. We therefore resize the full-resolution
frame once, with area interpolation, to 256x128 (a 4x4 mosaic of 64x32 cells) and build every region
by exact box-averaging of that mosaic (both steps in integers, :mod:`service.vpr._kernels`). For a
frame at least 256x128 this equals cropping each cell
from the full-resolution frame and area-resizing it to 64x32 (an area-resize output pixel is the mean
of its input footprint; the mean of k equal adjacent footprints is the mean of their union), up to
float rounding; it costs one resize instead of 41. Smaller frames (e.g. Nordland's 64x32 PNGs) are
upscaled to 256x128 with bilinear interpolation first, as a per-cell resize would do.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from . import _kernels

DROSO_SIZE = (64, 32)  # (width, height), thesis ch. 3.1.1
REGION_GRIDS: tuple[tuple[int, int], ...] = ((1, 1), (1, 4), (4, 1), (2, 4), (4, 2), (4, 4))  # Eq. 4.5
MAX_PIXELS = 40_000_000  # a frame larger than this is rejected before any work is done
MIN_SIDE = 8

cv2.setNumThreads(1)  # frames are small: OpenCV's own thread pool only adds contention here


class ImageError(ValueError):
    """An image (file, bytes or array) that cannot be used; the message says why."""


@dataclass(frozen=True)
class ImageInput:
    """What a technique reads from an image, declared on the technique (``Technique.input_spec``).

    ``color``: it needs the colour channels (else it sees grayscale). ``size``: its working size
    (width, height), the resolution its pre-processing reduces every image to; a decoder may hand
    it any image at least that large in both sides without changing what it computes more than
    the measured tolerance of a reduced decode. ``exact``: it must see the image as decoded at full
    resolution (e.g. to reproduce published figures), so no reduced decode is used for it.
    """

    color: bool = False
    size: tuple[int, int] | None = None
    exact: bool = False


def check_image(image: np.ndarray, what: str = "image") -> np.ndarray:
    """Validate an image array and return it unchanged; raise :class:`ImageError` if unusable."""
    if not isinstance(image, np.ndarray):
        raise ImageError(f"{what}: expected a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ImageError(f"{what}: expected dtype uint8, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (3, 4)):
        raise ImageError(f"{what}: expected shape (H, W) or (H, W, 3), got {image.shape}")
    h, w = image.shape[:2]
    if h < MIN_SIDE or w < MIN_SIDE:
        raise ImageError(f"{what}: {w}x{h} is too small (minimum {MIN_SIDE}x{MIN_SIDE})")
    if h * w > MAX_PIXELS:
        raise ImageError(f"{what}: {w}x{h} exceeds the limit of {MAX_PIXELS} pixels")
    return image


def decode_image(data: bytes, what: str = "image", max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """Decode PNG/JPEG/... bytes to a grayscale or BGR uint8 array.

    The header is read first, so an image whose declared size exceeds ``max_pixels`` is rejected
    before its pixels are decoded (a decompression bomb never allocates).
    """
    if not data:
        raise ImageError(f"{what}: empty file")
    width, height = _declared_size(data)
    if width is not None and height is not None and width * height > max_pixels:
        raise ImageError(f"{what}: {width}x{height} exceeds the limit of {max_pixels} pixels")
    buf = np.frombuffer(data, dtype=np.uint8)
    image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(f"{what}: not a readable image (corrupt, truncated or unsupported format)")
    if image.dtype != np.uint8:  # 16-bit PNG/TIFF: keep the high byte
        image = (image >> 8).astype(np.uint8) if image.dtype == np.uint16 else image.astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return check_image(image, what)


def _declared_size(data: bytes) -> tuple[int | None, int | None]:
    """(width, height) from a PNG or JPEG header without decoding; (None, None) if unknown."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(data):
            if data[i] != 0xFF:
                return None, None
            marker = data[i + 1]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                return int.from_bytes(data[i + 7:i + 9], "big"), int.from_bytes(data[i + 5:i + 7], "big")
            i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None, None


def read_image(path: str) -> np.ndarray:
    """Read and decode an image file; errors name the file."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise ImageError(f"{path}: cannot read ({exc.strerror})") from exc
    return decode_image(data, what=str(path))


def to_gray(image: np.ndarray) -> np.ndarray:
    """Grayscale uint8 view of an image (a no-op for grayscale input)."""
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def resize_gray(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Grayscale, resized to ``size`` = (width, height): area interpolation when shrinking."""
    gray = to_gray(image)
    h, w = gray.shape
    if (w, h) == size:
        return gray
    interp = cv2.INTER_AREA if w >= size[0] and h >= size[1] else cv2.INTER_LINEAR
    return cv2.resize(gray, size, interpolation=interp)


def droso_input(image: np.ndarray) -> np.ndarray:
    """The whole-image DrosoNet input: 64x32 grayscale flattened to 2048 uint8 values (ch. 3.1.1)."""
    return resize_gray(image, DROSO_SIZE).reshape(-1)


@dataclass(frozen=True)
class RegionLayout:
    """The P regions of a list of (rows, cols) grids (Eq. 4.1), in grid order, row-major cells."""

    grids: tuple[tuple[int, int], ...] = REGION_GRIDS

    def __post_init__(self) -> None:
        for rows, cols in self.grids:
            if rows not in (1, 2, 4) or cols not in (1, 2, 4):
                raise ValueError(f"grid {rows}x{cols}: rows and cols must each be 1, 2 or 4")

    @property
    def n_regions(self) -> int:
        return sum(r * c for r, c in self.grids)

    def regions(self, image: np.ndarray) -> np.ndarray:
        """(P, 2048) uint8: every region as a flattened 64x32 grayscale image."""
        return self.regions_batch([image])[0]

    def regions_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, P, 2048) uint8 region inputs of several images."""
        wc, hc = DROSO_SIZE
        grids = np.asarray(self.grids, dtype=np.int64)
        out = np.empty((len(images), self.n_regions, hc * wc), dtype=np.uint8)
        for i, image in enumerate(images):
            # Each cell of a grid covers (4/rows) x (4/cols) mosaic cells: an exact box average of the
            # mosaic by those integer factors, rounded half to even, gives the cells (compiled).
            _kernels.region_cells(mosaic(image), grids, hc, wc, out[i])
        return out


def mosaic(image: np.ndarray) -> np.ndarray:
    """The 256x128 (4x4 cells of 64x32) grayscale mosaic of a frame: an exact integer area shrink
    (equal to OpenCV's INTER_AREA up to its float rounding at exact halves, compiled, about 0.6x its
    time for 640x480), or OpenCV's bilinear upscale for a frame smaller than the mosaic."""
    gray = to_gray(image)
    h, w = gray.shape
    size = (4 * DROSO_SIZE[0], 4 * DROSO_SIZE[1])
    if (w, h) == size:
        return gray
    if w < size[0] or h < size[1]:
        return cv2.resize(gray, size, interpolation=cv2.INTER_LINEAR)
    iy, wy, dy, ix, wx, dx = _shrink_taps(h, w, size[1], size[0])
    return _kernels.area_shrink(np.ascontiguousarray(gray), iy, wy, ix, wx, dy * dx,
                                np.empty((size[1], size[0]), dtype=np.uint8))


@functools.lru_cache(maxsize=16)
def _shrink_taps(h: int, w: int, out_h: int, out_w: int) -> tuple:
    return (*_kernels.area_taps(h, out_h), *_kernels.area_taps(w, out_w))
