"""Issue 22, cases 1 and 2 and the 16-bit PNG, against a real `vprloc serve` (gRPC over loopback,
HTTP uploads): images whose header tells the truth about their size but not about their cost.

- a TIFF of 16x16 pixels with one 16000x16000 tile (249 KB; before: ~980 MB touched) and a 16x16
  one with an 8192x8192 RGB tile: refused by the header pass (the tile is larger than the image)
  on every door -- stream, LocalizeOnce, upload, zip, ``extends`` -- and by the store itself;
- a legal progressive 4096x4096 JPEG of 1000 or 2600 scans: refused by the header pass (scans
  counted, capped by pixels x scans);
- a legal 16-bit RGBA 4096x4096 PNG (138 KB; before: +320 MB, a 16-bit image of the whole frame
  first): answered, decoded straight to 8 bits in a decoder process;
- a decode that passes the header pass but takes longer than the CPU deadline is stopped there:
  its process is killed and replaced, its caller gets TOO_LARGE, another key's robot goes on;
- one key never holds more decoder processes than its bound (the pool itself, real processes).
"""
from __future__ import annotations

import io
import threading
import zipfile
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest

from service.client import LocalizationClient
from service import decoding
from service.decoding import DecoderPool, DecodeTimeout
from service.vpr import images
from service.vpr.images import ImageError, ImageInput, ImageTooLarge, check_header, decode_image, read_header
from tests.security.hostile_images import jpeg_many_scans, png16, tiff_stripped, tiff_tiled
from tests.security.support import MAP, Served, free_port, make_key, make_map

pytestmark = pytest.mark.timeout(900)

LIMIT = 4096 * 4096  # the server's default frame and upload pixel limit

HOSTILE = {  # name -> (bytes, frame code, HTTP status, words of the one-line message)
    "tiff-tile-16000": (tiff_tiled(), "INVALID_IMAGE", 400, "TIFF tile 16000x16000 is larger than its 16x16 image"),
    "tiff-tile-8192-rgb": (tiff_tiled(tile=(8192, 8192), samples=3), "INVALID_IMAGE", 400,
                           "TIFF tile 8192x8192 is larger than its 16x16 image"),
    "jpeg-1000-scans": (jpeg_many_scans(4096, 4096, 1000), "TOO_LARGE", 413, "JPEG with more than 64 scans"),
    "jpeg-2600-scans": (jpeg_many_scans(4096, 4096, 2600), "TOO_LARGE", 413, "JPEG with more than 64 scans"),
    "jpeg-17-scans": (jpeg_many_scans(4096, 4096, 17), "TOO_LARGE", 413,
                      "JPEG with 17 scans; at most 16 for 4096x4096"),
}
PNG16 = png16(4096, 4096, 4)


# ----------------------------------------------------------------------------- the header pass

def test_the_hostile_files_are_what_they_claim():
    """Small files, legal headers: the TIFFs declare 16x16 pixels, the JPEGs their scans."""
    for name, (data, *_) in HOSTILE.items():
        assert len(data) < 300_000, (name, len(data))
    assert len(PNG16) < 200_000
    tile = read_header(HOSTILE["tiff-tile-16000"][0])
    assert (tile.width, tile.height, tile.tile, tile.work_bytes) == (16, 16, (16000, 16000), 16000 * 16000)
    rgb = read_header(HOSTILE["tiff-tile-8192-rgb"][0])
    assert (rgb.channels, rgb.tile, rgb.work_bytes) == (3, (8192, 8192), 8192 * 8192 * 3)
    assert read_header(HOSTILE["jpeg-17-scans"][0]).scans == 17
    assert read_header(HOSTILE["jpeg-1000-scans"][0]).scans == images.MAX_JPEG_SCANS + 1  # the walk stops there
    png = read_header(PNG16)
    assert (png.width, png.height, png.channels, png.bits) == (4096, 4096, 4, 16)
    # Pillow (an independent decoder) reads the many-scan JPEG as the flat grey image it is
    from PIL import Image
    with Image.open(io.BytesIO(jpeg_many_scans(64, 48, 300))) as im:
        im.load()
        assert im.size == (64, 48) and im.getextrema() == ((128, 128),) * 3


