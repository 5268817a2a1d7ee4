"""Decompression bombs against a real `vprloc serve`: every accepted format with a header that lies.

Each bomb is a real file made here: a tiny valid image of its format whose header is then patched to
declare a huge size (a flat lossless WebP patched that way is still a valid file that would decode to
the declared size: its pixels cost 0 bits each). Each is sent as a frame over gRPC (a per-frame
``TOO_LARGE`` answer, the stream goes on) and uploaded into a map over HTTP, also renamed to another
format's extension (a 413, whatever the name). The server's peak resident memory (``VmHWM`` of its
process) is read before and after three concurrent streams of bombs: it barely moves, because no
bomb reaches a decoder. Files the decoder does not accept (GIF, a header-only truncation) are
refused by content, and OpenCV's own ``OPENCV_IO_MAX_IMAGE_PIXELS`` guard is shown to apply to
``imdecode`` in a process that imported the library first.
"""
from __future__ import annotations

import io
import os
import struct
import subprocess
import sys
import threading
import zlib
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from PIL import Image, WebPImagePlugin

from service.client import LocalizationClient
from tests.security.support import MAP, Served, free_port, make_key, make_map, run_cli

pytestmark = pytest.mark.timeout(600)

FRAME_LIMIT = 4096 * 4096  # the server's default max_frame_pixels (and the upload limit)


# ----------------------------------------------------------------------------- the bombs

def _pillow(fmt: str, size=(16, 16), mode="L", **kw) -> bytes:
    buf = io.BytesIO()
    Image.new(mode, size, 128).save(buf, fmt, **kw)
    return buf.getvalue()


def webp_lossless(width: int, height: int) -> bytes:
    """A flat lossless WebP (VP8L) declaring width x height: 38 bytes."""
    data = bytearray(_pillow("WEBP", (64, 64), lossless=True, method=0))
    assert data[12:16] == b"VP8L" and data[20] == 0x2F
    bits = int.from_bytes(data[21:25], "little")
    bits = (bits & ~((1 << 28) - 1)) | (width - 1) | ((height - 1) << 14)
    data[21:25] = bits.to_bytes(4, "little")
    return bytes(data)


def webp_lossy(width: int, height: int) -> bytes:
    """A lossy WebP (VP8 key frame) declaring width x height (14-bit fields)."""
    data = bytearray(_pillow("WEBP", (64, 64), mode="RGB", quality=50))
    assert data[12:16] == b"VP8 " and data[23:26] == b"\x9d\x01\x2a"
    data[26:28] = width.to_bytes(2, "little")
    data[28:30] = height.to_bytes(2, "little")
    return bytes(data)


def webp_extended(width: int, height: int) -> bytes:
    """An extended WebP (VP8X, with alpha) whose canvas declares width x height (24-bit fields)."""
    data = bytearray(_pillow("WEBP", (64, 64), mode="RGBA", quality=50))
    assert data[12:16] == b"VP8X"
    data[24:27] = (width - 1).to_bytes(3, "little")
    data[27:30] = (height - 1).to_bytes(3, "little")
    return bytes(data)


def png(width: int, height: int) -> bytes:
    """A valid PNG header (IHDR with its checksum) declaring width x height, a few bytes of IDAT."""
    data = bytearray(cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes())
    data[16:24] = width.to_bytes(4, "big") + height.to_bytes(4, "big")
    data[29:33] = zlib.crc32(bytes(data[12:29])).to_bytes(4, "big")
    return bytes(data)


def tiff(width: int, height: int) -> bytes:
    """A TIFF whose first IFD's ImageWidth/ImageLength declare width x height."""
    data = bytearray(_pillow("TIFF", (16, 16)))
    order = "<" if data[:2] == b"II" else ">"
    ifd = struct.unpack(order + "I", data[4:8])[0]
    count = struct.unpack(order + "H", data[ifd:ifd + 2])[0]
    found = set()
    for i in range(count):
        entry = ifd + 2 + 12 * i
        tag, kind = struct.unpack(order + "HH", data[entry:entry + 4])
        if tag in (256, 257):
            value = width if tag == 256 else height
            data[entry + 8:entry + 12] = (struct.pack(order + "HH", value, 0) if kind == 3
                                          else struct.pack(order + "I", value))
            found.add(tag)
    assert found == {256, 257}
    return bytes(data)


def _sof(data: bytearray) -> int:
    """Offset of the first SOF marker of a JPEG."""
    i = 2
    while True:
        while data[i] == 0xFF and data[i + 1] == 0xFF:  # fill bytes
            i += 1
        marker = data[i + 1]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return i
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")


