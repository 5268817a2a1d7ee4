"""The one decoder (service.vpr.images.decode_image / decode_for): each technique's declared input,
the libjpeg scale it is decoded at, and the same arrays in evaluation, training and serving."""
from __future__ import annotations

import io
import threading

import cv2
import numpy as np
import pytest
from PIL import Image

from service.serving.frames import FrameInput, decode_frame, decode_frame_for
from service.store import ModelsStore
from service.vpr import images
from service.vpr.datasets import load_traversal, read_traversal, synthetic_route
from service.vpr.evaluation import fit_and_score
from service.vpr.images import ImageError, ImageInput, decode_for, decode_image, reduction
from service.vpr.techniques import make_technique

TECHNIQUES = ("region_drosonet", "drosonet", "sad", "hog", "cohog")


def vga_jpegs(n: int = 6, quality: int = 90) -> tuple[list[bytes], list[bytes]]:
    refs, queries = synthetic_route(n, seed=1, size=(640, 480))
    enc = lambda im: cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()  # noqa: E731
    return [enc(im) for im in refs], [enc(im) for im in queries]


@pytest.fixture(scope="module")
def jpegs():
    return vga_jpegs()


def test_each_technique_gets_its_coarsest_libjpeg_scale(jpegs):
    data = jpegs[0][0]
    shapes = {name: decode_image(data, need=make_technique(name).input_spec()).shape for name in TECHNIQUES}
    assert shapes == {
        "region_drosonet": (240, 320),  # 1/2: the 256x128 mosaic still comes from >= 256x128
        "drosonet": (60, 80), "sad": (60, 80),  # 1/8: 80x60 >= 64x32
        "hog": (480, 640), "cohog": (480, 640),  # exact: VPR-Bench parity, full decode
    }
    assert reduction("JPEG", 640, 480, ImageInput(size=(64, 32))) == 8
    assert reduction("JPEG", 510, 254, ImageInput(size=(256, 128))) == 1
    assert reduction("PNG", 4000, 3000, ImageInput(size=(64, 32))) == 1


def test_the_scale_rounds_up_as_libjpeg_does():
    """libjpeg's scaled output is ceil(W/f) x ceil(H/f); the decode is checked against that."""
    im = (np.random.default_rng(0).random((255, 511, 3)) * 255).astype(np.uint8)
    data = cv2.imencode(".jpg", im)[1].tobytes()
    assert reduction("JPEG", 511, 255, ImageInput(size=(256, 128))) == 2
    assert decode_image(data, need=ImageInput(size=(256, 128))).shape == (128, 256)


def test_png_and_raw_frames_skip_the_reduced_decode():
    im = synthetic_route(1, seed=0, size=(640, 480))[0][0]
    data = cv2.imencode(".png", im)[1].tobytes()
    sad = make_technique("sad").input_spec()
    assert decode_image(data, need=sad).shape == (480, 640)
    np.testing.assert_array_equal(decode_image(data, need=sad), cv2.cvtColor(im, cv2.COLOR_BGR2GRAY))
    gray = cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)
    raw = FrameInput(1, raw=(640, 480, gray.tobytes()))
    assert decode_frame(raw, 1 << 24, 1 << 24, sad).shape == (480, 640)


def test_the_reduced_decode_ignores_exif_orientation_like_the_full_one():
    """IMREAD_UNCHANGED does not rotate by EXIF orientation; the reduced flags would unless told not to,
    and then one technique would see the frame rotated."""
    im = Image.fromarray((np.random.default_rng(2).random((240, 320, 3)) * 255).astype(np.uint8))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 on display
    buf = io.BytesIO()
    im.save(buf, "JPEG", exif=exif.tobytes(), quality=90)
    data = buf.getvalue()
    assert decode_image(data).shape[:2] == (240, 320)
    buf = np.frombuffer(data, np.uint8)
    assert cv2.imdecode(buf, cv2.IMREAD_REDUCED_GRAYSCALE_4).shape == (80, 60)  # what the bare flag does
    assert decode_image(data, need=ImageInput(size=(64, 32))).shape == (60, 80)


