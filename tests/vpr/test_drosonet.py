"""DrosoNet family: the maths of each step against straightforward reference code, the two inference
paths against each other, training, reproducibility and model files."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from service.vpr import _kernels
from service.vpr.artifacts import ModelFileError, load_technique, save_technique
from service.vpr.drosonet import DrosoEnsemble, TrainSchedule, projection_indices
from service.vpr.images import RegionLayout
from service.vpr.techniques import make_technique


def blob_images(n: int, seed: int = 0, size=(160, 120)) -> list[np.ndarray]:
    """n distinct smooth random images (BGR uint8)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        small = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
        out.append(cv2.resize(small, size, interpolation=cv2.INTER_CUBIC))
    return out


def noisy(images, seed=1, sigma=12.0):
    rng = np.random.default_rng(seed)
    return [np.clip(im + rng.normal(0, sigma, im.shape), 0, 255).astype(np.uint8) for im in images]


# -- H ---------------------------------------------------------------------------------------------
def test_projection_indices_are_reproducible_random_subsets():
    a = projection_indices(7, 3, 192, 205)
    b = projection_indices(7, 3, 192, 205)
    c = projection_indices(8, 3, 192, 205)
    assert a.shape == (3, 192, 205) and a.dtype == np.uint16
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    for col in a.reshape(-1, 205):
        assert np.all(np.diff(col.astype(int)) > 0)  # sorted, no repeats
    # roughly uniform use of the 2048 inputs
    counts = np.bincount(a.reshape(-1), minlength=2048)
    assert counts.min() > 0 and counts.max() < 3 * counts.mean()
    # nets differ from each other
    assert not np.array_equal(a[0], a[1])


def test_projection_indices_are_pinned():
    """The hash, not NumPy's generator, defines H: a model file stays valid across NumPy versions."""
    assert projection_indices(0, 1, 2, 5, input_dim=16).tolist() == [[[0, 1, 4, 7, 8], [2, 6, 8, 12, 15]]]


# -- one net, step by step ---------------------------------------------------------------------------
def reference_logits(ens: DrosoEnsemble, x: np.ndarray) -> np.ndarray:
    """Fig. 3.1 written out with dense matrices, one net at a time (float64)."""
    out = []
    for t in range(ens.n_nets):
        h = np.zeros((2048, ens.hidden))
        for j in range(ens.hidden):
            h[ens.idx[t, j].astype(int), j] = 1
        xr = x[ens.region_of_net[t]].astype(np.float64)
        if ens.centering:
            xr = xr - ens.mu[ens.region_of_net[t]].astype(np.float64)
        f = xr @ h
        thr = np.sort(f)[-ens.n_active]
        o = (f >= thr).astype(np.float64)
        w = ens.wq[t].astype(np.float64) * ens.scale[t]
        out.append(o @ w)
    return np.array(out)


@pytest.fixture(scope="module")
def trained_region_ensemble():
    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (30, 3, 2048), dtype=np.uint8)
    ens = DrosoEnsemble(np.array([0, 0, 1, 2, 2]), n_slots=3, hidden=64, fan_in=205, seed=3, centering=True)
    ens.fit(x, TrainSchedule(epochs=20, lr=1e-2, batch_size=8))
    return ens, x


def test_logits_match_dense_reference(trained_region_ensemble):
    ens, x = trained_region_ensemble
    for q in range(3):
        np.testing.assert_allclose(ens.logits(x[q]), reference_logits(ens, x[q]), rtol=1e-5, atol=1e-4)


def test_single_and_batch_paths_are_bit_identical(trained_region_ensemble):
    ens, x = trained_region_ensemble
    batch = ens.logits_batch(x)
    single = np.stack([ens.logits(xq) for xq in x])
    assert np.array_equal(batch, single)


def test_binarize_keeps_ties():
    f = np.array([[5, 5, 5, 1, 0, 5]], dtype=np.float32)
    out = _kernels.binarize(f, 2, np.empty((1, 6), np.uint8))
    assert out.tolist() == [[1, 1, 1, 0, 0, 1]]  # every value >= the 2nd largest


def test_training_learns_the_references(trained_region_ensemble):
    ens, x = trained_region_ensemble
    assert ens.loss_history[-1] < 0.5 * ens.loss_history[0]
    votes = ens.logits_batch(x).sum(axis=1)
    assert np.mean(votes.argmax(axis=1) == np.arange(len(x))) == 1.0


