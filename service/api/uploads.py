"""Upload limits and validation: every check runs before a byte is stored or an archive extracted.

An upload is a zip archive or a list of image files (multipart). :func:`collect_images` turns
either into ``(filename, bytes)`` pairs in route order (sorted by name) after checking, in order:

0. the API key (:class:`AuthBeforeBody`, an ASGI middleware): checked from the headers before a
   byte of the body is received, so a caller without a valid key (or, for a request that changes
   something, without operator scope) is refused having sent nothing the server reads;
1. the request body size (:class:`BodySizeLimit`, an ASGI middleware: ``Content-Length`` first,
   then the bytes actually received, so a chunked body cannot slip past);
2. the number of images;
3. for a zip: each entry's name (no absolute path, no drive letter, no ``..``, no backslash, no
   NUL), its type (regular files only: no symlinks or other special entries), its compression
   ratio, the declared total uncompressed size; then each entry is read in bounded chunks, so an
   archive that lies about its sizes is stopped at the limit, not after inflating it;
4. every image: recognised by its content (an accepted format whatever its name), its header read
   and checked against the pixel limit and the decode budget before a pixel is allocated (a
   16383x16383 WebP renamed .png is a 413 having decoded nothing, a 16x16 TIFF with a 16000x16000
   tile a 400, a JPEG of 1000 scans a 413: :func:`service.vpr.images.check_header`), then decoded --
   in a decoder process under its CPU deadline and the caller's per-key bound when its header
   declares more work than a few ms (:mod:`service.decoding`); names without an image extension refused;
5. an empty upload, and duplicate names (the order would be ambiguous).

Each rejection is an :class:`UploadRejected` carrying the HTTP status (400 for malformed, 413 for
too large) and a message naming the file and the limit.
"""
from __future__ import annotations

import io
import json
import stat
import zipfile
import zlib
from collections.abc import Callable, Hashable, Sequence
from pathlib import Path, PurePosixPath

from fastapi import HTTPException, UploadFile
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .. import errors
from ..auth import Principal, verify_off_loop
from ..db.models import Scope as KeyScope
from ..decoding import DecoderBusy, DecoderPool
from ..errors import RequestRejected
from ..vpr.datasets import SUPPORTED_EXTENSIONS
from ..vpr.images import ImageError, ImageTooLarge, decode_image

_READ_CHUNK = 1 << 16


class UploadLimits(BaseSettings):
    """Upload limits, from ``VPRLOC_UPLOAD_<NAME>`` environment variables."""

    model_config = SettingsConfigDict(env_prefix="VPRLOC_UPLOAD_", extra="ignore")

    max_body_bytes: int = Field(512 << 20, ge=1024, description="largest request body")
    max_images: int = Field(20_000, ge=2, description="images per upload")
    max_uncompressed_bytes: int = Field(1 << 30, ge=1024, description="total size of the images once extracted")
    max_compression_ratio: float = Field(100.0, gt=1, description="uncompressed / compressed size of a zip entry")
    max_image_pixels: int = Field(4096 * 4096, ge=64, description="width x height of one image")
    max_name_length: int = Field(255, ge=8, description="characters of a file or zip entry name")


class UploadRejected(RequestRejected):
    """An upload refused before anything was stored; ``status`` is the HTTP status to answer."""


async def read_parts(parts: Sequence[UploadFile] | None) -> list[tuple[str, bytes]]:
    """``(filename, bytes)`` of the uploaded file parts (the body size is already bounded)."""
    out = []
    for part in parts or []:
        out.append((part.filename or "", await part.read()))
    return out


def check_name(name: str, limits: UploadLimits, what: str = "entry") -> str:
    """Refuse unsafe or odd names; return the name with ``/`` separators."""
    if not name or len(name) > limits.max_name_length:
        raise UploadRejected(
            400, f"{what} name {name[:60]!r} is empty or longer than {limits.max_name_length} characters")
    if "\x00" in name or "\\" in name:
        raise UploadRejected(400, f"{what} {name[:60]!r}: NUL or backslash in the name")
    if name.startswith("/") or (len(name) > 1 and name[1] == ":"):
        raise UploadRejected(400, f"{what} {name[:60]!r}: absolute paths are not allowed")
    if ".." in PurePosixPath(name).parts:
        raise UploadRejected(400, f"{what} {name[:60]!r}: '..' (path traversal) is not allowed")
    return name


def _is_junk(name: str) -> bool:
    """Entries archivers add on their own (macOS resource forks, hidden files) are skipped."""
    parts = PurePosixPath(name).parts
    return parts[0] == "__MACOSX" or any(part.startswith(".") for part in parts)


