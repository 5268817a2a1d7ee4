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
import io
import math
import os
import re
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from struct import error as struct_error
from typing import TypeVar

import cv2
import numpy as np
from PIL import BmpImagePlugin, ImageFile, JpegImagePlugin, PngImagePlugin, PpmImagePlugin, TiffImagePlugin

from . import _kernels

DROSO_SIZE = (64, 32)  # (width, height), thesis ch. 3.1.1
REGION_GRIDS: tuple[tuple[int, int], ...] = ((1, 1), (1, 4), (4, 1), (2, 4), (4, 2), (4, 4))  # Eq. 4.5
MAX_PIXELS = 40_000_000  # a frame larger than this is rejected before any work is done (and OpenCV's guard)
MIN_SIDE = 8
K = TypeVar("K")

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


class ImageTooLarge(ImageError):
    """An image whose declared (header) size exceeds the pixel limit: refused before any pixel exists."""


def check_pixels(width: int, height: int, what: str = "image", max_pixels: int = MAX_PIXELS) -> None:
    """Refuse a declared size before any pixel is allocated: :class:`ImageTooLarge` above
    ``max_pixels``, :class:`ImageError` for a side that is not positive. Every declared size goes
    through here: an encoded image's header (:func:`decode_for`), a raw frame's, a recorded image
    message's."""
    if width <= 0 or height <= 0:
        raise ImageError(f"{what}: declared size {width}x{height} is not an image")
    if width * height > max_pixels:
        raise ImageTooLarge(f"{what}: {width}x{height} exceeds the limit of {max_pixels} pixels")


#: The encoded formats we decode, by the first bytes that identify them (the same signatures OpenCV's
#: decoders match, so the decoder OpenCV picks is the one whose header we read). Anything else
#: (GIF, JPEG 2000, HDR, EXR, PAM, PFM, BigTIFF, Sun raster, ...) is refused before it reaches OpenCV.
FORMATS: tuple[str, ...] = ("JPEG", "PNG", "WEBP", "TIFF", "BMP", "PNM")
_PILLOW_READERS: dict[str, Callable[[io.BytesIO], ImageFile.ImageFile]] = {
    "JPEG": JpegImagePlugin.JpegImageFile, "PNG": PngImagePlugin.PngImageFile,
    "TIFF": TiffImagePlugin.TiffImageFile, "BMP": BmpImagePlugin.BmpImageFile, "PNM": PpmImagePlugin.PpmImageFile,
}


def sniff_format(data: bytes) -> str | None:
    """The format of encoded image bytes, by content (never by file name); None if not accepted."""
    if data[:3] == b"\xff\xd8\xff":
        return "JPEG"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "PNG"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "WEBP"
    if data[:4] in (b"II*\x00", b"MM\x00*"):
        return "TIFF"
    if data[:2] == b"BM":
        return "BMP"
    if data[:1] == b"P" and data[1:2] in (b"1", b"2", b"3", b"4", b"5", b"6") and data[2:3].isspace():
        return "PNM"
    return None


@dataclass(frozen=True)
class Header:
    """What an encoded image's header says it costs to decode, read without decoding a pixel
    (:func:`read_header`): the declared size, samples per pixel and bits per sample, the largest
    block the decoder must hold at once besides its output (a TIFF tile or strip, a progressive
    JPEG's coefficient buffer), and a JPEG's scans (each one a pass of the entropy decoder over
    every block of its components)."""

    fmt: str
    width: int
    height: int
    channels: int = 3  # samples per pixel as stored (a palette counts as 3, alpha included)
    bits: int = 8  # bits per sample
    scans: int = 1  # JPEG: SOS markers (1 for other formats)
    progressive: bool = False
    tile: tuple[int, int] | None = None  # TIFF: the tile (or strip: width x rows) the decoder fills
    work_bytes: int = 0  # what the decoder holds besides its output (tile/strip buffer, coefficients)

    @property
    def pixels(self) -> int:
        return self.width * self.height

    @property
    def wide(self) -> bool:
        """More than 8 bits per sample: decoded straight to 8 bits (OpenCV's 8-bit reads drop the low
        byte), never through a 16-bit image of the whole frame."""
        return self.bits > 8

    def output_bytes(self) -> int:
        """The decoded array's size: 8-bit samples, at most 4 of them (a wide image: 1 or 3)."""
        if self.wide:
            return self.pixels * (1 if self.channels == 1 else 3)
        return self.pixels * min(4, max(1, self.channels))


