"""Training-free baselines (HOG, CoHOG, SAD) and the user-supplied CNN descriptor.

Each technique's maths is checked against straightforward reference code written from its source
(VPR-Bench's HOG_VPR.py / CoHOG.py / hog.pyx, OpenSeqSLAM's patch normalisation), then fitted on real
image files, saved and loaded, and fed bad input. The Nordland tests read ../shared/data in place and
skip when it is absent.
"""
from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from service.vpr.artifacts import ModelFileError, load_technique, save_technique
from service.vpr.images import ImageError, read_image
from service.vpr.techniques import NotFittedError, make_technique, technique_class
from service.vpr.techniques.cnn import CNNDescriptor, CNNModelError
from service.vpr.techniques.cohog import (
    CoHOG,
    disk_offsets,
    local_entropy,
    region_entropy,
    regional_hog,
)
from service.vpr.techniques.hog import DESCRIPTOR_SIZE, HOG
from service.vpr.techniques.sad import SAD, patch_normalise

TRAINING_FREE = ("hog", "cohog", "sad")


# -- images on disk ----------------------------------------------------------------------------------
def texture(rng: np.random.Generator, size=(120, 90)) -> np.ndarray:
    """A distinct BGR texture: smooth blobs plus a few rectangles and some fine noise."""
    small = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    im = cv2.resize(small, size, interpolation=cv2.INTER_CUBIC).astype(np.int16)
    for _ in range(4):
        x0, y0 = rng.integers(0, size[0] - 20), rng.integers(0, size[1] - 20)
        im[y0:y0 + rng.integers(8, 20), x0:x0 + rng.integers(8, 20)] = rng.integers(0, 256, 3)
    im += rng.integers(-6, 7, im.shape)
    return np.clip(im, 0, 255).astype(np.uint8)


@pytest.fixture
def image_files(tmp_path: Path) -> list[Path]:
    rng = np.random.default_rng(42)
    paths = []
    for i in range(6):
        p = tmp_path / f"img-{i:03d}.png"
        assert cv2.imwrite(str(p), texture(rng))
        paths.append(p)
    return paths


@pytest.fixture
def images(image_files) -> list[np.ndarray]:
    return [read_image(str(p)) for p in image_files]


def perturbed(images, seed=7, sigma=8.0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.clip(im + rng.normal(0, sigma, im.shape), 0, 255).astype(np.uint8) for im in images]


# -- generic behaviour of the training-free techniques ------------------------------------------------
@pytest.mark.parametrize("name", TRAINING_FREE)
def test_registry_maps_names_to_classes(name):
    cls = technique_class(name)
    assert cls.name == name
    assert isinstance(make_technique(name), cls)


@pytest.mark.parametrize("name", TRAINING_FREE)
def test_fit_and_score_real_files(name, images):
    tech = make_technique(name).fit(images)
    assert tech.n_places == len(images)
    s = tech.score(images[2])
    assert s.shape == (len(images),) and s.dtype == np.float32 and np.all(np.isfinite(s))
    assert int(np.argmax(s)) == 2
    # identical images: self-similarity is the row maximum, on the diagonal
    S = tech.score_batch(images)
    assert S.shape == (len(images), len(images)) and S.dtype == np.float32
    assert np.array_equal(S.argmax(axis=1), np.arange(len(images)))
    assert np.all(np.diag(S) >= S.max(axis=1) - 1e-6)
    # slightly perturbed queries still find their place
    Q = tech.score_batch(perturbed(images))
    assert np.array_equal(Q.argmax(axis=1), np.arange(len(images)))
    # encode/match halves and batches agree with score
    enc = tech.encode_batch(images[:3])
    assert np.allclose(tech.match_batch(enc), S[:3], atol=1e-6)
    assert np.allclose(tech.match(tech.encode(images[4])), S[4], atol=1e-6)


@pytest.mark.parametrize("name", TRAINING_FREE)
def test_self_similarity_values(name, images):
    tech = make_technique(name).fit(images)
    diag = np.diag(tech.score_batch(images))
    expected = {"hog": 1.0, "cohog": 1.0, "sad": 0.0}[name]
    assert np.allclose(diag, expected, atol=1e-5)


