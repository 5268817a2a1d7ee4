"""Checks of what an operator uploads as a map: its name, the (filename, bytes) items, the place
names, and the stored file's extension by content. Nothing is stored until every check passes."""
from __future__ import annotations

import re
from collections.abc import Sequence

from ..vpr.images import sniff_format
from .errors import InvalidUpload, StoreError

MAP_NAME_PATTERN = re.compile(r"^[a-z0-9][a-z0-9_.-]{0,63}$")
"""Valid map names: lower-case letters, digits, ``_ . -``; 1 to 64 characters, not starting with a
punctuation mark (so a name is never ``.``, ``..`` or a hidden file)."""

MIN_PLACES = 2
MAX_PLACE_NAME = 256
MAX_DESCRIPTION = 2000

# Stored files are named by their content (service.vpr.images.sniff_format), never by the upload's name.
_EXTENSIONS = {"JPEG": ".jpg", "PNG": ".png", "WEBP": ".webp", "TIFF": ".tif", "BMP": ".bmp"}


def check_map_name(name: object, error: type[StoreError]) -> None:
    if not isinstance(name, str) or not MAP_NAME_PATTERN.match(name):
        shown = repr(name[:64] + "..." if isinstance(name, str) and len(name) > 64 else name)
        raise error(
            f"invalid map name {shown}: use 1 to 64 lower-case letters, digits, '_', '.' or '-', "
            "starting with a letter or digit"
        )


def check_upload_item(i: int, item: object) -> tuple[str, bytes]:
    if not isinstance(item, (tuple, list)) or len(item) != 2:
        raise InvalidUpload(f"image {i}: expected a (filename, bytes) pair")
    filename, data = item
    if not isinstance(filename, str) or not filename:
        raise InvalidUpload(f"image {i}: the file name must be a non-empty string")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidUpload(f"image {i} ({filename!r}): expected bytes, got {type(data).__name__}")
    return filename, bytes(data)


def check_place_names(names: Sequence[str], n: int) -> list[str]:
    if isinstance(names, str):
        raise InvalidUpload("place_names must be a list of names, not a string")
    names = list(names)
    if len(names) != n:
        raise InvalidUpload(f"{len(names)} place names for {n} images: give exactly one name per image")
    for i, name in enumerate(names):
        if not isinstance(name, str) or not name.strip():
            raise InvalidUpload(f"place name {i}: must be a non-empty string, got {name!r}")
        if len(name) > MAX_PLACE_NAME or any(ord(c) < 32 for c in name):
            raise InvalidUpload(f"place name {i}: at most {MAX_PLACE_NAME} printable characters, got {name[:40]!r}...")
    seen: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in seen:
            raise InvalidUpload(f"place names must be unique: {name!r} names places {seen[name]} and {i}")
        seen[name] = i
    return names


def extension(filename: str, data: bytes) -> str:
    """The stored file's extension, from its content (every stored file was decoded first)."""
    fmt = sniff_format(data)
    if fmt == "PNM":
        return ".pgm" if data[1:2] in (b"1", b"2", b"4", b"5") else ".ppm"
    return _EXTENSIONS.get(fmt or "", ".img")