#: Bytes one decode may hold (its output plus the decoder's own buffers), per pixel of the pixel limit:
#: an 8-bit BGR frame at the limit is 3 of them, a progressive colour JPEG's coefficients up to 6 more.
DECODE_BYTES_PER_PIXEL = 10
#: The most scans a progressive JPEG may have (libjpeg's own scripts use 10 for colour, 6 for grey),
#: and scans x pixels at most this many times the pixel limit: the entropy decoder walks every block
#: of a scan's components in every scan, so the cost is scans x pixels whatever the file's size.
MAX_JPEG_SCANS = 64
JPEG_SCAN_PASSES = 16
#: Marker segments a JPEG may have before its image ends (a file of millions of tiny segments is
#: refused by the header pass instead of costing the decoder a call per segment).
MAX_JPEG_SEGMENTS = 4096


def read_header(data: bytes, what: str = "image") -> Header:
    """The header of accepted image bytes (:class:`Header`), no pixel decoded; :class:`ImageError`
    for bytes that are not an accepted format or whose header cannot be read.

    The size is read by Pillow's parser of that format, as its lazy ``Image.open`` does (JPEG
    markers with fill bytes and every SOF type, PNG's IHDR, the first TIFF IFD, BMP and PNM headers;
    no pixel is touched), called directly: the format is the one :func:`sniff_format` found (the
    decoder OpenCV will pick), and Pillow's own bomb check, which would hide the size, is not in the way.
    WebP is the exception: Pillow's WebP reader creates libwebp's animation decoder, which reserves
    the whole canvas (2 GB of address space for a 16383x16383 file), so the size is read from the
    RIFF chunk header as libwebp's ``WebPGetFeatures`` does (VP8X canvas, else VP8/VP8L frame).
    A JPEG's markers are then walked to the end of the image (scans counted, stopping past the cap);
    a TIFF's tile or strip and sample layout come from its first IFD.
    """
    fmt = sniff_format(data)
    if fmt is None:
        raise ImageError(f"{what}: not a readable image: not one of the accepted formats "
                         f"({', '.join(FORMATS)}; recognised by content, not by name)")
    header: Header | None = None
    if fmt == "WEBP":
        size = _webp_size(data)
        if size is not None:
            alpha = data[12:16] == b"VP8X" and bool(data[20] & 0x10)
            header = Header(fmt, size[0], size[1], channels=4 if alpha else 3)
    else:
        try:  # the format's own Pillow parser, straight (no guessing, no bomb check of its own)
            with _PILLOW_READERS[fmt](io.BytesIO(data)) as im:
                header = _header_of(fmt, im, data)
        except (OSError, SyntaxError, ValueError, EOFError, IndexError, KeyError, TypeError, struct_error):
            header = None
    if header is None or header.width <= 0 or header.height <= 0:
        raise ImageError(f"{what}: unreadable {fmt} header (corrupt, truncated or an unsupported variant)")
    return header


def declared_size(data: bytes, what: str = "image") -> tuple[str, int, int]:
    """(format, width, height) read from the header alone (:func:`read_header`)."""
    header = read_header(data, what)
    return header.fmt, header.width, header.height


_MODE_CHANNELS = {"1": 1, "L": 1, "I": 1, "F": 1, "LA": 2, "La": 2, "P": 3, "PA": 4, "RGB": 3, "YCbCr": 3,
                  "LAB": 3, "HSV": 3, "RGBA": 4, "RGBa": 4, "RGBX": 4, "CMYK": 4}