@pytest.mark.parametrize("name", TRAINING_FREE)
def test_save_load_round_trip_gives_identical_scores(name, images, tmp_path):
    tech = make_technique(name).fit(images)
    queries = perturbed(images)
    before = tech.score_batch(queries)
    manifest = save_technique(tech, tmp_path / "model")
    assert manifest["technique"] == name and manifest["n_places"] == len(images)
    loaded = load_technique(tmp_path / "model", expect_technique=name, expect_n_places=len(images))
    assert type(loaded) is type(tech) and loaded.params() == tech.params()
    assert np.array_equal(loaded.score_batch(queries), before)
    assert loaded.nbytes() == tech.nbytes()


@pytest.mark.parametrize("name", TRAINING_FREE)
def test_model_files_of_another_technique_or_map_are_rejected(name, images, tmp_path):
    tech = make_technique(name).fit(images)
    save_technique(tech, tmp_path / "model")
    other = next(n for n in TRAINING_FREE if n != name)
    with pytest.raises(ModelFileError, match=f"is a '{name}' model, expected '{other}'"):
        load_technique(tmp_path / "model", expect_technique=other)
    with pytest.raises(ModelFileError, match=f"N={len(images)} places, expected N={len(images) + 1}"):
        load_technique(tmp_path / "model", expect_technique=name, expect_n_places=len(images) + 1)


@pytest.mark.parametrize("name", TRAINING_FREE)
def test_tampered_arrays_are_rejected_by_the_technique(name, images):
    """Arrays of the wrong shape or dtype never rebuild a technique (from_state raises ValueError)."""
    tech = make_technique(name).fit(images)
    arrays = tech.arrays()
    (key,) = arrays
    with pytest.raises(ValueError, match="shape"):
        type(tech).from_state(tech.params(), {key: np.ascontiguousarray(arrays[key][:-1])}, len(images))
    with pytest.raises(ValueError, match="dtype"):
        type(tech).from_state(tech.params(), {key: arrays[key].astype(np.float64)}, len(images))
    with pytest.raises(ValueError, match="lacks"):
        type(tech).from_state(tech.params(), {}, len(images))


@pytest.mark.parametrize("name", TRAINING_FREE)
@pytest.mark.parametrize(
    "bad, what",
    [
        (np.zeros((40, 60), dtype=np.float32), "dtype"),
        (np.zeros((40, 60, 2), dtype=np.uint8), "shape"),
        (np.zeros((40,), dtype=np.uint8), "shape"),
        (np.zeros((4, 60), dtype=np.uint8), "too small"),
        ([[1, 2], [3, 4]], "numpy array"),
    ],
)
def test_bad_images_raise_image_error(name, images, bad, what):
    tech = make_technique(name).fit(images)
    with pytest.raises(ImageError, match=what):
        tech.score(bad)
    with pytest.raises(ImageError, match=what):
        tech.score_batch([images[0], bad])
    with pytest.raises(ImageError, match=what):
        tech.encode_batch([bad])
    with pytest.raises(ImageError, match=what):
        make_technique(name).fit([images[0], bad])


@pytest.mark.parametrize("name", TRAINING_FREE)
def test_grayscale_and_bgra_inputs_are_accepted(name, images):
    tech = make_technique(name).fit(images)
    gray = cv2.cvtColor(images[1], cv2.COLOR_BGR2GRAY)
    assert int(np.argmax(tech.score(gray))) == 1
    bgra = cv2.cvtColor(images[1], cv2.COLOR_BGR2BGRA)
    assert tech.score(bgra).shape == (len(images),)


@pytest.mark.parametrize("name", TRAINING_FREE)
def test_unfitted_technique_refuses_to_score(name, images):
    tech = make_technique(name)
    with pytest.raises(NotFittedError):
        tech.score(images[0])
    with pytest.raises(NotFittedError):
        tech.match_batch(tech.encode_batch(images[:1]))
    with pytest.raises(ValueError, match="at least 2"):
        tech.fit(images[:1])


@pytest.mark.parametrize("name", TRAINING_FREE)
def test_wrong_encoded_shape_is_rejected(name, images):
    tech = make_technique(name).fit(images)
    enc = tech.encode_batch(images[:2])
    with pytest.raises(ValueError, match="encoded queries"):
        tech.match_batch(enc[:, :-1])


def test_black_frames_do_not_produce_nan(images):
    """Tunnel frames: all-black images (and references) give finite scores everywhere."""
    black = np.zeros((90, 120, 3), dtype=np.uint8)
    for name in TRAINING_FREE:
        tech = make_technique(name).fit(images + [black])
        S = tech.score_batch([black, images[0]])
        assert np.all(np.isfinite(S)), name