def test_the_header_pass_refuses_before_a_pixel_exists():
    for name, (data, code, _, words) in HOSTILE.items():
        kind = ImageTooLarge if code == "TOO_LARGE" else ImageError
        with pytest.raises(kind, match=words):
            check_header(read_header(data, name), name, LIMIT)
        with pytest.raises(kind, match=words):
            decode_image(data, name, LIMIT)
    # legal neighbours pass: a tiled TIFF whose tiles cover its image (the last ones partly), a
    # strip taller than the image (clamped by libtiff), a 16-scan 4096^2 JPEG, a 64-scan VGA one
    tiled = tiff_tiled(100, 70, tile=(64, 64), samples=3)
    assert decode_image(tiled, "tiled", LIMIT).shape == (70, 100, 3)
    assert decode_image(tiff_stripped(40, 30, rows_per_strip=1 << 20, inflates_to_rows=30), "strip").shape == (30, 40)
    check_header(read_header(jpeg_many_scans(4096, 4096, 16)), "16 scans", LIMIT)
    vga = jpeg_many_scans(640, 480, 64)
    assert decode_image(vga, "vga", LIMIT, need=ImageInput(size=(64, 32))).shape == (60, 80)
    # bit depth and samples are counted: a 16-bit RGBA single-strip TIFF at the limit needs its
    # 16-bit strip (128 MB) besides the output
    strip = read_header(tiff_stripped(4096, 4096, rows_per_strip=4096, samples=4, bits=16, inflates_to_rows=1))
    with pytest.raises(ImageTooLarge, match="needs 176 MB; the limit is 160 MB"):
        check_header(strip, "strip16", LIMIT)


def _old_decode(data: bytes) -> np.ndarray:
    """What the decoder did before: as stored, then the high byte and alpha dropped."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image.dtype == np.uint16:
        image = np.right_shift(image, 8).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


@pytest.mark.parametrize(("ext", "channels"), [(".png", 4), (".png", 3), (".png", 1), (".tif", 1), (".pgm", 1),
                                               (".ppm", 3)])
def test_a_16bit_image_is_decoded_straight_to_the_same_8_bits(ext, channels):
    """No 16-bit image of the frame: OpenCV's 8-bit read keeps each sample's high byte, as before."""
    rng = np.random.default_rng(channels)
    shape = (37, 53, channels) if channels > 1 else (37, 53)
    data = cv2.imencode(ext, rng.integers(0, 65536, shape, dtype=np.uint16))[1].tobytes()
    header = read_header(data)
    assert header.bits == 16 and header.wide
    assert np.array_equal(decode_image(data), _old_decode(data))


def test_the_store_refuses_them_into_a_map_version(tmp_path):
    """The store's own check (every door that makes a version: the CLI, uploads, ``extends``), at
    the store's own pixel limit (40 Mpx: 17 scans of 4096^2 are within its scans x pixels)."""
    from service.store import ModelsStore
    from service.store.models_store import InvalidUpload
    from tests.support.server import encode_all
    from service.vpr.datasets import synthetic_route

    refs, _ = synthetic_route(4, seed=0)
    good = [(f"p{i}.png", b) for i, b in enumerate(encode_all(refs))]
    store = ModelsStore(tmp_path)
    for name, (data, *_rest) in HOSTILE.items():
        if name == "jpeg-17-scans":
            continue
        ext = ".tif" if name.startswith("tiff") else ".jpg"
        with pytest.raises(InvalidUpload, match=_rest[2]):
            store.create_version("m", [*good, (f"zz{ext}", data)])


# ----------------------------------------------------------------------------- the server


def vm_hwm_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM line")


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(c) for c in text]
    return out


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("hostile")
    queries = make_map(data_dir, places=20)
    keys = {name: make_key(data_dir, scope) for name, scope in
            (("a", "robot"), ("b", "robot"), ("operator", "operator"))}
    grpc_port, http_port = free_port(), free_port()
    # no frame age limit: on a loaded machine a frame may wait, and each answer here is checked
    served = Served("--data-dir", data_dir, "--grpc-port", grpc_port, "--http-port", http_port,
                    "--max-frame-age-ms", "0")
    try:
        served.wait_ready()
        good = cv2.imencode(".jpg", queries[3])[1].tobytes()
        yield {"served": served, "grpc": f"127.0.0.1:{grpc_port}", "http": f"http://127.0.0.1:{http_port}",
               "keys": keys, "good": good}
    finally:
        served.stop()