def test_training_is_reproducible_from_the_seed():
    rng = np.random.default_rng(1)
    x = rng.integers(0, 256, (12, 1, 2048), dtype=np.uint8)
    a = DrosoEnsemble([0, 0], 1, hidden=32, seed=5).fit(x, TrainSchedule(epochs=5))
    b = DrosoEnsemble([0, 0], 1, hidden=32, seed=5).fit(x, TrainSchedule(epochs=5))
    c = DrosoEnsemble([0, 0], 1, hidden=32, seed=6).fit(x, TrainSchedule(epochs=5))
    assert np.array_equal(a.wq, b.wq) and np.array_equal(a.scale, b.scale)
    assert not np.array_equal(a.wq, c.wq)


@pytest.mark.parametrize("batch_size", [None, 8])
def test_training_a_slice_of_the_nets_gives_their_rows_of_the_full_training(batch_size):
    """What lets a cluster split one map's training into per-net tasks (the Ray executor)."""
    rng = np.random.default_rng(4)
    x = rng.integers(0, 256, (30, 3, 2048), dtype=np.uint8)
    schedule = TrainSchedule(epochs=4, lr=1e-2, batch_size=batch_size)
    ens = DrosoEnsemble([0, 0, 1, 1, 2, 2], 3, hidden=32, seed=9)
    full = ens.train_weights(x, schedule)
    parts = [ens.train_weights(x, schedule, nets=nets) for nets in ([0, 1], [2], [3, 4, 5])]
    assert np.array_equal(np.concatenate(parts), full)
    merged = DrosoEnsemble([0, 0, 1, 1, 2, 2], 3, hidden=32, seed=9)
    merged.set_weights(np.concatenate(parts))
    fitted = DrosoEnsemble([0, 0, 1, 1, 2, 2], 3, hidden=32, seed=9).fit(x, schedule)
    assert np.array_equal(merged.wq, fitted.wq) and np.array_equal(merged.scale, fitted.scale)