# -- HOG against VPR-Bench's HOG_VPR.py ---------------------------------------------------------------
def test_hog_matches_vprbench_cosine(images):
    hog = cv2.HOGDescriptor((512, 512), (16, 16), (8, 8), (16, 16), 9)
    assert hog.getDescriptorSize() == DESCRIPTOR_SIZE == 35721
    gray = [cv2.resize(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), (512, 512)) for im in images]
    refs = [hog.compute(g).astype(np.float64) for g in gray]
    query = perturbed(images)[3]
    q = hog.compute(cv2.resize(cv2.cvtColor(query, cv2.COLOR_BGR2GRAY), (512, 512))).astype(np.float64)
    expected = [q @ r / (np.linalg.norm(q) * np.linalg.norm(r)) for r in refs]
    tech = HOG().fit(images)
    assert np.allclose(tech.score(query), expected, atol=1e-5)
    # stored descriptors are unit rows, so a match is one matrix product
    assert np.allclose(np.linalg.norm(tech.arrays()["descriptors"], axis=1), 1.0, atol=1e-5)


def test_hog_colour_option_uses_the_bgr_frame(images):
    hog = cv2.HOGDescriptor((512, 512), (16, 16), (8, 8), (16, 16), 9)
    tech = HOG(grayscale=False).fit(images)
    raw = hog.compute(cv2.resize(images[0], (512, 512)))
    assert np.allclose(tech.describe(images[0]), raw)
    assert tech.params() == {"grayscale": False, "dtype": "float32"}


# -- SAD against OpenSeqSLAM's patch normalisation -----------------------------------------------------
def reference_patch_normalise(gray: np.ndarray, p: int = 8) -> np.ndarray:
    g = gray.astype(np.float64)
    out = np.zeros_like(g)
    for y in range(0, g.shape[0], p):
        for x in range(0, g.shape[1], p):
            patch = g[y:y + p, x:x + p]
            sd = patch.std()
            out[y:y + p, x:x + p] = (patch - patch.mean()) / sd if sd > 1e-6 else 0.0
    return out


def test_patch_normalisation_against_reference():
    rng = np.random.default_rng(3)
    g = rng.integers(0, 256, (32, 64)).astype(np.uint8)
    g[0:8, 0:8] = 77  # a flat patch
    z = patch_normalise(g)
    assert z.dtype == np.float32 and z.shape == (32, 64)
    assert np.allclose(z, reference_patch_normalise(g), atol=1e-5)
    assert np.all(z[0:8, 0:8] == 0)
    blocks = z.reshape(4, 8, 8, 8)
    assert np.allclose(blocks.mean(axis=(1, 3))[1:, 1:], 0, atol=1e-5)
    assert np.allclose(blocks.std(axis=(1, 3))[1:, 1:], 1, atol=1e-4)
    mm = patch_normalise(g, mode="minmax").reshape(4, 8, 8, 8)
    assert np.allclose(mm.min(axis=(1, 3)), 0) and np.allclose(mm.max(axis=(1, 3))[1:, 1:], 1)
    with pytest.raises(ValueError, match="multiple"):
        patch_normalise(np.zeros((30, 64), np.uint8))


def test_sad_matches_direct_mean_absolute_difference(images):
    tech = SAD(chunk=2).fit(images)  # several reference chunks
    queries = perturbed(images)
    thumbs = lambda ims: [reference_patch_normalise(cv2.resize(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), (64, 32),
                                                               interpolation=cv2.INTER_AREA)) for im in ims]
    R, Q = thumbs(images), thumbs(queries)
    expected = np.array([[-np.mean(np.abs(q - r)) for r in R] for q in Q])
    assert np.allclose(tech.score_batch(queries), expected, atol=1e-5)
    assert np.array_equal(SAD().fit(images).score_batch(queries), tech.score_batch(queries))


def test_sad_params_are_validated():
    with pytest.raises(ValueError, match="mode"):
        SAD(mode="median")
    with pytest.raises(ValueError, match="chunk"):
        SAD(chunk=0)


# -- CoHOG against VPR-Bench's CoHOG.py / hog.pyx -----------------------------------------------------
def reference_local_entropy(gray: np.ndarray, radius: int = 5) -> np.ndarray:
    """skimage.filters.rank.entropy(gray, disk(radius)) written out: a histogram per pixel."""
    h, w = gray.shape
    out = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            vals = [
                gray[y + dy, x + dx]
                for dy in range(-radius, radius + 1)
                for dx in range(-radius, radius + 1)
                if dy * dy + dx * dx <= radius * radius and 0 <= y + dy < h and 0 <= x + dx < w
            ]
            _, counts = np.unique(vals, return_counts=True)
            p = counts / counts.sum()
            out[y, x] = -(p * np.log2(p)).sum()
    return out