def _check_refused(answer: dict, name: str) -> None:
    _, code, _, words = HOSTILE[name]
    assert answer.get("error") == code, answer
    assert words in answer["message"] and "\n" not in answer["message"], answer


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_a_hostile_frame_is_refused_on_the_stream_and_the_stream_goes_on(server, name):
    with LocalizationClient(server["grpc"], server["keys"]["a"]) as client:
        with client.session(f"hostile-{name}", MAP, method="single", techniques=["sad", "hog"]) as session:
            _check_refused(session.localize(HOSTILE[name][0]), name)
            after = session.localize(server["good"])
            assert "error" not in after and after["place_index"] >= 0, after


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_a_hostile_frame_is_refused_by_localize_once(server, name):
    with LocalizationClient(server["grpc"], server["keys"]["a"]) as client:
        _check_refused(client.localize_once(f"once-{name}", MAP, HOSTILE[name][0], method="single",
                                            techniques=["sad"]), name)
        good = client.localize_once(f"once-{name}", MAP, server["good"], method="single", techniques=["sad"])
        assert "error" not in good, good


def _post(server, map_name: str, files=(), archive: bytes | None = None, extends: int | None = None):
    parts = [("files", (n, d, "application/octet-stream")) for n, d in files]
    if archive is not None:
        parts.append(("archive", ("refs.zip", archive, "application/zip")))
    data = {"extends": str(extends)} if extends is not None else {}
    with httpx.Client(base_url=server["http"], headers={"authorization": f"Bearer {server['keys']['operator']}"},
                      timeout=300) as http:
        return http.post(f"/api/v1/maps/{map_name}/versions", files=parts, data=data)


def _zip(files) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for n, d in files:
            zf.writestr(n, d)
    return buf.getvalue()


@pytest.mark.parametrize("door", ["files", "zip", "extends"])
@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_a_hostile_upload_is_refused_at_every_door(server, name, door):
    data, _, status, words = HOSTILE[name]
    ext = ".tif" if name.startswith("tiff") else ".jpg"
    good = [(f"ok{i}.jpg", server["good"]) for i in range(3)]
    files = [*good, (f"zz{ext}", data)]
    if door == "files":
        response = _post(server, "hostile-files", files)
    elif door == "zip":
        response = _post(server, "hostile-zip", archive=_zip(files))
    else:  # a new version of the served map that extends its ready version 1
        response = _post(server, MAP, [(f"zz{ext}", data)], extends=1)
    assert response.status_code == status, response.text
    detail = response.json()["detail"]
    assert words in detail and f"zz{ext}" in detail and "\n" not in detail, detail
    with httpx.Client(base_url=server["http"], headers={"authorization": f"Bearer {server['keys']['operator']}"},
                      timeout=60) as http:
        maps = {m["name"]: [v["version"] for v in m["versions"]] for m in http.get("/api/v1/maps").json()["maps"]}
    assert maps.get("hostile-files", []) == [] and maps.get("hostile-zip", []) == [], maps
    assert maps[MAP] == [1], maps  # nothing was accepted into a version


def test_a_16bit_rgba_png_frame_is_answered_without_a_16bit_frame_in_memory(server):
    """The legal 4096^2 16-bit RGBA PNG (before: +320 MB in the server): decoded in a decoder process
    straight to 8 bits; the server's own peak grows by less than one 16-bit copy of it (128 MB)."""
    pid = server["served"].proc.pid
    with LocalizationClient(server["grpc"], server["keys"]["a"]) as client:
        # SAD alone: the growth measured is the decode's, not HOG's full-resolution gradients
        with client.session("png16", MAP, method="single", techniques=["sad"]) as session:
            assert "error" not in session.localize(server["good"])
            before = vm_hwm_kb(pid)
            for _ in range(3):
                answer = session.localize(PNG16)
                assert "error" not in answer and answer["place_index"] >= 0, answer
    growth = (vm_hwm_kb(pid) - before) / 1024
    print(f"\nserver VmHWM growth over three 16-bit RGBA 4096^2 PNG frames: {growth:.1f} MB")
    assert growth < 100, growth