def read_zip(data: bytes, limits: UploadLimits) -> list[tuple[str, bytes]]:
    """The image entries of a zip archive as ``(name, bytes)``, every limit checked first."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError) as err:
        raise UploadRejected(400, f"not a readable zip archive ({err})") from err
    with archive:
        entries = []
        for info in archive.infolist():
            check_name(info.filename, limits, "zip entry")
            mode = info.external_attr >> 16
            kind = stat.S_IFMT(mode)
            if kind == stat.S_IFLNK:
                raise UploadRejected(400, f"zip entry {info.filename!r} is a symbolic link: links are not allowed")
            if info.is_dir():
                continue
            if kind not in (0, stat.S_IFREG):
                raise UploadRejected(400, f"zip entry {info.filename!r} is not a regular file (mode {oct(mode)})")
            if _is_junk(info.filename):
                continue
            if info.flag_bits & 0x1:
                raise UploadRejected(400, f"zip entry {info.filename!r} is encrypted")
            if info.file_size > limits.max_compression_ratio * max(info.compress_size, 1):
                raise UploadRejected(
                    413, f"zip entry {info.filename!r} expands {info.file_size} bytes from {info.compress_size}: "
                         f"compression ratio above the limit of {limits.max_compression_ratio:g} (zip bomb?)")
            entries.append(info)
        if len(entries) > limits.max_images:
            raise UploadRejected(413, f"{len(entries)} files in the archive; the limit is {limits.max_images} images")
        declared = sum(info.file_size for info in entries)
        if declared > limits.max_uncompressed_bytes:
            raise UploadRejected(413, f"the archive expands to {declared} bytes; the limit is "
                                      f"{limits.max_uncompressed_bytes} bytes uncompressed")
        files, total = [], 0
        for info in entries:
            chunks, size = [], 0
            try:
                with archive.open(info) as stream:  # zipfile stops at the declared size, then checks the CRC
                    while chunk := stream.read(_READ_CHUNK):
                        size += len(chunk)
                        total += len(chunk)
                        if size > info.file_size or total > limits.max_uncompressed_bytes:
                            raise UploadRejected(413, f"zip entry {info.filename!r} inflates beyond its declared "
                                                      "size or the uncompressed limit (zip bomb?)")
                        chunks.append(chunk)
            except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as err:
                raise UploadRejected(400, f"zip entry {info.filename!r} is corrupt or unsupported ({err})") from err
            files.append((info.filename, b"".join(chunks)))
    return files


def collect_images(
    files: Sequence[tuple[str, bytes]], archive: bytes | None, limits: UploadLimits, what: str = "upload",
    decoders: DecoderPool | None = None, key: Hashable = None,
) -> list[tuple[str, bytes]]:
    """Validated ``(filename, bytes)`` images in route (filename) order from files and/or a zip; an
    image whose header declares more work than ``decoders.inline_work`` is decoded in one of the
    decoder processes, under its CPU deadline and the per-key bound of ``key`` (the caller's key id)."""
    if len(files) > limits.max_images:
        raise UploadRejected(413, f"{len(files)} files uploaded; the limit is {limits.max_images} images")
    items = [(check_name(name, limits, "file"), data) for name, data in files]
    if archive is not None:
        items += read_zip(archive, limits)
    if not items:
        raise UploadRejected(400, f"empty {what}: no images (send 'files' parts or a zip 'archive')")
    if len(items) > limits.max_images:
        raise UploadRejected(413, f"{len(items)} images; the limit is {limits.max_images}")
    total = sum(len(data) for _, data in items)
    if total > limits.max_uncompressed_bytes:
        raise UploadRejected(413, f"{total} bytes of images; the limit is {limits.max_uncompressed_bytes}")
    names = [name for name, _ in items]
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise UploadRejected(400, f"file name {duplicate!r} appears twice: the route order would be ambiguous")
    items.sort(key=lambda item: item[0])
    for name, data in items:
        if PurePosixPath(name).suffix.lower() not in SUPPORTED_EXTENSIONS:
            raise UploadRejected(400, f"{name!r} is not an image file (accepted: {', '.join(SUPPORTED_EXTENSIONS)})")
        check_image(data, repr(name), limits, decoders, key)
    return items


def check_image(data: bytes, what: str, limits: UploadLimits, decoders: DecoderPool | None = None,
                key: Hashable = None) -> None:
    """One uploaded image decoded as a check (in a decoder process when its header declares heavy work);
    :class:`UploadRejected` 413 / 503 / 400 otherwise."""
    try:  # by content, whatever the name says: the header's size is checked before any pixel exists
        if decoders is not None and decoders.heavy(data):
            decoders.decode_for(data, {0: None}, what, limits.max_image_pixels, key)
        else:
            decode_image(data, what=what, max_pixels=limits.max_image_pixels)
    except ImageTooLarge as err:
        raise UploadRejected(413, str(err)) from err
    except DecoderBusy as err:
        raise UploadRejected(503, str(err)) from err
    except ImageError as err:
        raise UploadRejected(400, str(err)) from err


class BodySizeLimit:
    """ASGI middleware: 413 for a request body above ``max_bytes`` (declared or actually sent)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                too_big = int(declared) > self.max_bytes
            except ValueError:
                await _json_error(send, 400, "invalid Content-Length header")
                return
            if too_big:
                await _json_error(send, 413, f"request body of {int(declared)} bytes; the limit is {self.max_bytes}")
                return
        received = 0
        started = False

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise _BodyTooLarge(f"request body above the limit of {self.max_bytes} bytes")
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except _BodyTooLarge as exc:  # raised where no exception handler sits (e.g. another middleware)
            if not started:
                await _json_error(send, 413, str(exc.detail))


class _BodyTooLarge(HTTPException):
    """Raised from ``receive``: an HTTPException, so FastAPI's body parsing passes it on as a 413.
    The answer closes the connection, so the server stops reading the rest of the body."""

    def __init__(self, message: str) -> None:
        super().__init__(413, message, headers={"connection": "close"})


async def _json_error(send: Send, status: int, message: str, headers: Sequence[tuple[bytes, bytes]] = (),
                      error_id: str | None = None) -> None:
    """Answer before the body was read, and close the connection: the server (uvicorn) then reads no
    more of a body the client may still be sending, instead of draining it."""
    body = json.dumps({"detail": message} if error_id is None else {"detail": message, "error_id": error_id}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close"), *headers]})
    await send({"type": "http.response.body", "body": body})


#: Paths that need an API key: the API, the metrics and the API's description (its OpenAPI document
#: and the docs pages), as the README says; the dashboard's pages check their own sign-in.
KEYED_PREFIXES = ("/api/v1/", "/metrics", "/openapi.json", "/docs", "/redoc")
#: Routes that need no API key (load balancers probe them). Everything else under the prefixes of
#: :class:`AuthBeforeBody` needs one.
OPEN_PATHS = frozenset({"/api/v1/health/live", "/api/v1/health/ready"})
#: Methods that change nothing; every other method needs a key of at least :data:`WRITE_SCOPE`.
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
#: Least scope of a request that changes something (every such route needs operator or more).
WRITE_SCOPE = KeyScope.OPERATOR
#: Body limit of a request no key vouches for (the dashboard's sign-in form, the open probes).
OPEN_BODY_BYTES = 64 * 1024
#: Where :class:`AuthBeforeBody` leaves the verified caller (``request.state.vprloc_principal``).
PRINCIPAL_STATE = "vprloc_principal"


class AuthBeforeBody:
    """ASGI middleware: the caller's API key is verified from the headers before the body is received.

    For the API (:data:`KEYED_PREFIXES`: ``/api/v1/``, ``/metrics``, ``/openapi.json``, ``/docs``, but
    the :data:`OPEN_PATHS`): no or a malformed
    ``authorization: Bearer`` header, or a key that is unknown or revoked, is 401; a request that
    changes something (not GET/HEAD/OPTIONS) with a key below :data:`WRITE_SCOPE` is 403. Either is
    answered without reading the body and closes the connection. The dashboard's cookie sign-in
    reaches the API as that header (:class:`service.web.auth.CookieBearer` sits in front of this)
    and is checked the same way. The verified :class:`~service.auth.Principal` goes to the route in
    ``scope["state"]`` (:func:`service.api.deps.current_principal` takes it from there), so a key is
    checked once per request. Any other request no key vouches for (the open probes, the dashboard's
    pages and sign-in form) may send at most :data:`OPEN_BODY_BYTES`.

    With auth off (``--no-auth``) every request passes.
    """

    def __init__(self, app: ASGIApp, verify: Callable[[str], Principal | None], enabled: bool = True,
                 prefixes: tuple[str, ...] = KEYED_PREFIXES, open_body_bytes: int = OPEN_BODY_BYTES,
                 timeout_s: float = 3.0) -> None:
        self.app = app
        self.verify = verify
        self.timeout_s = float(timeout_s)
        self.enabled = enabled
        self.prefixes = prefixes
        self.open_app = BodySizeLimit(app, open_body_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.enabled:
            await self.app(scope, receive, send)
            return
        path = scope["path"]
        if path in OPEN_PATHS or not path.startswith(self.prefixes):
            await self.open_app(scope, receive, send)
            return
        challenge = [(b"www-authenticate", b"Bearer")]
        header = next((v for k, v in scope.get("headers") or [] if k == b"authorization"), None)
        scheme, _, token = (header or b"").decode("latin-1").partition(" ")
        if header is None or scheme.lower() != "bearer" or not token.strip():
            await _json_error(send, 401, "missing 'authorization: Bearer <key>' header", challenge)
            return
        try:  # off the event loop and bounded: a hung database answers 503, never freezes the loop
            principal = await verify_off_loop(self.verify, token.strip(), self.timeout_s)
        except Exception as exc:  # noqa: BLE001 - e.g. the database is down: the table's answer
            answer = errors.answer(exc, f"{scope.get('method')} {path} (checking the key)")
            extra = [(errors.ERROR_ID_KEY.encode(), answer.error_id.encode())] if answer.error_id else []
            await _json_error(send, answer.http, answer.message, extra, answer.error_id)
            return
        if principal is None:
            await _json_error(send, 401, "invalid or revoked API key", challenge)
            return
        if scope.get("method", "GET") not in SAFE_METHODS and not principal.allows(WRITE_SCOPE):
            await _json_error(send, 403, f"a request that changes something needs a key of scope "
                                         f"'{WRITE_SCOPE.value}' or higher; key {principal.prefix} has "
                                         f"'{KeyScope(principal.scope).value}'")
            return
        scope = dict(scope)
        scope["state"] = {**(scope.get("state") or {}), PRINCIPAL_STATE: principal}
        await self.app(scope, receive, send)


def save_recording(parts: Sequence[tuple[str, bytes]], folder: Path, limits: UploadLimits) -> Path:
    """Write an uploaded recording into ``folder`` (created) and return the path to read: one part is
    the recording file itself (a ``.bag``, ``.mcap`` or ``.db3``), several are the files of a ROS 2 bag
    folder (``metadata.yaml`` among them), named ``file`` or ``bag/file`` (one folder name for all: the
    bag's name). Names are checked as any upload's."""
    if not parts:
        raise UploadRejected(400, "empty recording upload: send the recording as a 'recording' part")
    if len(parts) > 64:
        raise UploadRejected(413, f"{len(parts)} recording parts; a ROS 2 bag folder has at most 64 files here")
    names = [PurePosixPath(check_name(name, limits, "recording file")).parts for name, _ in parts]
    bags = {n[0] for n in names if len(n) == 2}
    if any(len(n) > 2 for n in names) or (len(parts) == 1 and len(names[0]) != 1) or len(bags) > 1 \
            or (bags and any(len(n) != 2 for n in names)):
        raise UploadRejected(400, "recording file names: one file, or a ROS 2 bag folder's files as 'file' or "
                                  "'bag/file' (one folder, no sub-folders)")
    files = [n[-1] for n in names]
    if len(set(files)) != len(files):
        raise UploadRejected(400, "a recording file name appears twice")
    if len(parts) > 1 and "metadata.yaml" not in files:
        raise UploadRejected(400, "several recording parts are a ROS 2 bag folder's files: metadata.yaml is missing")
    folder.mkdir(parents=True)
    if len(parts) == 1:
        (folder / files[0]).write_bytes(parts[0][1])
        return folder / files[0]
    bag = folder / (bags.pop() if bags else "bag")
    bag.mkdir()
    for name, (_, data) in zip(files, parts):
        (bag / name).write_bytes(data)
    return bag


def read_uploaded_recording(path: Path, image_topic: str, pose_topic: str | None, every: str | None,
                            limits: UploadLimits, max_frame_bytes: int, decoders: DecoderPool | None = None,
                            key: Hashable = None):
    """A saved upload read as a traversal (:func:`service.recordings.read_recording`), with the image
    uploads' limits: every message's image through the pixel limit (413 above it, as an image's), at
    most ``max_images`` frames kept and ``max_uncompressed_bytes`` of them, and each kept frame decoded
    as an uploaded image is (:func:`check_image`: heavy ones in the decoder processes, per key)."""
    from ..recordings import Limits, read_recording

    traversal = read_recording(path, image_topic, pose_topic, every,
                               Limits(max_pixels=limits.max_image_pixels, max_bytes=max_frame_bytes))
    if len(traversal) > limits.max_images:
        raise UploadRejected(413, f"{len(traversal)} frames kept from {traversal.source}; the limit is "
                                  f"{limits.max_images} images (subsample with every, e.g. 0.5s or 2m)")
    total = sum(len(f.data) for f in traversal.frames)
    if total > limits.max_uncompressed_bytes:
        raise UploadRejected(413, f"{total} bytes of images in the frames kept; the limit is "
                                  f"{limits.max_uncompressed_bytes}")
    for frame in traversal.frames:
        check_image(frame.data, f"{traversal.source}: {image_topic} message {frame.index}", limits, decoders, key)
    return traversal