def test_disk_footprint_is_skimages():
    off = disk_offsets(5)
    assert len(off) == 81  # skimage.morphology.disk(5).sum()
    assert {(0, 5), (5, 0), (3, 4), (4, 3)} <= set(map(tuple, off)) and (4, 4) not in set(map(tuple, off))


@pytest.mark.parametrize(
    "case",
    ["random4", "random256", "constant", "tiny", "texture"],
)
def test_local_entropy_against_reference(case):
    rng = np.random.default_rng(11)
    gray = {
        "random4": lambda: rng.integers(0, 4, (23, 31)).astype(np.uint8),
        "random256": lambda: rng.integers(0, 256, (20, 26)).astype(np.uint8),
        "constant": lambda: np.full((12, 15), 200, np.uint8),
        "tiny": lambda: rng.integers(0, 256, (8, 9)).astype(np.uint8),  # smaller than the disk
        "texture": lambda: cv2.cvtColor(cv2.resize(texture(rng), (40, 30)), cv2.COLOR_BGR2GRAY),
    }[case]()
    assert np.allclose(local_entropy(gray), reference_local_entropy(gray), atol=1e-12)


def reference_region_entropy(gray512: np.ndarray, ent100: np.ndarray) -> np.ndarray:
    """VPR-Bench's loop: the entropy map resized to 512x512, each 2x2-cell block summed / (8*16*4*16)."""
    big = cv2.resize(ent100, (512, 512))
    out = np.zeros((31, 31))
    for a in range(31):
        for b in range(31):
            out[a, b] = np.sum(big[a * 16:a * 16 + 32, b * 16:b * 16 + 32]) / (8 * (16 * 4 * 16))
    return out.reshape(-1)


def test_region_entropy_maps_like_vprbench(images):
    gray = cv2.resize(cv2.cvtColor(images[0], cv2.COLOR_BGR2GRAY), (512, 512))
    small = cv2.resize(gray, (100, 100))
    ent = reference_local_entropy(small)
    assert np.allclose(region_entropy(gray), reference_region_entropy(gray, ent), atol=1e-9)


def reference_regional_hog(gray512: np.ndarray) -> np.ndarray:
    """hog.pyx (VPR-Bench) in float64 with explicit loops over cells and blocks.

    One documented deviation: an angle of exactly 360 degrees (cv2.phase returns it for a tiny negative
    gy) goes to bin 0 with weight 1, as 0 degrees does; hog.pyx's get_closest_bins sends it to bin 7.
    """
    img = gray512.astype(np.float64)
    img = np.sqrt(img / img.max()) * 255
    gx = cv2.Sobel(img, cv2.CV_64F, 1, 0, ksize=5)
    gy = cv2.Sobel(img, cv2.CV_64F, 0, 1, ksize=5)
    mag = np.abs(cv2.addWeighted(gx, 0.5, gy, 0.5, 0))
    ang = cv2.phase(gx, gy, angleInDegrees=True)
    cells = np.zeros((32, 32, 8))
    for i in range(32):
        for j in range(32):
            m = mag[i * 16:(i + 1) * 16, j * 16:(j + 1) * 16].ravel()
            a = ang[i * 16:(i + 1) * 16, j * 16:(j + 1) * 16].ravel()
            a = np.where(a >= 360, 0.0, a)
            idx = (a // 45).astype(int)
            mod = a % 45
            lo, hi = idx, (idx + 1) % 8
            np.add.at(cells[i, j], lo, m * (1 - mod / 45))
            np.add.at(cells[i, j], hi, m * (mod / 45))
    blocks = []
    for i in range(31):
        for j in range(31):
            v = np.concatenate([cells[i, j], cells[i, j + 1], cells[i + 1, j], cells[i + 1, j + 1]])
            n = np.linalg.norm(v)
            blocks.append(v / n if n else v)
    return np.array(blocks)


def test_regional_hog_matches_vprbench(images):
    gray = cv2.resize(cv2.cvtColor(images[1], cv2.COLOR_BGR2GRAY), (512, 512))
    ours = regional_hog(gray)
    assert ours.shape == (961, 32) and ours.dtype == np.float32
    ref = reference_regional_hog(gray)
    assert np.allclose(ours, ref, atol=2e-4)
    assert np.allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-5)
    l2 = regional_hog(gray, magnitude="l2")
    assert l2.shape == (961, 32) and not np.allclose(l2, ours)


