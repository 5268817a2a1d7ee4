"""The frame contract, at the bottom of the serving path: what a robot's frame is, how it is decoded
and checked, and the errors and deadline that travel with it.

A frame arrives either *encoded* (JPEG, PNG, WebP, TIFF, BMP or PNM bytes, recognised by content) or
*raw* (8-bit grayscale pixels with their width and height). :func:`decode_frame` turns it into the
``uint8`` image one technique reads (its ``input_spec()``: the coarsest libjpeg scale that covers its
working size, grayscale unless it needs colour; :func:`decode_frame_for` for several techniques at
once) or raises :class:`FrameRejected` with a machine-readable code (``EMPTY``, ``TOO_LARGE``,
``INVALID_SHAPE``, ``INVALID_IMAGE``); the stream answers that frame with an error and goes on. The
declared size is checked against the pixel limit before any pixel is allocated
(:func:`service.vpr.images.decode_for`).

A streamed frame carries a *deadline* (a ``time.perf_counter()`` instant, ``max_frame_age_ms`` after
it arrived): a technique that only gets to it later does not start on it (:func:`check_deadline`
raises :class:`FrameStale`), so under overload the frames that are answered stay fresh.

Everything above this module (technique pools, worker processes, sessions, the localizer, gRPC)
imports it; it imports only the algorithm library.
"""
from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..vpr.images import ImageError, ImageInput, ImageTooLarge, check_image, check_pixels, decode_for


class FrameRejected(Exception):
    """A frame that cannot be used; the stream goes on. ``code`` is machine-readable."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message

    def __reduce__(self):  # crosses the boundary of a technique worker process intact
        return (FrameRejected, (self.code, self.message))


class FrameStale(RuntimeError):
    """The frame waited past its deadline before a technique could start on it: not scored."""


def check_deadline(name: str, deadline: float | None) -> None:
    """Raise :class:`FrameStale` if ``deadline`` (a ``time.perf_counter()`` instant; on Linux the
    same monotonic clock in every process) has passed."""
    if deadline is not None:
        late = time.perf_counter() - deadline
        if late > 0:
            raise FrameStale(f"{name}: frame started {late * 1e3:.1f} ms past its deadline")


@dataclass
class FrameInput:
    """One frame as it arrived: encoded bytes or raw pixels, with its arrival time and deadline."""

    seq: int
    encoded: bytes | None = None
    raw: tuple[int, int, bytes] | None = None  # (width, height, data)
    received: float = 0.0  # time.perf_counter() when the frame arrived
    deadline: float | None = None  # time.perf_counter() after which no technique starts on it
    sent_at: float = 0.0  # the client's timestamp: with seq, names the frame when a client re-sends it


def decode_frame(frame: FrameInput, max_bytes: int, max_pixels: int, need: ImageInput | None = None) -> np.ndarray:
    """The frame as one technique reads it (``need``: its ``input_spec()``; None: full resolution,
    grayscale), or :class:`FrameRejected`. See :func:`decode_frame_for`."""
    return decode_frame_for(frame, max_bytes, max_pixels, {0: need})[0]


def decode_frame_for(frame: FrameInput, max_bytes: int, max_pixels: int,
                     needs: Mapping[str, ImageInput | None] | Mapping[int, ImageInput | None]) -> dict:
    """The frame as each of its techniques reads it (``needs``: name -> ``input_spec()``), or
    :class:`FrameRejected`.

    An encoded frame goes through :func:`service.vpr.images.decode_for`, the one decoder of
    serving, training and evaluation: accepted formats recognised by content, the declared size
    checked against ``max_pixels`` before a pixel is allocated (``TOO_LARGE``), one decode per
    libjpeg scale the techniques need (the coarsest that covers each one's working size). Grayscale
    unless a need asks for colour (None: grayscale, full resolution); a raw frame is grayscale as
    sent, for every technique.
    """
    if frame.raw is not None:
        width, height, data = frame.raw
        if width <= 0 or height <= 0:
            raise FrameRejected("INVALID_SHAPE", f"raw frame has shape {width}x{height}")
        try:
            check_pixels(width, height, f"raw frame {frame.seq}", max_pixels)
        except ImageTooLarge as exc:
            raise FrameRejected("TOO_LARGE", str(exc)) from None
        if len(data) != width * height:
            raise FrameRejected("INVALID_SHAPE",
                                f"raw frame {width}x{height} needs {width * height} bytes, got {len(data)}")
        image = np.frombuffer(data, dtype=np.uint8).reshape(height, width)
        try:
            image = check_image(image, f"frame {frame.seq}")
        except ImageError as exc:
            raise FrameRejected("INVALID_IMAGE", str(exc)) from None
        return dict.fromkeys(needs, image)
    data = frame.encoded or b""
    if not data:
        raise FrameRejected("EMPTY", f"frame {frame.seq} has no image data")
    if len(data) > max_bytes:
        raise FrameRejected("TOO_LARGE", f"frame {frame.seq} is {len(data)} bytes (limit {max_bytes})")
    try:
        return decode_for(data, {k: GRAY if n is None else n for k, n in needs.items()},
                          what=f"frame {frame.seq}", max_pixels=max_pixels)
    except ImageTooLarge as exc:
        raise FrameRejected("TOO_LARGE", str(exc)) from None
    except ImageError as exc:
        raise FrameRejected("INVALID_IMAGE", str(exc)) from None


#: A frame read by no declared technique: full resolution, grayscale.
GRAY = ImageInput(color=False, size=None, exact=True)