def jpeg(width: int, height: int, progressive: bool = False, fill: int = 0, sof: int | None = None) -> bytes:
    """A JPEG whose SOF declares width x height; ``fill`` 0xFF fill bytes after SOI (legal, B.1.1.2),
    ``sof`` another SOF marker (e.g. 0xC1, extended sequential)."""
    data = bytearray(_pillow("JPEG", (16, 16), progressive=progressive))
    if fill:
        data[2:2] = b"\xff" * fill
    i = _sof(data)
    if sof is not None:
        data[i + 1] = sof
    data[i + 5:i + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def bmp(width: int, height: int) -> bytes:
    data = bytearray(_pillow("BMP", (16, 16)))
    data[18:26] = struct.pack("<ii", width, height)
    return bytes(data)


def pnm(width: int, height: int) -> bytes:
    return f"P5\n{width} {height}\n255\n".encode() + b"\x80" * 64


BOMBS = {
    "webp-lossless-16383": webp_lossless(16383, 16383),
    "webp-lossy-16383": webp_lossy(16383, 16383),
    "webp-vp8x-32000": webp_extended(32000, 32000),
    "webp-36mpx": webp_lossless(6000, 6000),  # above the 16.7 Mpx frame and upload limits
    "png-30000": png(30000, 30000),
    "tiff-32000": tiff(32000, 32000),
    "jpeg-baseline-60000": jpeg(60000, 60000),
    "jpeg-progressive-60000": jpeg(60000, 60000, progressive=True),
    "jpeg-fill-bytes-60000": jpeg(60000, 60000, fill=3),
    "jpeg-sof1-60000": jpeg(60000, 60000, sof=0xC1),
    "bmp-30000": bmp(30000, 30000),
    "pnm-30000": pnm(30000, 30000),
}
# Files of formats the decoder does not accept, or whose header cannot be read: refused by content.
REFUSED = {
    "gif": _pillow("GIF", (16, 16)),  # OpenCV 4.14 would decode it: not in the accepted set
    "jpeg-cut-before-sof": jpeg(64, 64)[:20],
    "webp-unknown-chunk": b"RIFF\x20\x00\x00\x00WEBPXXXX" + b"\0" * 24,
}
EXTENSIONS = {"webp": ".webp", "png": ".png", "tiff": ".tif", "jpeg": ".jpg", "bmp": ".bmp", "pnm": ".pgm"}


def test_every_bomb_declares_what_it_claims():
    """The bombs are what they claim: tiny files whose header declares more than the frame limit."""
    from service.vpr.images import declared_size

    for name, data in BOMBS.items():
        fmt, w, h = declared_size(data, name)
        assert w * h > FRAME_LIMIT, (name, w, h)
        assert len(data) < 2048, (name, len(data))
        if fmt == "WEBP" and hasattr(WebPImagePlugin, "_get_size"):  # Pillow >= 11.2's own chunk reader
            assert WebPImagePlugin._get_size(data) == (w, h), name


# ----------------------------------------------------------------------------- the server

@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("bombs")
    queries = make_map(data_dir, places=20)
    robot, operator = make_key(data_dir, "robot"), make_key(data_dir, "operator")
    grpc_port, http_port = free_port(), free_port()
    # no frame age limit: on a loaded machine a frame may wait, and every answer here must be TOO_LARGE
    served = Served("--data-dir", data_dir, "--grpc-port", grpc_port, "--http-port", http_port,
                    "--max-frame-age-ms", "0")
    try:
        served.wait_ready()
        good = cv2.imencode(".jpg", queries[3])[1].tobytes()
        yield {"served": served, "grpc": f"127.0.0.1:{grpc_port}", "http": f"http://127.0.0.1:{http_port}",
               "robot": robot, "operator": operator, "good": good, "data_dir": data_dir}
    finally:
        served.stop()


def vm_hwm_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM line")


def assert_still_answers(server, robot_id: str = "still-there") -> None:
    with LocalizationClient(server["grpc"], server["robot"]) as client:
        with client.session(robot_id, MAP, method="single", techniques=["sad"]) as session:
            answer = session.localize(server["good"])
    assert "error" not in answer and answer["place_index"] >= 0, answer


@pytest.mark.parametrize("name", sorted(BOMBS))
def test_a_bomb_frame_gets_too_large_and_the_stream_goes_on(server, name):
    with LocalizationClient(server["grpc"], server["robot"]) as client:
        with client.session(f"bomb-{name}", MAP, method="single", techniques=["sad", "hog"]) as session:
            answer = session.localize(BOMBS[name])
            assert answer["error"] == "TOO_LARGE", answer
            assert "exceeds the limit" in answer["message"], answer
            after = session.localize(server["good"])
            assert "error" not in after and after["place_index"] >= 0, after


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_an_unaccepted_or_unreadable_frame_gets_invalid_image(server, name):
    with LocalizationClient(server["grpc"], server["robot"]) as client:
        with client.session(f"refused-{name}", MAP, method="single", techniques=["sad"]) as session:
            answer = session.localize(REFUSED[name])
            assert answer["error"] == "INVALID_IMAGE", answer
            assert "error" not in session.localize(server["good"])


def _upload(server, files: list[tuple[str, bytes]], map_name: str = "bombed") -> httpx.Response:
    parts = [("files", (name, data, "application/octet-stream")) for name, data in files]
    with httpx.Client(base_url=server["http"], headers={"authorization": f"Bearer {server['operator']}"},
                      timeout=120) as http:
        return http.post(f"/api/v1/maps/{map_name}/versions", files=parts)


def _good_refs(server, n: int = 3) -> list[tuple[str, bytes]]:
    return [(f"ok{i}.jpg", server["good"]) for i in range(n)]


@pytest.mark.parametrize("name", sorted(BOMBS))
def test_a_bomb_upload_is_413_under_its_own_extension(server, name):
    ext = EXTENSIONS[name.split("-")[0]]
    response = _upload(server, [*_good_refs(server), (f"zz{ext}", BOMBS[name])])
    assert response.status_code == 413, response.text
    assert "exceeds the limit" in response.json()["detail"]
    assert_still_answers(server)


@pytest.mark.parametrize(("name", "disguise"), [
    ("webp-lossless-16383", ".png"), ("webp-lossless-16383", ".tif"), ("tiff-32000", ".png"),
    ("png-30000", ".tif"), ("jpeg-fill-bytes-60000", ".png"), ("webp-36mpx", ".jpg"),
])
def test_a_renamed_bomb_upload_is_413_by_its_content(server, name, disguise):
    response = _upload(server, [*_good_refs(server), (f"zz{disguise}", BOMBS[name])])
    assert response.status_code == 413, response.text
    detail = response.json()["detail"]
    assert f"zz{disguise}" in detail and "exceeds the limit" in detail
    assert_still_answers(server)


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_an_unaccepted_upload_is_400(server, name):
    response = _upload(server, [*_good_refs(server), ("zz.png", REFUSED[name])])
    assert response.status_code == 400, response.text
    assert "not a readable image" in response.json()["detail"] or "unreadable" in response.json()["detail"]


def test_peak_memory_under_three_concurrent_bomb_streams(server):
    """Three robots each stream every bomb 20 times at once: every frame is TOO_LARGE and the
    server's peak resident memory grows by well under what one bomb would take decoded."""
    pid = server["served"].proc.pid
    assert_still_answers(server, "warm-up")  # the engine is imported and warm before the baseline
    before = vm_hwm_kb(pid)
    answers: list[list[dict]] = [[] for _ in range(3)]
    start = threading.Barrier(3)

    def stream(i: int) -> None:
        with LocalizationClient(server["grpc"], server["robot"]) as client:
            with client.session(f"flood-{i}", MAP, method="single", techniques=["sad", "hog"]) as session:
                start.wait()
                for _ in range(20):
                    for data in BOMBS.values():
                        answers[i].append(session.localize(data))

    threads = [threading.Thread(target=stream, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    after = vm_hwm_kb(pid)
    growth_mb = (after - before) / 1024
    print(f"\nserver VmHWM before {before / 1024:.1f} MB, after three concurrent bomb streams "
          f"{after / 1024:.1f} MB: growth {growth_mb:.1f} MB over {sum(map(len, answers))} bomb frames")
    assert all(len(a) == 20 * len(BOMBS) for a in answers)
    codes = {ans.get("error") for a in answers for ans in a}
    assert codes == {"TOO_LARGE"}, [ans for a in answers for ans in a if ans.get("error") != "TOO_LARGE"][:3]
    assert growth_mb < 300, growth_mb  # one decoded 16383x16383 BGR frame alone would be 805 MB
    assert_still_answers(server, "after-flood")


def test_opencvs_own_pixel_limit_applies_to_imdecode():
    """The second guard: a process that imports the library first has OPENCV_IO_MAX_IMAGE_PIXELS set
    (before cv2 loads, when OpenCV reads it), and imdecode itself then refuses a header above it."""
    script = ("import service.vpr.images, cv2, numpy as np, sys\n"
              "data = np.frombuffer(sys.stdin.buffer.read(), np.uint8)\n"
              "try:\n    cv2.imdecode(data, cv2.IMREAD_UNCHANGED); print('decoded')\n"
              "except cv2.error as e:\n    print('refused' if 'CV_IO_MAX_IMAGE_PIXELS' in str(e) else e)\n")
    env = {k: v for k, v in os.environ.items() if k != "OPENCV_IO_MAX_IMAGE_PIXELS"}
    out = subprocess.run([sys.executable, "-c", script], input=png(8000, 6000), capture_output=True,
                         env=env, timeout=120)
    assert out.stdout.decode().strip() == "refused", out


def test_the_server_bounds_its_decodes(tmp_path):
    """``--max-decodes`` / ``VPRLOC_MAX_DECODES`` sets the bound of the server process; 0 is refused."""
    from service.config import Settings
    from service.vpr import images
    from tests.support.server import RunningServer

    before = images.decode_concurrency()[0]
    try:
        with RunningServer(Settings(data_dir=tmp_path / "d", max_decodes=3)):
            assert images.decode_concurrency()[0] == 3
    finally:
        images.set_decode_concurrency(before)
    refused = run_cli("serve", "--data-dir", tmp_path / "e", "--max-decodes", "0", timeout=120)
    assert refused.returncode == 2 and "--max-decodes" in refused.stderr, refused.stderr