def reference_cohog_scores(query_desc, goodness, ref_descs) -> np.ndarray:
    """CoHOG.py's conv_match_dotproduct for every reference (float64)."""
    out = []
    for r in ref_descs:
        best = (query_desc.astype(np.float64) @ r.astype(np.float64).T).max(axis=1)
        out.append(np.sum(best * goodness) / np.sum(goodness))
    return np.array(out)


def test_cohog_score_is_vprbench_conv_match(images):
    tech = CoHOG().fit(images)
    refs = tech.arrays()["regions"]
    for query in perturbed(images)[:3]:
        query[:, :40] = 128  # a flat third: low entropy, so the threshold drops those regions
        enc = tech.encode(query)
        desc, good = enc[:, :32], enc[:, 32]
        gray = cv2.resize(cv2.cvtColor(query, cv2.COLOR_BGR2GRAY), (512, 512))
        assert np.array_equal(good, (region_entropy(gray) >= 0.4).astype(np.float32))
        assert 0 < good.sum() < 961  # the threshold actually selects
        assert np.allclose(tech.match(enc), reference_cohog_scores(desc, good, refs), atol=1e-5)


def test_cohog_batches_and_row_blocks_agree(images):
    """Several queries in one batch, and queries split over row blocks, give the single-query scores."""
    queries = perturbed(images)
    big = CoHOG().fit(images)
    small = CoHOG(max_rows=100).fit(images)  # every query spans several row blocks
    enc = big.encode_batch(queries)
    single = np.stack([big.match(e) for e in enc])
    assert np.allclose(big.match_batch(enc), single, atol=1e-6)
    assert np.allclose(small.match_batch(enc), single, atol=1e-6)
    assert big.match_batch(enc[:0]).shape == (0, len(images))


def test_cohog_falls_back_to_all_regions_without_good_ones(images):
    tech = CoHOG().fit(images)
    enc = tech.encode(images[0]).copy()
    enc[:, 32] = 0.0  # no region passes the entropy threshold
    assert np.array_equal(CoHOG.good_regions(enc), np.arange(961))
    expected = reference_cohog_scores(enc[:, :32], np.ones(961), tech.arrays()["regions"])
    s = tech.match(enc)
    assert np.all(np.isfinite(s)) and np.allclose(s, expected, atol=1e-5)
    # a flat grey query has zero entropy everywhere: all regions count, its zero blocks score 0
    flat = np.full((90, 120, 3), 128, np.uint8)
    assert tech.encode(flat)[:, 32].sum() == 0
    assert np.allclose(tech.score(flat), 0.0)


def test_cohog_params_are_validated():
    with pytest.raises(ValueError, match="magnitude"):
        CoHOG(magnitude="l1")
    with pytest.raises(ValueError, match="max_rows"):
        CoHOG(max_rows=0)
    assert CoHOG(entropy_threshold=0.3, magnitude="l2").params() == {
        "entropy_threshold": 0.3, "magnitude": "l2", "max_rows": 1024}


# -- CNN descriptors -----------------------------------------------------------------------------------
class TinyNet(torch.nn.Module):
    """A small conv net: (B, C, H, W) -> (B, 16) global descriptor."""

    def __init__(self, channels: int = 3, out_shape: str = "flat") -> None:
        super().__init__()
        torch.manual_seed(0)
        self.conv1 = torch.nn.Conv2d(channels, 8, 3, stride=2, padding=1)
        self.conv2 = torch.nn.Conv2d(8, 16, 3, stride=2, padding=1)
        self.out_shape = out_shape

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.conv2(torch.relu(self.conv1(x))))
        if self.out_shape == "4d":
            return y.mean(dim=(2, 3), keepdim=True)  # (B, 16, 1, 1)
        y = torch.cat([y.mean(dim=(2, 3)), y.amax(dim=(2, 3))], dim=1)  # (B, 32)
        if self.out_shape == "vector":
            return y.reshape(-1)  # (B * 32,): not a per-image descriptor
        return y


INPUT = (64, 48)  # (width, height)


