"""A recorded image message (``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``) as the bytes of an
image file the service accepts, checked against the same limits as every other image.

- ``CompressedImage``: its ``data`` is an image file (JPEG, PNG, ... recognised by content, never by
  the ``format`` string); its header is read (:func:`service.vpr.images.declared_size`) and its declared
  size checked (:func:`service.vpr.images.check_pixels`) before anything is decoded, and the bytes are
  kept as recorded.
- ``Image``: the declared width x height is checked first (the same :func:`check_pixels`), then the
  layout (``step`` and ``data`` length against the encoding); only then are the pixels read, converted
  to 8-bit grayscale or BGR (16-bit encodings keep the high byte, as the decoder does for 16-bit PNG,
  so one image gives the same array whichever way it arrives), checked
  (:func:`service.vpr.images.check_image`) and written as PNG (lossless).

:func:`check_message` does the checks that need no pixel (run on every message of a topic);
:func:`image_bytes` the conversion (run on the messages that are kept).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ..vpr.images import (
    MAX_PIXELS,
    ImageError,
    ImageTooLarge,
    check_image,
    check_pixels,
    declared_size,
    sniff_format,
)
from .errors import BadImageMessage, ImageMessageTooLarge, UnsupportedEncoding

RAW_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES: tuple[str, ...] = (RAW_TYPE, COMPRESSED_TYPE)


@dataclass(frozen=True)
class Limits:
    """What one recorded image may be: ``max_pixels`` declared width x height (the service's
    ``max_frame_pixels``), ``max_bytes`` bytes of a compressed image (``max_frame_bytes``)."""

    max_pixels: int = MAX_PIXELS
    max_bytes: int = 8 << 20

    @property
    def max_message_bytes(self) -> int:
        """The largest serialized image message read: a raw image of ``max_pixels`` pixels at 4 channels
        of 16 bits, or a compressed one of ``max_bytes``, plus room for the header."""
        return max(self.max_bytes, 8 * self.max_pixels) + (64 << 10)


@dataclass(frozen=True)
class _Encoding:
    channels: int  # samples per pixel as stored
    depth: int  # bytes per sample
    convert: int | None = None  # cv2 conversion to grayscale/BGR (None: already grayscale or BGR)


_E = _Encoding
#: The raw encodings read (ROS's ``sensor_msgs/image_encodings``); anything else is UnsupportedEncoding.
ENCODINGS: dict[str, _Encoding] = {
    "mono8": _E(1, 1), "8UC1": _E(1, 1), "mono16": _E(1, 2), "16UC1": _E(1, 2),
    "bgr8": _E(3, 1), "8UC3": _E(3, 1), "rgb8": _E(3, 1, cv2.COLOR_RGB2BGR),
    "bgra8": _E(4, 1, cv2.COLOR_BGRA2BGR), "8UC4": _E(4, 1, cv2.COLOR_BGRA2BGR), "rgba8": _E(4, 1, cv2.COLOR_RGBA2BGR),
    "bgr16": _E(3, 2), "16UC3": _E(3, 2), "rgb16": _E(3, 2, cv2.COLOR_RGB2BGR),
    "bgra16": _E(4, 2, cv2.COLOR_BGRA2BGR), "rgba16": _E(4, 2, cv2.COLOR_RGBA2BGR),
    # OpenCV names a Bayer pattern by its second row's first two pixels (as cv_bridge maps them)
    "bayer_rggb8": _E(1, 1, cv2.COLOR_BayerBG2BGR), "bayer_bggr8": _E(1, 1, cv2.COLOR_BayerRG2BGR),
    "bayer_gbrg8": _E(1, 1, cv2.COLOR_BayerGR2BGR), "bayer_grbg8": _E(1, 1, cv2.COLOR_BayerGB2BGR),
    "yuv422": _E(2, 1, cv2.COLOR_YUV2BGR_UYVY), "uyvy": _E(2, 1, cv2.COLOR_YUV2BGR_UYVY),
    "yuv422_yuy2": _E(2, 1, cv2.COLOR_YUV2BGR_YUY2), "yuyv": _E(2, 1, cv2.COLOR_YUV2BGR_YUY2),
}


def check_message(msg: Any, msgtype: str, what: str, limits: Limits) -> tuple[int, int]:
    """(width, height) the message declares, after every check that reads no pixel."""
    if msgtype == COMPRESSED_TYPE:
        data = bytes(msg.data)
        if "compresseddepth" in str(msg.format).lower().replace(" ", ""):
            raise UnsupportedEncoding(f"{what}: compressedDepth images (format {str(msg.format)[:60]!r}) are not read")
        if not data:
            raise BadImageMessage(f"{what}: no image data")
        if len(data) > limits.max_bytes:
            raise ImageMessageTooLarge(f"{what}: {len(data)} bytes of image (limit {limits.max_bytes})")
        if sniff_format(data) is None:
            raise UnsupportedEncoding(f"{what}: compressed data (format {str(msg.format)[:60]!r}) is not one of the "
                                      "accepted image formats (JPEG, PNG, WebP, TIFF, BMP, PNM)")
        try:
            _, width, height = declared_size(data, what)
            check_pixels(width, height, what, limits.max_pixels)
        except ImageError as err:
            raise (ImageMessageTooLarge if isinstance(err, ImageTooLarge) else BadImageMessage)(str(err)) from None
        return width, height
    encoding = str(msg.encoding)
    spec = ENCODINGS.get(encoding)
    if spec is None:
        raise UnsupportedEncoding(f"{what}: encoding {encoding[:40]!r} is not read (supported: "
                                  f"{', '.join(ENCODINGS)})")
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    try:
        check_pixels(width, height, what, limits.max_pixels)
    except ImageError as err:
        raise (ImageMessageTooLarge if isinstance(err, ImageTooLarge) else BadImageMessage)(str(err)) from None
    row = width * spec.channels * spec.depth
    if step < row:
        raise BadImageMessage(f"{what}: step {step} is shorter than a {width}-pixel {encoding} row ({row} bytes)")
    if len(msg.data) != step * height:
        raise BadImageMessage(f"{what}: {len(msg.data)} bytes of data, its step x height is {step * height}")
    return width, height


def image_array(msg: Any, msgtype: str, what: str, limits: Limits) -> np.ndarray:
    """A raw ``Image`` message's pixels as an 8-bit grayscale or BGR array (checked first)."""
    check_message(msg, msgtype, what, limits)
    spec = ENCODINGS[str(msg.encoding)]
    width, height, step = int(msg.width), int(msg.height), int(msg.step)
    row = width * spec.channels * spec.depth
    rows: np.ndarray = np.asarray(msg.data, dtype=np.uint8).reshape(height, step)[:, :row]
    if spec.depth == 2:
        order = ">" if int(msg.is_bigendian) else "<"
        rows = (np.ascontiguousarray(rows).view(f"{order}u2") >> 8).astype(np.uint8)
    pixels: np.ndarray = np.ascontiguousarray(rows).reshape(height, width, spec.channels) if spec.channels > 1 \
        else np.ascontiguousarray(rows).reshape(height, width)
    if spec.convert is not None:
        pixels = cv2.cvtColor(pixels, spec.convert)
    try:
        return check_image(pixels, what)
    except ImageError as err:
        raise BadImageMessage(str(err)) from None


def image_bytes(msg: Any, msgtype: str, what: str, limits: Limits) -> bytes:
    """The image file of a message: a compressed image's bytes as recorded, a raw image as PNG."""
    if msgtype == COMPRESSED_TYPE:
        check_message(msg, msgtype, what, limits)
        return bytes(msg.data)
    ok, buf = cv2.imencode(".png", image_array(msg, msgtype, what, limits))
    if not ok:  # pragma: no cover - OpenCV encodes any checked uint8 image
        raise BadImageMessage(f"{what}: cannot encode the image as PNG")
    return buf.tobytes()