def _header_of(fmt: str, im: ImageFile.ImageFile, data: bytes) -> Header:
    width, height = (int(v) for v in im.size)
    channels = _MODE_CHANNELS.get(im.mode, 1 if im.mode.startswith("I;16") else 4)
    if fmt == "PNG":  # IHDR: bit depth, colour type (0 grey, 2 RGB, 3 palette, 4 grey+alpha, 6 RGBA)
        bits, ctype = data[24], data[25]
        return Header(fmt, width, height, channels={0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(ctype, 4), bits=bits)
    if fmt == "TIFF":
        return _tiff_header(im, width, height)  # a TiffImageFile: its first IFD in tag_v2
    if fmt == "JPEG":
        return _jpeg_header(data, width, height)
    if fmt == "PNM":
        return Header(fmt, width, height, channels=channels, bits=16 if _pnm_maxval(data) > 255 else 8)
    return Header(fmt, width, height, channels=channels)


def _tiff_header(im: ImageFile.ImageFile, width: int, height: int) -> Header:
    """A TIFF's first IFD: samples, bits and the tile or strip libtiff fills before OpenCV copies it
    out (TIFF 6.0 sections 7 and 15). A tile is at most the image rounded up to 16 (tiles are
    multiples of 16 and no tile lies wholly outside the image); a strip at most the image's rows."""
    tags = im.tag_v2  # type: ignore[attr-defined]  # a TiffImageFile
    samples = int(tags.get(277, 1))
    bits_value = tags.get(258, 1)
    bits = max(int(b) for b in bits_value) if isinstance(bits_value, tuple) else int(bits_value)
    if 322 in tags or 323 in tags:
        tile = (int(tags.get(322, 0)), int(tags.get(323, 0)))
        if tile[0] <= 0 or tile[1] <= 0:
            raise ValueError("tile without a size")
    else:
        rows = int(tags.get(278, height))
        tile = (width, min(max(rows, 1), height))
    sample_bytes = max(1, -(-bits // 8))
    planes = samples if int(tags.get(284, 1)) == 2 else 1  # separate planes: one sample per tile
    work = tile[0] * tile[1] * (samples // planes or 1) * sample_bytes
    return Header("TIFF", width, height, channels=samples, bits=bits, tile=tile, work_bytes=work)


#: The next marker after a scan's entropy-coded data: 0xFF followed by neither a stuffed zero, a
#: restart marker (RSTn: inside the scan) nor a fill byte (T.81 B.1.1.2, B.1.1.5).
_NEXT_MARKER = re.compile(rb"\xff[^\x00\xd0-\xd7\xff]")


def _jpeg_header(data: bytes, width: int, height: int) -> Header:
    """A JPEG's markers walked from SOI to EOI (T.81 B.1-B.2): the frame (SOFn: precision,
    components and their sampling factors, progressive or not) and every scan (SOS), with the
    entropy-coded data between scans skipped by :data:`_NEXT_MARKER`. The walk stops once the scans
    pass :data:`MAX_JPEG_SCANS` (the count is then only known to be above it)."""
    i, n, scans, segments = 2, len(data), 0, 0
    precision, progressive, sampling = 8, False, [(1, 1)] * 3
    while i + 4 <= n and scans <= MAX_JPEG_SCANS:
        if data[i] != 0xFF:
            break
        while i + 1 < n and data[i + 1] == 0xFF:  # fill bytes
            i += 1
        marker = data[i + 1]
        if marker == 0xD9:  # EOI
            break
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:  # parameterless
            i += 2
            continue
        segments += 1
        if segments > MAX_JPEG_SEGMENTS:
            raise ValueError("too many segments")
        end = i + 2 + int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            precision, count = data[i + 4], data[i + 9]
            progressive = marker in (0xC2, 0xC6, 0xCA, 0xCE)
            sampling = [(data[i + 11 + 3 * c] >> 4, data[i + 11 + 3 * c] & 15) for c in range(count)]
        if marker == 0xDA:
            scans += 1
            found = _NEXT_MARKER.search(data, end)
            if found is None:
                break
            i = found.start()
        else:
            i = end
    work = 0
    if progressive:  # the whole image's coefficients are kept between scans: 64 x int16 per block
        hmax = max(h for h, _ in sampling) or 1
        vmax = max(v for _, v in sampling) or 1
        for h, v in sampling:  # a component's blocks: its subsampled size in 8x8 blocks (A.1.1)
            work += math.ceil(math.ceil(width * h / hmax) / 8) * math.ceil(math.ceil(height * v / vmax) / 8) * 128
    return Header("JPEG", width, height, channels=len(sampling), bits=precision, scans=max(scans, 1),
                  progressive=progressive, work_bytes=work)


def _pnm_maxval(data: bytes) -> int:
    """The maxval of a PNM header (P2/P3/P5/P6; 1 for the bitmaps P1/P4), comments skipped."""
    if data[1:2] in (b"1", b"4"):
        return 1
    tokens: list[bytes] = []
    for line in data[2:512].split(b"\n"):
        tokens += line.split(b"#", 1)[0].split()
        if len(tokens) >= 3:
            return int(tokens[2])
    raise ValueError("no maxval")


def check_header(header: Header, what: str = "image", max_pixels: int = MAX_PIXELS) -> None:
    """Refuse, before a pixel is allocated, an image whose decode would cost more than the pixel
    limit allows, whatever its file size: the declared size (:func:`check_pixels`); a TIFF tile
    larger than its image (the image rounded up to 16) -- a lie, :class:`ImageError`; the memory the
    decode holds, its output plus the decoder's largest buffer, above :data:`DECODE_BYTES_PER_PIXEL`
    bytes per pixel of the limit (samples and bits per sample counted), and a JPEG's scans above
    :data:`MAX_JPEG_SCANS` or scans x pixels above :data:`JPEG_SCAN_PASSES` x the limit --
    :class:`ImageTooLarge`. Each message is one line naming the image and the limit."""
    check_pixels(header.width, header.height, what, max_pixels)
    if header.channels > 4 or header.bits > 16:
        raise ImageError(f"{what}: {header.fmt} with {header.channels} samples of {header.bits} bits per "
                         "pixel is not supported (at most 4 samples of 16 bits)")
    if header.tile is not None and header.fmt == "TIFF":
        tw, th = header.tile
        if tw > -(-header.width // 16) * 16 or th > -(-header.height // 16) * 16:
            raise ImageError(f"{what}: TIFF tile {tw}x{th} is larger than its {header.width}x{header.height} "
                             "image")
    budget = DECODE_BYTES_PER_PIXEL * max_pixels
    cost = header.output_bytes() + header.work_bytes
    if cost > budget:
        raise ImageTooLarge(f"{what}: decoding this {header.width}x{header.height} {header.fmt} "
                            f"({header.channels} x {header.bits}-bit samples) needs {cost >> 20} MB; the limit "
                            f"is {budget >> 20} MB ({DECODE_BYTES_PER_PIXEL} bytes x {max_pixels} pixels)")
    if header.scans > 1:
        allowed = min(MAX_JPEG_SCANS, max(1, JPEG_SCAN_PASSES * max_pixels // header.pixels))
        if header.scans > allowed:
            count = f"more than {MAX_JPEG_SCANS}" if header.scans > MAX_JPEG_SCANS else str(header.scans)
            raise ImageTooLarge(f"{what}: JPEG with {count} scans; at most {allowed} for "
                                f"{header.width}x{header.height} pixels")


def _webp_size(data: bytes) -> tuple[int, int] | None:
    """Canvas size of a WebP file from its first chunk (RFC 9649, sections 2.5-2.7)."""
    if len(data) < 30:
        return None
    chunk = data[12:16]
    if chunk == b"VP8X":  # extended format: 24-bit canvas width-1, height-1
        return 1 + int.from_bytes(data[24:27], "little"), 1 + int.from_bytes(data[27:30], "little")
    if chunk == b"VP8 ":  # lossy key frame: 3-byte tag, start code, 14-bit width and height
        if data[23:26] != b"\x9d\x01\x2a":
            return None
        return int.from_bytes(data[26:28], "little") & 0x3FFF, int.from_bytes(data[28:30], "little") & 0x3FFF
    if chunk == b"VP8L":  # lossless: signature 0x2f, then 14-bit width-1 and height-1
        if data[20] != 0x2F:
            return None
        bits = int.from_bytes(data[21:25], "little")
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    return None


# ----------------------------------------------------------------------------- bounded decoding

_decode_slots = threading.BoundedSemaphore(max(1, os.cpu_count() or 1))
_decode_limit = max(1, os.cpu_count() or 1)
_decode_count = threading.Lock()
_decoding = 0  # decodes running now
_decoding_peak = 0  # the most that ran at once since the last set_decode_concurrency


def set_decode_concurrency(n: int) -> None:
    """At most ``n`` pixel decodes run at once in this process (default: the core count), so a burst
    of large legal frames or uploads holds at most ``n`` decoded images (plus the decoder's own
    buffers) at a time; more wait. Header checks are not bounded: they allocate nothing."""
    global _decode_slots, _decode_limit, _decoding_peak
    if n < 1:
        raise ValueError(f"decode concurrency must be at least 1, got {n}")
    _decode_slots, _decode_limit, _decoding_peak = threading.BoundedSemaphore(n), n, 0


def decode_concurrency() -> tuple[int, int]:
    """(the bound, the most decodes that ran at once since it was set)."""
    return _decode_limit, _decoding_peak


@contextmanager
def _decode_slot() -> Iterator[None]:
    global _decoding, _decoding_peak
    with _decode_slots:
        with _decode_count:
            _decoding += 1
            _decoding_peak = max(_decoding_peak, _decoding)
        try:
            yield
        finally:
            with _decode_count:
                _decoding -= 1


# ----------------------------------------------------------------------------- reduced decoding

_REDUCED = {
    (False, 2): cv2.IMREAD_REDUCED_GRAYSCALE_2, (False, 4): cv2.IMREAD_REDUCED_GRAYSCALE_4,
    (False, 8): cv2.IMREAD_REDUCED_GRAYSCALE_8, (True, 2): cv2.IMREAD_REDUCED_COLOR_2,
    (True, 4): cv2.IMREAD_REDUCED_COLOR_4, (True, 8): cv2.IMREAD_REDUCED_COLOR_8,
}


def reduction(fmt: str, width: int, height: int, need: ImageInput | None) -> int:
    """The coarsest libjpeg DCT scale 1/f (f in 8, 4, 2) whose output, ceil(W/f) x ceil(H/f), is still
    at least ``need.size`` in both sides; 1 (full decode) for a non-JPEG, an exact need or no size."""
    if need is None or need.exact or need.size is None or fmt != "JPEG":
        return 1
    for f in (8, 4, 2):
        if math.ceil(width / f) >= need.size[0] and math.ceil(height / f) >= need.size[1]:
            return f
    return 1


def decode_image(data: bytes, what: str = "image", max_pixels: int = MAX_PIXELS,
                 need: ImageInput | None = None) -> np.ndarray:
    """Decode accepted image bytes (:data:`FORMATS`, recognised by content) to a uint8 array.

    The declared size is read from the header first (:func:`declared_size`), so an image above
    ``max_pixels`` raises :class:`ImageTooLarge` before a pixel is allocated (OpenCV's
    ``OPENCV_IO_MAX_IMAGE_PIXELS`` guard stands behind it); at most :func:`set_decode_concurrency`
    decodes run at once; a decoder whose output disagrees with the header is refused.

    ``need=None``: the full image, grayscale or BGR as stored (alpha dropped, 16 bit -> high byte).
    With a technique's ``need`` (``Technique.input_spec()``) a JPEG is decoded at the coarsest
    libjpeg scale that still covers ``need.size`` (:func:`reduction`), grayscale unless
    ``need.color``; other formats and exact needs get the full decode, converted to grayscale unless
    ``need.color``. Serving, training and evaluation all decode here, each technique with its own
    need, so the same file gives a technique the same array everywhere.
    """
    return decode_for(data, {0: need}, what, max_pixels)[0]


def decode_for(data: bytes, needs: Mapping[K, ImageInput | None], what: str = "image",
               max_pixels: int = MAX_PIXELS) -> dict[K, np.ndarray]:
    """The image each of several techniques reads (``needs``: key -> its ``input_spec()``), from one
    header check and one decode per distinct scale: techniques whose needs fall on the same libjpeg
    scale share one array, and one full decode serves every exact, non-JPEG or size-less need.

    A technique's array depends only on the file and its own need, never on which other techniques
    share the frame (under A-MuSIC the set changes from frame to frame), so a frame scored in serving
    and the same file in ``vprloc eval`` or a training give it identical inputs (see
    :func:`decode_image` for the rest).
    """
    if not data:
        raise ImageError(f"{what}: empty file")
    header = read_header(data, what)
    check_header(header, what, max_pixels)
    fmt, width, height = header.fmt, header.width, header.height
    decoded: dict[tuple[int, bool], np.ndarray] = {}
    out: dict[K, np.ndarray] = {}
    for key, need in needs.items():
        f = reduction(fmt, width, height, need)
        color = need is None or need.color
        scale = (f, color if f > 1 else True)
        if scale not in decoded:
            decoded[scale] = _decode(data, what, header, f, color)
        image = decoded[scale]
        if need is not None and not need.color and image.ndim == 3:
            gray = (f, False)
            if gray not in decoded:
                decoded[gray] = check_image(to_gray(image), what)
            image = decoded[gray]
        out[key] = image
    return out


def _decode(data: bytes, what: str, header: Header, f: int, color: bool) -> np.ndarray:
    """One OpenCV decode at scale 1/f (1: as stored, IMREAD_UNCHANGED; more than 8 bits per sample:
    straight to 8 bits, grey or BGR), checked against the header."""
    fmt, width, height = header.fmt, header.width, header.height
    buf = np.frombuffer(data, dtype=np.uint8)
    # IMREAD_UNCHANGED ignores EXIF orientation; the other reads must too, or they would differ.
    if f > 1:
        flags = _REDUCED[(color, f)] | cv2.IMREAD_IGNORE_ORIENTATION
    elif header.wide:  # the high byte of each sample (as UNCHANGED >> 8), alpha dropped, no 16-bit frame;
        # identical for PNG, PNM and grey TIFF; OpenCV's 8-bit read of a 16-bit colour TIFF rounds (<= 1 off)
        flags = (cv2.IMREAD_GRAYSCALE if header.channels == 1 else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    else:
        flags = cv2.IMREAD_UNCHANGED
    try:
        with _decode_slot():
            image = cv2.imdecode(buf, flags)
    except cv2.error as exc:  # OpenCV's own size guard, or a decoder that gave up
        if "CV_IO_MAX_IMAGE" in str(exc):
            raise ImageTooLarge(f"{what}: above OpenCV's image size limit") from None
        image = None
    if image is None:
        raise ImageError(f"{what}: not a readable image (corrupt, truncated or unsupported {fmt} variant)")
    if image.shape[1] != math.ceil(width / f) or image.shape[0] != math.ceil(height / f):
        raise ImageError(f"{what}: the decoded {fmt} image ({image.shape[1]}x{image.shape[0]}) does not match "
                         f"its header ({width}x{height})")
    if image.dtype != np.uint8:  # 16-bit PNG/TIFF: keep the high byte
        image = np.right_shift(image, 8).astype(np.uint8) if image.dtype == np.uint16 else image.astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return check_image(image, what)


class EncodedImages(Sequence[bytes]):
    """A traversal kept encoded (``(name, bytes)`` per image, route order), decoded per technique:
    :meth:`decoded` gives the list a technique with that ``need`` reads (:func:`decode_image`),
    cached per need, so an evaluation fits and scores each technique on exactly the arrays serving
    and training give it, and techniques with the same declaration share one decode."""

    def __init__(self, items: Sequence[tuple[str, bytes]]):
        self.items = list(items)
        self._decoded: dict[ImageInput | None, list[np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index):  # an int: the bytes; a slice: an EncodedImages
        if isinstance(index, slice):
            return EncodedImages(self.items[index])
        return self.items[index][1]

    def decoded(self, need: ImageInput | None = None) -> list[np.ndarray]:
        if need not in self._decoded:
            self._decoded[need] = [decode_image(data, what=name, need=need) for name, data in self.items]
        return self._decoded[need]


def images_for(images: Sequence, need: ImageInput | None) -> Sequence[np.ndarray]:
    """What a technique with ``need`` reads of a traversal: an :class:`EncodedImages` decoded for it,
    or already decoded arrays as they are."""
    return images.decoded(need) if isinstance(images, EncodedImages) else images


def read_image(path: str, need: ImageInput | None = None) -> np.ndarray:
    """Read and decode an image file (see :func:`decode_image` for ``need``); errors name the file."""
    try:
        with open(path, "rb") as fh:
            data = fh.read()
    except OSError as exc:
        raise ImageError(f"{path}: cannot read ({exc.strerror})") from exc
    return decode_image(data, what=str(path), need=need)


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