def save_torchscript(path: Path, net: torch.nn.Module, how: str = "script") -> Path:
    net.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 deprecates TorchScript
        mod = torch.jit.script(net) if how == "script" else torch.jit.trace(net, torch.zeros(1, 3, INPUT[1], INPUT[0]))
        torch.jit.save(mod, str(path))
    return path


def save_onnx(path: Path, net: torch.nn.Module, channels: int = 3, dynamic_batch: bool = True) -> Path:
    """torch.onnx.export (the TorchScript-based exporter: the dynamo one needs onnxscript)."""
    net.eval()
    x = torch.zeros(1, channels, INPUT[1], INPUT[0])
    axes = {"image": {0: "batch"}, "descriptor": {0: "batch"}} if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            torch.onnx.export(net, (x,), str(path), input_names=["image"], output_names=["descriptor"],
                              dynamic_axes=axes, dynamo=False)
        except Exception as exc:  # pragma: no cover - depends on the torch build
            pytest.skip(f"torch.onnx.export is unavailable here ({exc})")
    return path


@pytest.fixture
def ts_model(tmp_path) -> Path:
    return save_torchscript(tmp_path / "tiny.pt", TinyNet())


@pytest.fixture
def onnx_model(tmp_path) -> Path:
    return save_onnx(tmp_path / "tiny.onnx", TinyNet())


def cnn(path, **kw) -> CNNDescriptor:
    return CNNDescriptor(model_path=str(path), input_size=INPUT, channels=kw.pop("channels", 3),
                         mean=kw.pop("mean", (0.485, 0.456, 0.406)), std=kw.pop("std", (0.229, 0.224, 0.225)), **kw)


