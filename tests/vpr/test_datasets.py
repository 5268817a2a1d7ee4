"""Traversal folders (real files in tmp_path, broken ones included) and the synthetic route."""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.vpr import datasets
from service.vpr.datasets import (
    SUPPORTED_EXTENSIONS,
    list_images,
    load_traversal,
    synthetic_route,
    write_traversal,
)
from service.vpr.metrics import GroundTruth, evaluate_similarity


def textured(seed: int, shape: tuple[int, ...] = (40, 48, 3)) -> np.ndarray:
    """A smooth random image (compresses like a photo, so JPEG stays close to it)."""
    noise = np.random.default_rng(seed).random(shape).astype(np.float32) * 255
    return cv2.GaussianBlur(noise, (0, 0), 2.0).astype(np.uint8)


def encode(image: np.ndarray, ext: str) -> bytes:
    ok, data = cv2.imencode(ext, image)
    assert ok
    return data.tobytes()


# ------------------------------------------------------------------ list_images


def test_list_images_in_filename_order_and_only_images(tmp_path: Path) -> None:
    for name in ["b.png", "a.JPG", "c.tiff", "notes.txt", ".hidden", "d.jpeg"]:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub.png").mkdir()  # a folder, even with an image-like name, is not an image
    assert [p.name for p in list_images(tmp_path)] == ["a.JPG", "b.png", "c.tiff", "d.jpeg"]


def test_list_images_errors_name_the_folder(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="missing: traversal folder not found"):
        list_images(tmp_path / "missing")
    (tmp_path / "file.png").write_bytes(b"x")
    with pytest.raises(NotADirectoryError, match="file.png: not a folder"):
        list_images(tmp_path / "file.png")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("no images here")
    with pytest.raises(ValueError, match="empty: no image files"):
        list_images(empty)


# ------------------------------------------------------------------ load_traversal


@pytest.mark.parametrize("ext", SUPPORTED_EXTENSIONS)
def test_every_supported_format_decodes(tmp_path: Path, ext: str) -> None:
    gray = ext == ".pgm"
    image = textured(0, (40, 48) if gray else (40, 48, 3))
    (tmp_path / f"0{ext}").write_bytes(encode(image, ext))
    names, images = load_traversal(tmp_path)
    assert names == [f"0{ext}"]
    assert images[0].dtype == np.uint8 and images[0].shape == image.shape
    lossy = ext in (".jpg", ".jpeg")
    tolerance = 8 if lossy else 0
    assert np.abs(images[0].astype(int) - image.astype(int)).mean() <= tolerance


def test_grayscale_png_stays_two_dimensional(tmp_path: Path) -> None:
    image = textured(1, (32, 64))
    (tmp_path / "g.png").write_bytes(encode(image, ".png"))
    _, images = load_traversal(tmp_path)
    assert images[0].shape == (32, 64)
    np.testing.assert_array_equal(images[0], image)


def _good_traversal(folder: Path, n: int = 3) -> None:
    folder.mkdir(exist_ok=True)
    for i in range(n):
        (folder / f"{i:03d}.png").write_bytes(encode(textured(i), ".png"))


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("001.png", b""),  # empty
        ("001.png", b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4),  # corrupt PNG
        ("001.jpg", "this is a text file with an image name".encode()),  # not an image
        ("001.bmp", b"BM" + b"\x00" * 100),  # corrupt BMP header
    ],
    ids=["empty", "corrupt-png", "text-as-jpg", "corrupt-bmp"],
)
def test_broken_files_are_rejected_by_name(tmp_path: Path, name: str, content: bytes) -> None:
    _good_traversal(tmp_path)
    (tmp_path / "001.png").unlink()
    (tmp_path / name).write_bytes(content)
    with pytest.raises(ValueError, match=name.replace(".", r"\.")) as err:
        load_traversal(tmp_path)
    assert str(tmp_path / name) in str(err.value)


@pytest.mark.parametrize("ext", SUPPORTED_EXTENSIONS)
@pytest.mark.parametrize("keep", [0.5, 0.95], ids=["half", "tail-cut"])
def test_truncated_files_are_rejected_by_name(tmp_path: Path, ext: str, keep: float) -> None:
    gray = ext == ".pgm"
    data = encode(textured(3, (40, 48) if gray else (40, 48, 3)), ext)
    path = tmp_path / f"002{ext}"
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(ValueError, match=f"002\\{ext}"):
        load_traversal(tmp_path)


def test_tiny_image_is_rejected_by_name(tmp_path: Path) -> None:
    (tmp_path / "tiny.png").write_bytes(encode(np.zeros((4, 4), np.uint8), ".png"))
    with pytest.raises(ValueError, match="tiny.png: 4x4 is too small"):
        load_traversal(tmp_path)


# ------------------------------------------------------------------ write_traversal


def test_write_then_load_round_trip(tmp_path: Path) -> None:
    images = [textured(i) for i in range(12)] + [textured(12, (40, 48))]
    paths = write_traversal(tmp_path / "new" / "ref", images, prefix="images-")
    assert [p.name for p in paths[:2]] == ["images-00000.png", "images-00001.png"]
    names, loaded = load_traversal(tmp_path / "new" / "ref")
    assert names == [p.name for p in paths]
    for original, back in zip(images, loaded):
        np.testing.assert_array_equal(original, back)  # PNG is lossless