def test_peak_memory_under_two_streams_of_hostile_frames(server):
    """Two streams of key a send every hostile file three times at once: every frame is refused and
    the server's peak (and each decoder process's) grows by far less than one tile (244 MB)."""
    pid = server["served"].proc.pid
    with LocalizationClient(server["grpc"], server["keys"]["a"]) as client:  # warm
        with client.session("warm-peak", MAP, method="single", techniques=["sad", "hog"]) as session:
            assert "error" not in session.localize(server["good"])
    before = vm_hwm_kb(pid)
    answers: list[list[tuple[str, dict]]] = [[], []]
    start = threading.Barrier(2)

    def stream(i: int) -> None:
        with LocalizationClient(server["grpc"], server["keys"]["a"]) as client:
            with client.session(f"peak-{i}", MAP, method="single", techniques=["sad", "hog"]) as session:
                start.wait()
                for _ in range(3):
                    for name, (data, *_) in HOSTILE.items():
                        answers[i].append((name, session.localize(data)))

    threads = [threading.Thread(target=stream, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    growth = (vm_hwm_kb(pid) - before) / 1024
    decoders = [vm_hwm_kb(c) / 1024 for c in children(pid)]
    print(f"\nserver VmHWM growth {growth:.1f} MB over {sum(map(len, answers))} hostile frames; "
          f"its processes' peaks {', '.join(f'{m:.0f}' for m in decoders)} MB")
    assert [len(a) for a in answers] == [3 * len(HOSTILE)] * 2
    for name, answer in (x for a in answers for x in a):
        _check_refused(answer, name)
    assert growth < 100, growth


# ----------------------------------------------------------------------------- the CPU deadline


@pytest.fixture(scope="module")
def strict_server(tmp_path_factory):
    """A server whose decodes may take 0.1 s of CPU (a 4096^2 PNG takes ~0.5 s), every encoded frame
    decoded in the decoder processes."""
    data_dir = tmp_path_factory.mktemp("deadline")
    queries = make_map(data_dir, places=20)
    keys = {name: make_key(data_dir, "robot") for name in ("a", "b")}
    grpc_port, http_port = free_port(), free_port()
    served = Served("--data-dir", data_dir, "--grpc-port", grpc_port, "--http-port", http_port,
                    "--max-frame-age-ms", "0",
                    env={"VPRLOC_DECODE_CPU_S": "0.1", "VPRLOC_DECODE_INLINE_WORK": "0"})
    try:
        served.wait_ready()
        good = cv2.imencode(".jpg", queries[3])[1].tobytes()
        yield {"served": served, "grpc": f"127.0.0.1:{grpc_port}", "keys": keys, "good": good}
    finally:
        served.stop()


def test_a_decode_past_its_cpu_deadline_costs_its_caller_only(strict_server):
    """Key a's robot streams 16-bit 4096^2 PNGs on two streams: each is stopped at the deadline
    (TOO_LARGE, its decoder process replaced) and a's streams go on; meanwhile key b's robot, whose
    frames are decoded in the same pool, gets every one of its frames answered."""
    s = strict_server
    pid = s["served"].proc.pid
    stop = threading.Event()
    refused: list[dict] = []
    first = threading.Event()

    def attacker(i: int) -> None:
        with LocalizationClient(s["grpc"], s["keys"]["a"]) as client:
            with client.session(f"attacker-{i}", MAP, method="single", techniques=["sad"]) as session:
                while not stop.is_set():
                    refused.append(session.localize(PNG16))
                    first.set()

    with LocalizationClient(s["grpc"], s["keys"]["b"]) as client:
        with client.session("victim", MAP, method="single", techniques=["sad"]) as session:
            assert "error" not in session.localize(s["good"])
            pids_before = set(children(pid))
            threads = [threading.Thread(target=attacker, args=(i,)) for i in range(2)]
            for t in threads:
                t.start()
            assert first.wait(300)
            victim = [session.localize(s["good"]) for _ in range(20)]
            stop.set()
            for t in threads:
                t.join(300)
    assert all("error" not in v and v["place_index"] >= 0 for v in victim), victim
    assert refused and all(r.get("error") == "TOO_LARGE" for r in refused), refused[:3]
    assert all("more than 0.1 s of CPU" in r["message"] for r in refused), refused[:1]
    assert set(children(pid)) - pids_before, "the killed decoder processes were replaced"


def test_the_pool_kills_a_stuck_decode_and_bounds_each_key():
    """Real decoder processes: one key's decodes run one at a time (per_key=1) while another key's
    decode takes the second process; a decode past the CPU deadline is killed, its process
    replaced, and the pool decodes on."""
    pool = DecoderPool(processes=2, cpu_seconds=5.0, per_key=1, queued_per_key=8).start()
    try:
        slow = PNG16  # ~0.5 s of CPU
        order: list[str] = []
        lock = threading.Lock()

        def done(label):
            def record(_future):
                with lock:
                    order.append(label)
            return record

        futures = []
        for i in range(3):
            f = pool.submit(slow, {0: None}, f"a{i}", LIMIT, key="a")
            f.add_done_callback(done(f"a{i}"))
            futures.append(f)
        f = pool.submit(slow, {0: None}, "b0", LIMIT, key="b")
        f.add_done_callback(done("b0"))
        futures.append(f)
        for f in futures:
            assert f.result(300)[0].shape == (4096, 4096, 3)
        assert pool.peak_per_key == 1
        assert order.index("b0") < order.index("a1"), order  # b did not wait behind a's queue
        # the arrays come back as the in-process decoder gives them (shared scales stay shared)
        rng = np.random.default_rng(0)
        for data in (cv2.imencode(".jpg", rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))[1].tobytes(),
                     png16(300, 200)):
            needs = {"a": ImageInput(size=(64, 32)), "b": ImageInput(color=True, size=(256, 128)), "c": None,
                     "d": ImageInput(size=(64, 32))}
            got, ref = pool.decode_for(data, needs, "x", LIMIT, key="c"), images.decode_for(data, needs, "x", LIMIT)
            assert all(np.array_equal(got[k], ref[k]) and got[k].dtype == ref[k].dtype for k in needs)
            assert got["a"] is got["d"]
    finally:
        pool.close()
    strict = DecoderPool(processes=1, cpu_seconds=0.1).start()
    try:
        strict.decode_for(jpeg_many_scans(64, 48, 3), {0: None}, "warm", LIMIT, key="a")
        before = strict.pids()
        with pytest.raises(DecodeTimeout, match="more than 0.1 s of CPU"):
            strict.decode_for(PNG16, {0: None}, "png16", LIMIT, key="a")
        assert strict.killed == 1
        small = strict.decode_for(jpeg_many_scans(64, 48, 3), {0: None}, "after", LIMIT, key="a")
        assert small[0].shape == (48, 64, 3)
        assert strict.pids() and strict.pids() != before
    finally:
        strict.close()


def test_the_inline_bound_counts_the_decoders_cost_per_pixel():
    """Which decodes stay in the caller's thread (service.decoding.is_heavy): the declared work is
    pixels x scans x the format's weight (lossy WebP decodes ~4x slower per pixel than a JPEG scan,
    benchmarks/inline_decode_bound.py), so at the same size and threshold a JPEG stays inline and a
    WebP goes to the decoder pool; a progressive JPEG counts every scan; unreadable bytes stay with the
    caller's own one-line refusal."""
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    jpeg = cv2.imencode(".jpg", image)[1].tobytes()
    webp = cv2.imencode(".webp", image, [cv2.IMWRITE_WEBP_QUALITY, 90])[1].tobytes()
    progressive = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    pixels = 640 * 480
    assert decoding.declared_work(read_header(jpeg)) == pixels
    assert decoding.declared_work(read_header(webp)) == 4 * pixels
    scans = read_header(progressive).scans
    assert scans > 1 and decoding.declared_work(read_header(progressive)) == scans * pixels
    threshold = 2 * pixels
    assert not decoding.is_heavy(jpeg, threshold)
    assert decoding.is_heavy(webp, threshold)
    assert decoding.is_heavy(progressive, threshold)
    assert not decoding.is_heavy(b"not an image", 0)
    assert not decoding.is_heavy(jpeg, pixels) and decoding.is_heavy(jpeg, pixels - 1)