def reference_descriptor(net: torch.nn.Module, image: np.ndarray) -> np.ndarray:
    rgb = cv2.cvtColor(cv2.resize(image, INPUT, interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)  # shrinking
    x = (rgb.astype(np.float32) / 255 - np.array([0.485, 0.456, 0.406], np.float32)) / np.array([0.229, 0.224, 0.225], np.float32)
    with torch.no_grad():
        d = net.eval()(torch.from_numpy(x.transpose(2, 0, 1)[None].copy())).numpy().reshape(-1)
    return d / np.linalg.norm(d)


@pytest.mark.parametrize("fmt", ["torchscript", "torchscript-trace", "onnx"])
def test_cnn_fits_scores_and_round_trips(fmt, images, tmp_path):
    net = TinyNet()
    if fmt == "onnx":
        path = save_onnx(tmp_path / "m.onnx", net)
    else:
        path = save_torchscript(tmp_path / "m.pt", net, "trace" if fmt.endswith("trace") else "script")
    tech = cnn(path)
    assert tech.format == fmt.split("-")[0] and tech.dim == 32
    tech.fit(images)
    S = tech.score_batch(images)
    assert S.shape == (6, 6) and S.dtype == np.float32
    assert np.array_equal(S.argmax(axis=1), np.arange(6))
    assert np.allclose(np.diag(S), 1.0, atol=1e-5)
    # descriptors are the network's own, L2-normalised
    q = perturbed(images)[2]
    refs = np.stack([reference_descriptor(net, im) for im in images])
    assert np.allclose(tech.score(q), refs @ reference_descriptor(net, q), atol=1e-4)
    # model file round trip
    save_technique(tech, tmp_path / "map")
    loaded = load_technique(tmp_path / "map", expect_technique="cnn", expect_n_places=6)
    assert np.array_equal(loaded.score_batch(images), S)
    assert loaded.params()["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    with pytest.raises(ModelFileError, match="expected 'hog'"):
        load_technique(tmp_path / "map", expect_technique="hog")
    with pytest.raises(ModelFileError, match="expected N=7"):
        load_technique(tmp_path / "map", expect_n_places=7)


def test_cnn_torchscript_and_onnx_agree(images, tmp_path):
    net = TinyNet()
    a = cnn(save_torchscript(tmp_path / "m.pt", net)).fit(images)
    b = cnn(save_onnx(tmp_path / "m.onnx", net)).fit(images)
    assert np.allclose(a.score_batch(images), b.score_batch(images), atol=1e-5)


def test_cnn_changed_model_file_is_rejected_on_load(images, tmp_path):
    path = save_torchscript(tmp_path / "m.pt", TinyNet())
    tech = cnn(path).fit(images)
    save_technique(tech, tmp_path / "map")
    other = TinyNet()
    with torch.no_grad():
        other.conv1.weight.add_(0.1)
    save_torchscript(path, other)  # same path, other weights
    with pytest.raises(ModelFileError, match="model file has changed"):
        load_technique(tmp_path / "map", expect_technique="cnn")
    path.unlink()
    with pytest.raises(ModelFileError, match="does not exist"):
        load_technique(tmp_path / "map", expect_technique="cnn")


def test_cnn_digest_inside_the_tensor_file_is_checked(images, tmp_path):
    tech = cnn(save_torchscript(tmp_path / "m.pt", TinyNet())).fit(images)
    arrays = dict(tech.arrays())
    arrays["model_sha256"] = np.zeros(32, np.uint8)
    with pytest.raises(CNNModelError, match="has changed"):
        CNNDescriptor.from_state(tech.params(), arrays, 6)


def test_cnn_missing_and_foreign_files(tmp_path):
    with pytest.raises(CNNModelError, match="does not exist"):
        cnn(tmp_path / "nope.onnx")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(CNNModelError, match="neither a TorchScript archive nor a loadable ONNX model"):
        cnn(junk)
    text = tmp_path / "model.txt"
    text.write_text("this is not a network\n")
    with pytest.raises(CNNModelError, match="neither"):
        cnn(text)
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    with pytest.raises(CNNModelError, match="empty"):
        cnn(empty)
    with pytest.raises(CNNModelError, match="not a regular file"):
        cnn(tmp_path)
    # a zip that is not a TorchScript archive (e.g. a safetensors model of ours would not be a zip; a .npz is)
    npz = tmp_path / "weights.npz"
    np.savez(npz, w=np.zeros(3))
    with pytest.raises(CNNModelError, match="TorchScript"):
        cnn(npz)


def test_cnn_wrong_output_shape_is_rejected(tmp_path):
    path = save_torchscript(tmp_path / "vec.pt", TinyNet(out_shape="vector"))
    with pytest.raises(CNNModelError, match=r"output shape \(32,\) for a batch of 1"):
        cnn(path)


def test_cnn_4d_output_is_flattened(images, tmp_path):
    tech = cnn(save_torchscript(tmp_path / "4d.pt", TinyNet(out_shape="4d"))).fit(images)
    assert tech.dim == 16
    assert tech.score(images[0]).shape == (6,)


def test_cnn_input_mismatch_is_rejected(tmp_path):
    path = save_torchscript(tmp_path / "rgb.pt", TinyNet(channels=3))
    with pytest.raises(CNNModelError, match=r"failed on a \(1, 1, 48, 64\) float32 input"):
        cnn(path, channels=1, mean=0.5, std=0.25)
    onnx_path = save_onnx(tmp_path / "rgb.onnx", TinyNet(channels=3))
    with pytest.raises(CNNModelError, match="failed on"):
        cnn(onnx_path, channels=1, mean=0.5, std=0.25)


def test_cnn_grayscale_model_and_fixed_batch_onnx(images, tmp_path):
    path = save_onnx(tmp_path / "gray.onnx", TinyNet(channels=1), channels=1, dynamic_batch=False)
    tech = cnn(path, channels=1, mean=0.5, std=0.25)
    assert not tech._batchable  # a fixed batch of 1: images are run one at a time
    tech.fit(images)
    assert np.array_equal(tech.score_batch(images).argmax(axis=1), np.arange(6))


def test_cnn_params_are_validated(ts_model):
    with pytest.raises(ValueError, match="channels"):
        cnn(ts_model, channels=2)
    with pytest.raises(ValueError, match="mean needs 1 or 3"):
        cnn(ts_model, mean=(0.1, 0.2))
    with pytest.raises(ValueError, match="non-zero"):
        cnn(ts_model, std=0.0)
    with pytest.raises(ValueError, match="input_size"):
        CNNDescriptor(model_path=str(ts_model), input_size=(0, 10))
    with pytest.raises(CNNModelError, match="has changed"):
        cnn(ts_model, sha256="0" * 64)


def test_cnn_is_built_by_the_registry(onnx_model, images):
    tech = make_technique("cnn", model_path=str(onnx_model), input_size=list(INPUT), channels=3)
    assert isinstance(tech, CNNDescriptor) and tech.format == "onnx"
    assert tech.fit(images).score(images[3]).argmax() == 3


# -- real data: Nordland dev block ---------------------------------------------------------------------
def nordland_block(root: Path, start: int, count: int):
    names = sorted(p.name for p in (root / "summer").glob("images-*.png"))[start:start + count]
    refs = [read_image(str(root / "summer" / n)) for n in names]
    queries = [read_image(str(root / "winter" / n)) for n in names]
    return refs, queries


def recall_at_1(S: np.ndarray, tolerance: int = 1) -> float:
    from service.vpr.metrics import GroundTruth, evaluate_similarity

    inline = float(np.mean(np.abs(S.argmax(axis=1) - np.arange(S.shape[0])) <= tolerance))
    metrics = evaluate_similarity(S, GroundTruth.from_tolerance(S.shape[0], S.shape[1], tolerance))
    assert metrics["recall_at_1"] == pytest.approx(inline)
    return inline


@pytest.mark.realdata
def test_nordland_dev_block_hog_and_sad(nordland_dir):
    """Places 1000..1999, winter against summer, tolerance 1 (the expected HOG R@1 there is 0.50)."""
    refs, queries = nordland_block(nordland_dir, 1000, 1000)
    hog = recall_at_1(HOG().fit(refs).score_batch(queries))
    sad = recall_at_1(SAD().fit(refs).score_batch(queries))
    assert 0.47 <= hog <= 0.53, hog  # measured 0.500 (benchmarks/baselines_nordland.py)
    assert 0.09 <= sad <= 0.15, sad  # measured 0.118; the 0.22 sometimes quoted is the transposed figure (sad.py)
    assert 0.28 <= recall_at_1(SAD(mode="minmax").fit(refs).score_batch(queries)) <= 0.35  # measured 0.314


@pytest.fixture
def one_torch_thread():
    """CoHOG's match is many small products: intra-op threads only add stalls (see cohog.py)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.realdata
def test_nordland_cohog_sub_block(nordland_dir, one_torch_thread):
    """CoHOG costs ~0.5 s per query at N = 1000, so CI uses places 1000..1099 (full block: the benchmark).

    Measured on this sub-block: CoHOG 0.24, HOG 0.73 (full block: CoHOG 0.080, HOG 0.500) -- CoHOG's
    best-match-anywhere regions lose the layout HOG keeps; the corridor test shows the implementation
    reproduces VPR-Bench's own CoHOG.
    """
    refs, queries = nordland_block(nordland_dir, 1000, 100)
    r1 = recall_at_1(CoHOG().fit(refs).score_batch(queries))
    assert 0.18 <= r1 <= 0.32, r1


# -- real data: VPR-Bench's own similarity matrices on corridor ----------------------------------------
def corridor_images(root: Path, part: str) -> list[np.ndarray]:
    return [read_image(str(p)) for p in sorted((root / part).glob("*.jpg"))]


@pytest.mark.realdata
def test_corridor_cohog_reproduces_vprbench(corridor_dir, one_torch_thread):
    """VPR-Bench's precomputed CoHOG matrix (real skimage, real hog.pyx) against ours, 111 x 111.

    Measured: correlation 0.99983, largest difference 0.0028, same top-1 on 96% of the queries
    (the residue: JPEG decoding, hog.pyx's bin-7 quirk at 360 degrees, float32 here against float64).
    """
    refs, queries = corridor_images(corridor_dir, "reference"), corridor_images(corridor_dir, "query")
    published = np.load(corridor_dir / "precomputed" / "CoHOG.npy")
    S = CoHOG().fit(refs).score_batch(queries)
    assert S.shape == published.shape == (111, 111)
    assert np.abs(S - published).max() < 0.01
    assert np.corrcoef(S.ravel(), published.ravel())[0, 1] > 0.999
    assert np.mean(S.argmax(axis=1) == published.argmax(axis=1)) >= 0.9


@pytest.mark.realdata
def test_corridor_hog_reproduces_vprbench(corridor_dir):
    """VPR-Bench's HOG saw the BGR frame: ``grayscale=False`` reproduces its matrix (corr 0.996)."""
    refs, queries = corridor_images(corridor_dir, "reference"), corridor_images(corridor_dir, "query")
    published = np.load(corridor_dir / "precomputed" / "HOG.npy")
    colour = HOG(grayscale=False).fit(refs).score_batch(queries)
    assert np.abs(colour - published).max() < 0.02
    assert np.corrcoef(colour.ravel(), published.ravel())[0, 1] > 0.99
    gray = HOG().fit(refs).score_batch(queries)  # the service default: close, not identical
    assert np.corrcoef(gray.ravel(), published.ravel())[0, 1] > 0.9