def test_write_pads_enough_digits_for_long_traversals(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(datasets, "NAME_DIGITS", 2)  # so 101 images need more than the minimum
    paths = write_traversal(tmp_path, [textured(0, (8, 8))] * 101)
    assert paths[0].name == "000.png" and paths[-1].name == "100.png"
    assert list_images(tmp_path) == paths


def test_write_refuses_a_folder_that_already_holds_images(tmp_path: Path) -> None:
    write_traversal(tmp_path, [textured(0)])
    with pytest.raises(FileExistsError, match="already holds 1 image file"):
        write_traversal(tmp_path, [textured(1)], prefix="q")


def test_write_rejects_bad_images(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="image 1: expected dtype uint8"):
        write_traversal(tmp_path / "ref", [textured(0), np.zeros((20, 20), np.float32)])
    assert not (tmp_path / "ref").exists()  # nothing half-written
    with pytest.raises(ValueError, match="no images"):
        write_traversal(tmp_path / "other", [])
    with pytest.raises(ValueError, match="plain file-name prefix"):
        write_traversal(tmp_path / "other", [textured(0)], prefix="../escape-")


# ------------------------------------------------------------------ synthetic_route


def test_synthetic_route_shapes_and_determinism() -> None:
    refs, queries = synthetic_route(12, seed=3, size=(96, 72))
    assert len(refs) == len(queries) == 12
    assert all(im.shape == (72, 96, 3) and im.dtype == np.uint8 for im in refs + queries)
    again_refs, again_queries = synthetic_route(12, seed=3, size=(96, 72))
    assert all(np.array_equal(a, b) for a, b in zip(refs + queries, again_refs + again_queries))
    other_refs, _ = synthetic_route(12, seed=4, size=(96, 72))
    assert not np.array_equal(refs[0], other_refs[0])


def test_synthetic_route_changes_appearance_between_traversals() -> None:
    refs, queries = synthetic_route(20, seed=0)
    diff = [np.abs(r.astype(int) - q.astype(int)).mean() for r, q in zip(refs, queries)]
    assert min(diff) > 10  # grey levels: a real appearance change, not a copy
    assert np.mean([q.mean() for q in queries]) < np.mean([r.mean() for r in refs])  # dusk


def test_neighbouring_places_look_alike_and_distant_ones_differ() -> None:
    refs, _ = synthetic_route(60, seed=1)
    gray = np.stack([cv2.cvtColor(r, cv2.COLOR_BGR2GRAY).astype(float) for r in refs])
    step = gray.shape[2] // 5  # views overlap by all but one step

    def distance(i: int, j: int) -> float:
        # Compare the panorama columns both views see (neighbours overlap by 4/5 of the frame).
        shift = (j - i) * step
        return float(np.abs(gray[i][:, shift:] - gray[j][:, : gray.shape[2] - shift]).mean())

    assert np.mean([distance(i, i + 1) for i in range(50)]) == 0.0  # the same street, drawn once
    whole = [np.abs(gray[i] - gray[i + 1]).mean() for i in range(50)]
    far = [np.abs(gray[i] - gray[i + 30]).mean() for i in range(30)]
    assert np.mean(whole) < np.mean(far)


def test_synthetic_route_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="n_places"):
        synthetic_route(0, seed=0)
    with pytest.raises(ValueError, match="size"):
        synthetic_route(5, seed=0, size=(16, 16))


def test_synthetic_route_is_linear_in_places() -> None:
    """A route of 200 places costs about ten of 20 (a ratio measured in the same run, not a wall-clock bound)."""
    synthetic_route(5, seed=0)  # warm-up: imports and first-call costs are not the generator's
    small = min(_timed(synthetic_route, 20, seed=0) for _ in range(3))
    large = min(_timed(synthetic_route, 200, seed=0) for _ in range(3))
    assert large < 40 * small, (large, small)


def _timed(fn, *args, **kwargs) -> float:
    start = time.perf_counter()
    fn(*args, **kwargs)
    return time.perf_counter() - start


def _sad_similarity(references: list[np.ndarray], queries: list[np.ndarray]) -> np.ndarray:
    """A tiny SAD (SeqSLAM's front end) for this check only: 64x32 gray, 8x8 patch-normalised."""

    def thumb(image: np.ndarray) -> np.ndarray:
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        x = cv2.resize(gray, (64, 32), interpolation=cv2.INTER_AREA).astype(np.float32)
        patches = x.reshape(4, 8, 8, 8)
        centred = patches - patches.mean(axis=(1, 3), keepdims=True)
        std = np.sqrt((centred**2).mean(axis=(1, 3), keepdims=True))
        return np.divide(centred, std, out=np.zeros_like(centred), where=std > 1e-6).ravel()

    r = np.stack([thumb(im) for im in references])
    q = np.stack([thumb(im) for im in queries])
    return np.stack([-np.abs(r - row).mean(axis=1) for row in q])


def test_sad_is_clearly_above_chance_but_not_perfect() -> None:
    n = 200
    refs, queries = synthetic_route(n, seed=0)
    result = evaluate_similarity(_sad_similarity(refs, queries), GroundTruth.from_tolerance(n, n, 1))
    # Measured: R@1 0.54 for seed 0 (0.37 to 0.56 over seeds 0..4); chance is 3/200 = 0.015.
    assert 0.3 < result["recall_at_1"] < 0.8
    assert result["recall_at_5"] > result["recall_at_1"]