def test_techniques_sharing_a_scale_share_one_array(jpegs):
    data = jpegs[0][0]
    needs = {name: make_technique(name).input_spec() for name in TECHNIQUES}
    out = decode_for(data, needs)
    assert out["sad"] is out["drosonet"]
    assert out["hog"] is out["cohog"]
    for name, need in needs.items():  # the shared decode is the technique's own decode
        np.testing.assert_array_equal(out[name], decode_image(data, need=need))
    frames = decode_frame_for(FrameInput(1, encoded=data), 1 << 24, 1 << 24, needs)
    for name in TECHNIQUES:
        np.testing.assert_array_equal(frames[name], out[name])


def test_eval_training_and_serving_give_identical_arrays(jpegs, tmp_path):
    """The same JPEG file through `vprloc eval`'s reader, the legacy traversal loader, the models
    store (training) and a served frame: the same array for each technique."""
    refs, _ = jpegs
    folder = tmp_path / "refs"
    folder.mkdir()
    for i, data in enumerate(refs):
        (folder / f"{i:05d}.jpg").write_bytes(data)
    store = ModelsStore(tmp_path / "store")
    info = store.create_version("m", [(f"{i:05d}.jpg", d) for i, d in enumerate(refs)])
    _, encoded = read_traversal(folder)
    for name in TECHNIQUES:
        need = make_technique(name).input_spec()
        served = [decode_frame(FrameInput(i, encoded=d), 1 << 24, 1 << 24, need) for i, d in enumerate(refs)]
        trained = store.load_references("m", info.version, need)
        evaluated = encoded.decoded(need)
        loaded = load_traversal(folder, need)[1]
        stored = store.encoded_references("m", info.version).decoded(need)
        for i in range(len(refs)):
            for other in (trained, evaluated, loaded, stored):
                np.testing.assert_array_equal(served[i], other[i], err_msg=name)


def test_a_technique_trained_by_the_store_equals_one_fitted_by_eval(jpegs, tmp_path):
    """Fitted on the same JPEG references by `map train` and by `vprloc eval`: the same model, and a
    query frame scored in serving's way gives the same similarities as eval's score matrix row."""
    refs, queries = jpegs
    store = ModelsStore(tmp_path / "store")
    info = store.create_version("m", [(f"{i:05d}.jpg", d) for i, d in enumerate(refs)])
    store.train_version("m", info.version, techniques=("sad",))
    trained = store.load_artifact("m", info.version, "sad")
    run = fit_and_score("sad", images.EncodedImages([(str(i), d) for i, d in enumerate(refs)]),
                        images.EncodedImages([(str(i), d) for i, d in enumerate(queries)]))
    for key, value in trained.arrays().items():
        np.testing.assert_array_equal(value, run.technique.arrays()[key])
    frame = decode_frame(FrameInput(0, encoded=queries[0]), 1 << 24, 1 << 24, trained.input_spec())
    np.testing.assert_array_equal(trained.score(frame), run.similarity[0])


def test_decodes_are_bounded():
    """Eight threads decoding large JPEGs at once with a bound of 2: never more than 2 decoding."""
    im = (np.random.default_rng(3).random((1500, 2000, 3)) * 255).astype(np.uint8)
    data = cv2.imencode(".jpg", im)[1].tobytes()
    limit, _ = images.decode_concurrency()
    try:
        images.set_decode_concurrency(2)
        barrier = threading.Barrier(8)

        def work():
            barrier.wait()
            for _ in range(4):
                decode_image(data)

        threads = [threading.Thread(target=work) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert images.decode_concurrency() == (2, 2)
        images.set_decode_concurrency(8)  # and without the bound, they do overlap (cv2 releases the GIL)
        threads = [threading.Thread(target=work) for _ in range(8)]
        barrier.reset()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert images.decode_concurrency()[1] > 2
    finally:
        images.set_decode_concurrency(limit)
    with pytest.raises(ValueError):
        images.set_decode_concurrency(0)


def test_an_unreadable_header_is_refused_before_decoding():
    with pytest.raises(ImageError, match="unreadable BMP header|not a readable image"):
        decode_image(b"BM" + b"\0" * 60)