def test_training_rejects_bad_net_slices_and_weights():
    x = np.zeros((4, 1, 2048), dtype=np.uint8)
    ens = DrosoEnsemble([0, 0], 1, hidden=32)
    for nets in ([], [2], [-1], [[0]]):
        with pytest.raises(ValueError, match="net indices"):
            ens.train_weights(x, TrainSchedule(epochs=1), nets=nets)
    with pytest.raises(ValueError, match="threads"):
        ens.train_weights(x, TrainSchedule(epochs=1), threads=0)
    with pytest.raises(ValueError, match=r"weights must be \(2, 32"):
        ens.set_weights(np.zeros((1, 32, 4), np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        ens.set_weights(np.full((2, 32, 4), np.nan, np.float32))


def test_int8_weights_keep_the_float_ranking():
    rng = np.random.default_rng(2)
    x = rng.integers(0, 256, (40, 1, 2048), dtype=np.uint8)
    fl = DrosoEnsemble([0, 0, 0], 1, seed=1, quantize=False).fit(x, TrainSchedule(epochs=30, batch_size=8))
    q8 = DrosoEnsemble([0, 0, 0], 1, seed=1, quantize=True)
    q8._set_weights(fl.w)
    assert q8.wq.dtype == np.int8
    lf, lq = fl.logits_batch(x), q8.logits_batch(x)
    assert np.array_equal(lf.argmax(axis=2), lq.argmax(axis=2))
    assert np.corrcoef(lf.ravel(), lq.ravel())[0, 1] > 0.999


def test_schedule_validation():
    with pytest.raises(ValueError):
        TrainSchedule(epochs=0)
    with pytest.raises(ValueError):
        TrainSchedule(lr=-1)
    with pytest.raises(ValueError):
        TrainSchedule(batch_size=0)


def test_ensemble_rejects_wrong_inputs(trained_region_ensemble):
    ens, x = trained_region_ensemble
    with pytest.raises(ValueError, match="uint8"):
        ens.logits(x[0].astype(np.float32))
    with pytest.raises(ValueError):
        ens.logits(x[0, :2])
    with pytest.raises(ValueError):
        ens.logits_batch(x[0])


# -- votes ---------------------------------------------------------------------------------------------
def softmax(z):
    e = np.exp(z - z.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def test_topk_vote_is_eq_4_3_and_4_4():
    rng = np.random.default_rng(3)
    logits = rng.normal(size=(7, 50)).astype(np.float32)
    logits[2, :5] = 3.0  # a tie at the top: Eq. 4.3 keeps every value >= top_K
    k = 4
    s = softmax(logits.astype(np.float64))
    expected = np.zeros(50)
    for row in s:
        kth = np.sort(row)[-k]
        expected += np.where(row >= kth, row, 0.0)
    got = _kernels.topk_vote(s.astype(np.float32), k, np.empty(50))
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    batch = _kernels.topk_vote_batch(np.stack([s, s[::-1]]).astype(np.float32), k, np.empty((2, 50)))
    np.testing.assert_allclose(batch[0], expected, rtol=1e-6)


def test_window_vote_is_eq_3_1_to_3_5():
    rng = np.random.default_rng(4)
    logits = rng.normal(size=(5, 40)).astype(np.float32)
    r = 6
    s = softmax(logits.astype(np.float64))
    expected = np.zeros(40)
    for row in s:
        p = int(row.argmax())
        lo, hi = max(0, p - r), min(39, p + r)
        v = np.zeros(40)
        v[lo:hi + 1] = row[lo:hi + 1]
        expected += v
    np.testing.assert_allclose(_kernels.window_vote(s.astype(np.float32), r, np.empty(40)), expected, rtol=1e-6)


def test_kth_largest_counts_ties_and_handles_negatives():
    keys = np.array([-7, 3, 3, 3, -2, 9, 0], dtype=np.int16)
    assert [_kernels._kth_largest_i16(keys, k) for k in range(1, 8)] == [9, 3, 3, 3, 0, -2, -7]
    rng = np.random.default_rng(8)
    for _ in range(20):
        a = rng.integers(-30000, 30000, 500).astype(np.int32)
        k = int(rng.integers(1, 501))
        assert _kernels._kth_largest_i32(a, k) == np.sort(a)[-k]
    gmax, cand = np.empty(_kernels._GROUPS, np.int16), np.empty(4000, np.int32)
    for trial in range(200):  # the vote's candidates: a superset of the top k, ties and all
        n = int(rng.integers(2 * _kernels._GROUPS, 4000))
        a = rng.integers(-50, 50 if trial % 2 else 30000, n).astype(np.int16)
        if trial % 5 == 0:
            a[:] = 7  # all equal
        k = int(rng.integers(1, _kernels._GROUPS // 4 + 1))
        c = _kernels._top_candidates(a, k, gmax, cand)
        thr = np.sort(a)[-k]
        assert set(np.flatnonzero(a >= thr)) <= set(cand[:c].tolist()), (n, k)
        assert np.all(a[cand[:c]] >= np.sort(gmax)[-k]) and len(set(cand[:c].tolist())) == c


def test_own_exp_is_accurate():
    x = np.linspace(-100, 0, 20001).astype(np.float32)
    got = _kernels.exp_below(x, np.float32(0.0), np.empty_like(x)).astype(np.float64)
    want = np.exp(np.maximum(x.astype(np.float64), -87.0))
    assert np.max(np.abs(got - want) / want) < 3e-7


def dense_region_votes(ens, x, k):
    """Eq. 4.3-4.4 in float64 from the reference logits: softmax per net, keep values >= its top-K."""
    votes = np.zeros(ens.n_places)
    for row in reference_logits(ens, x):
        s = np.exp(row - row.max())
        s /= s.sum()
        votes += np.where(s >= np.sort(s)[-k], s, 0.0)
    return votes


def test_fused_int8_vote_is_eq_4_3_and_4_4_and_batch_equals_single():
    rng = np.random.default_rng(6)
    x = rng.integers(0, 256, (40, 4, 2048), dtype=np.uint8)
    ens = DrosoEnsemble(np.repeat(np.arange(4), 2), n_slots=4, hidden=64, seed=2).fit(
        x, TrainSchedule(epochs=10, lr=1e-2))
    single = np.stack([ens.topk_votes(xq, 5) for xq in x[:6]])
    for q in range(6):
        np.testing.assert_allclose(single[q], dense_region_votes(ens, x[q], 5), rtol=2e-6, atol=1e-9)
    assert np.array_equal(ens.topk_votes_batch(x[:6], 5), single)
    assert np.array_equal(ens.int_logits_batch(x[:6]).numpy() * ens.scale[None, :, None], ens.logits_batch(x[:6]))
    fl = DrosoEnsemble([0, 0], 1, quantize=False).fit(x[:, :1], TrainSchedule(epochs=2))
    with pytest.raises(RuntimeError, match="quantised"):
        fl.topk_votes(x[0, :1], 5)


@pytest.mark.parametrize("size", [(640, 480), (1280, 720), (300, 200), (257, 129), (1921, 1081)])
def test_mosaic_is_opencvs_area_shrink_in_integers(size):
    from service.vpr.images import mosaic

    rng = np.random.default_rng(size[0])
    for image in (rng.integers(0, 256, size[::-1], dtype=np.uint8),
                  cv2.resize(rng.integers(0, 256, (9, 13), dtype=np.uint8), size, interpolation=cv2.INTER_CUBIC)):
        got = mosaic(image).astype(int)
        want = cv2.resize(image, (256, 128), interpolation=cv2.INTER_AREA).astype(int)
        assert np.abs(got - want).max() <= 1 and np.mean(got != want) < 1e-3  # differ only at exact halves
    with pytest.raises(ValueError, match="area shrink"):
        _kernels.area_taps(10, 20)


def test_mosaic_of_small_or_colour_frames():
    from service.vpr.images import mosaic

    small = np.random.default_rng(1).integers(0, 256, (32, 64), dtype=np.uint8)
    assert np.array_equal(mosaic(small), cv2.resize(small, (256, 128), interpolation=cv2.INTER_LINEAR))
    colour = np.random.default_rng(2).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    assert np.array_equal(mosaic(colour), mosaic(cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)))


# -- regions ---------------------------------------------------------------------------------------------
def test_regions_equal_per_cell_area_resize():
    """The mosaic shortcut equals cropping each cell at full resolution and area-resizing it."""
    rng = np.random.default_rng(5)
    image = cv2.resize(rng.integers(0, 256, (30, 40), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_CUBIC)
    layout = RegionLayout()
    got = layout.regions(image).reshape(41, 32, 64).astype(int)
    p = 0
    for rows, cols in layout.grids:
        h, w = 480 // rows, 640 // cols
        for r in range(rows):
            for c in range(cols):
                cell = image[r * h:(r + 1) * h, c * w:(c + 1) * w]
                want = cv2.resize(cell, (64, 32), interpolation=cv2.INTER_AREA).astype(int)
                assert np.abs(got[p] - want).max() <= 1, (rows, cols, r, c)
                p += 1
    assert p == 41


def test_region_layout_rejects_bad_grids():
    with pytest.raises(ValueError):
        RegionLayout(((3, 1),))


# -- techniques and model files ----------------------------------------------------------------------------
FAST = dict(epochs=15, lr=1e-2, batch_size=16)


@pytest.mark.parametrize("name", ["drosonet", "voting", "region_drosonet", "flynet"])
def test_technique_fits_scores_and_round_trips(name, tmp_path):
    refs = blob_images(24)
    queries = noisy(refs)
    extra = {"n_nets": 4} if name == "voting" else {}
    tech = make_technique(name, seed=2, **FAST, **extra).fit(refs)
    scores = tech.score_batch(queries)
    assert scores.shape == (24, 24) and scores.dtype == np.float32
    assert np.mean(scores.argmax(axis=1) == np.arange(24)) >= 0.5
    np.testing.assert_array_equal(tech.score(queries[3]), scores[3])
    save_technique(tech, tmp_path / "m")
    manifest = json.loads((tmp_path / "m.json").read_text())
    assert manifest["technique"] == name and manifest["n_places"] == 24
    loaded = load_technique(tmp_path / "m", expect_technique=name, expect_n_places=24)
    np.testing.assert_array_equal(loaded.score_batch(queries), scores)


def test_region_drosonet_thesis_parameters_build_the_thesis_network():
    from service.vpr.techniques.droso import RegionDrosoNet

    tech = make_technique("region_drosonet", **RegionDrosoNet.THESIS_PARAMS)
    assert tech.n_nets == 82 and tech.layout.n_regions == 41 and tech.top_k == 20  # Eq. 4.5, Z = 2
    assert tech.ensemble.hidden == 192 and tech.ensemble.fan_in == 205 and tech.ensemble.n_active == 96
    assert tech.schedule == TrainSchedule.thesis() and tech.vote_temperature == 1.0


def test_region_drosonet_vote_temperature_divides_the_logits():
    """T < 1 sharpens each net's softmax: the float path and the fused int8 path both apply it, and
    at T = 1 the vote is the thesis's plain softmax. N = 40 places and K = 5, so the top-K cut keeps
    a part of each net's softmax (with K >= N the cut would keep everything and never meet T)."""
    refs = blob_images(40)
    queries = noisy(refs)
    for quantize in (True, False):
        a = make_technique("region_drosonet", seed=3, quantize=quantize, vote="softmax", vote_temperature=1.0, top_k=5,
                           **FAST).fit(refs)
        b = make_technique("region_drosonet", seed=3, quantize=quantize, vote="softmax", vote_temperature=0.5, top_k=5,
                           **FAST).fit(refs)
        sa, sb = a.score_batch(queries), b.score_batch(queries)
        assert not np.allclose(sa, sb)
        np.testing.assert_allclose(b.score(queries[2]), sb[2], rtol=1e-6)
        # by hand: the same nets' logits, divided by T, then the top-K vote
        for tech, temp, got in ((a, 1.0, sa), (b, 0.5, sb)):
            logits = tech.ensemble.logits(tech.encode_batch(queries[:1])[0]).astype(np.float64)
            expect = np.zeros(40)
            for row in logits:
                e = np.exp((row - row.max()) / temp)
                p = e / e.sum()
                expect += np.where(row >= np.sort(row)[-5], p, 0.0)
            assert (expect > 0).sum() < 40  # the cut met the softmax
            np.testing.assert_allclose(got[0], expect, rtol=2e-4, atol=1e-6)
    with pytest.raises(ValueError):
        make_technique("region_drosonet", vote_temperature=0.0)


@pytest.fixture(scope="module")
def saved_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "sad_like"
    tech = make_technique("drosonet", seed=1, **FAST).fit(blob_images(10))
    save_technique(tech, path)
    return path


def test_model_file_for_another_technique_is_rejected(saved_model):
    with pytest.raises(ModelFileError, match="is a 'drosonet' model, expected 'region_drosonet'"):
        load_technique(saved_model, expect_technique="region_drosonet")


def test_model_file_for_another_n_is_rejected(saved_model):
    with pytest.raises(ModelFileError, match="N=10 places, expected N=11"):
        load_technique(saved_model, expect_n_places=11)


def test_corrupt_model_file_is_rejected(saved_model, tmp_path):
    blob = bytearray(saved_model.with_name(saved_model.name + ".safetensors").read_bytes())
    blob[-10] ^= 0xFF
    target = tmp_path / "m"
    (tmp_path / "m.safetensors").write_bytes(bytes(blob))
    (tmp_path / "m.json").write_text(saved_model.with_name(saved_model.name + ".json").read_text())
    with pytest.raises(ModelFileError, match="checksum mismatch"):
        load_technique(target)


def test_truncated_model_file_is_rejected(saved_model, tmp_path):
    blob = saved_model.with_name(saved_model.name + ".safetensors").read_bytes()
    (tmp_path / "m.safetensors").write_bytes(blob[: len(blob) // 2])
    (tmp_path / "m.json").write_text(saved_model.with_name(saved_model.name + ".json").read_text())
    with pytest.raises(ModelFileError, match="truncated"):
        load_technique(tmp_path / "m")


def test_garbage_manifest_is_rejected(tmp_path):
    (tmp_path / "m.json").write_text("{not json")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        load_technique(tmp_path / "m")
    (tmp_path / "m.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ModelFileError, match="not a vprloc technique manifest"):
        load_technique(tmp_path / "m")
    with pytest.raises(ModelFileError, match="no such model manifest"):
        load_technique(tmp_path / "absent")


def test_tampered_manifest_arrays_are_rejected(saved_model, tmp_path):
    """A manifest edited to claim another N cannot smuggle in arrays of the wrong shape."""
    manifest = json.loads(saved_model.with_name(saved_model.name + ".json").read_text())
    manifest["n_places"] = 12
    (tmp_path / "m.json").write_text(json.dumps(manifest))
    (tmp_path / "m.safetensors").write_bytes(saved_model.with_name(saved_model.name + ".safetensors").read_bytes())
    with pytest.raises(ModelFileError, match="cannot rebuild"):
        load_technique(tmp_path / "m")


def test_scoring_before_fit_fails_clearly():
    from service.vpr.techniques import NotFittedError

    with pytest.raises(NotFittedError):
        make_technique("drosonet").score(blob_images(1)[0])
