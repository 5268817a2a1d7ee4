"""Models store and map registry: round trip, rejections, crash safety, recovery, LRU, swaps."""
from __future__ import annotations

import fcntl
import json
import multiprocessing
import os
import re
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.store import (
    InvalidParameters,
    InvalidUpload,
    MapNotFound,
    MapRegistry,
    ModelsStore,
    VersionConflict,
    VersionNotFound,
    VersionNotReady,
)
from service.vpr.artifacts import ModelFileError
from service.vpr.datasets import synthetic_route
from service.vpr.images import decode_image

FAST_DROSO = {"epochs": 5, "lr": 1e-2, "batch_size": 16}
CHEAP = ("sad",)  # milliseconds to fit: for tests that need a ready version, not a good one


def _encode(images: list[np.ndarray]) -> list[tuple[str, bytes]]:
    """PNG files, every third one a JPEG, named like a traversal folder's files."""
    out = []
    for i, im in enumerate(images):
        ext = ".jpg" if i % 3 == 2 else ".png"
        ok, buf = cv2.imencode(ext, im)
        assert ok
        out.append((f"frame-{i:04d}{ext}", buf.tobytes()))
    return out


@pytest.fixture(scope="module")
def route() -> tuple[list[np.ndarray], list[np.ndarray]]:
    return synthetic_route(12, seed=0)


@pytest.fixture(scope="module")
def upload(route) -> list[tuple[str, bytes]]:
    return _encode(route[0])


@pytest.fixture(scope="module")
def other_upload() -> list[tuple[str, bytes]]:
    """Another street with the same number of places."""
    return _encode(synthetic_route(12, seed=1)[0])


@pytest.fixture
def store(tmp_path: Path) -> ModelsStore:
    return ModelsStore(tmp_path / "store")


def _ready(store: ModelsStore, name: str, upload, techniques=CHEAP) -> int:
    version = store.create_version(name, upload).version
    store.train_version(name, version, techniques=techniques)
    return version


def _stored_anything(store: ModelsStore) -> list[Path]:
    """Every file or folder under maps/ and tmp/ (locks/ may hold lock files)."""
    return [p for sub in ("maps", "tmp") for p in (store.root / sub).rglob("*")]


def _set_status(store: ModelsStore, name: str, version: int, status: str) -> None:
    path = store.root / "maps" / name / f"v{version}" / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["status"] = status
    path.write_text(json.dumps(manifest))


def _flip_byte(path: Path, offset: int = -100) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


# ------------------------------------------------------------------------- round trip

def test_create_train_load_round_trip(store, upload, route):
    info = store.create_version("street", upload)
    assert (info.map, info.version, info.status, info.n_places) == ("street", 1, "created", 12)
    vdir = store.root / "maps" / "street" / "v1"
    stored = sorted((vdir / "references").iterdir())
    assert [p.name for p in stored[:3]] == ["000000.png", "000001.png", "000002.jpg"]
    assert [p.read_bytes() for p in stored] == [data for _, data in upload]  # original bytes, route order
    assert json.loads((vdir / "places.json").read_text()) == {"names": [name for name, _ in upload]}
    assert not (vdir / "artifacts").exists()

    reports: list[tuple[float, str, str]] = []
    techniques = ("region_drosonet", "hog", "sad", "cohog")
    info = store.train_version(
        "street", 1, techniques=techniques, params={"region_drosonet": FAST_DROSO},
        progress=lambda f, stage, msg: reports.append((f, stage, msg)),
    )
    assert info.status == "ready" and info.error is None and info.ready_at
    fractions = [f for f, _, _ in reports]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert {s for _, s, _ in reports} >= {"references", "commit", "ready"} | {f"fit:{t}" for t in techniques}

    manifest = json.loads((vdir / "manifest.json").read_text())
    assert manifest["status"] == "ready" and manifest["n_places"] == 12
    assert set(manifest["techniques"]) == set(techniques)
    assert manifest["techniques"]["region_drosonet"]["params"]["epochs"] == 5
    assert sorted(p.name for p in (vdir / "artifacts").iterdir()) == sorted(
        f"{t}.{ext}" for t in techniques for ext in ("json", "safetensors")
    )
    assert not [p for p in vdir.iterdir() if p.name.startswith("artifacts.tmp")]
    assert store.verify("street", 1) == []
    assert store.version_info("street").version == 1
    assert store.place_names("street", 1) == [name for name, _ in upload]
    decoded = store.load_references("street", 1)
    assert all(np.array_equal(a, decode_image(d)) for a, (_, d) in zip(decoded, upload, strict=True))

    loaded = MapRegistry(store).get("street")
    assert (loaded.map, loaded.version, loaded.n_places) == ("street", 1, 12)
    assert set(loaded.techniques) == set(techniques) and loaded.nbytes > 0
    refs = route[0]
    for name in ("hog", "sad"):  # a reference is its own best match
        assert list(loaded.techniques[name].score_batch(refs).argmax(axis=1)) == list(range(12))
    sim = loaded.techniques["region_drosonet"].score(refs[0])
    assert sim.shape == (12,) and np.isfinite(sim).all()


def test_custom_place_names_and_description(store, upload):
    names = [f"place {i}" for i in range(12)]
    info = store.create_version("street", upload, place_names=names, description="dusk run")
    assert store.place_names("street", info.version) == names
    assert store.version_info("street", info.version).description == "dusk run"


# ------------------------------------------------------------------------- rejections

def _truncated(upload):
    name, data = upload[4]
    return upload[:4] + [(name, data[: len(data) // 3])] + upload[5:]


@pytest.mark.parametrize(
    "case, make, needle",
    [
        ("upper-case name", lambda u: ("Street", u, None), "invalid map name"),
        ("path name", lambda u: ("../evil", u, None), "invalid map name"),
        ("empty name", lambda u: ("", u, None), "invalid map name"),
        ("long name", lambda u: ("a" * 65, u, None), "invalid map name"),
        ("truncated image", lambda u: ("street", _truncated(u), None), "frame-0004.png"),
        ("garbage image", lambda u: ("street", u[:3] + [("x.png", b"\x89PNG\r\n\x1a\n" + b"\0" * 200)], None), "x.png"),
        ("empty file", lambda u: ("street", u[:5] + [("empty.png", b"")] + u[5:], None), "empty.png"),
        ("not an image", lambda u: ("street", u + [("notes.txt", b"hello, world")], None), "notes.txt"),
        ("one image", lambda u: ("street", u[:1], None), "at least 2"),
        ("no images", lambda u: ("street", [], None), "at least 2"),
        ("too few names", lambda u: ("street", u, ["a"] * 11), "11 place names for 12 images"),
        ("duplicate names", lambda u: ("street", u, [f"p{i}" for i in range(11)] + ["p3"]), "unique"),
        ("blank name", lambda u: ("street", u, [f"p{i}" for i in range(11)] + [" "]), "place name 11"),
    ],
)
def test_rejected_uploads_store_nothing(store, upload, case, make, needle):
    name, images, place_names = make(upload)
    with pytest.raises(InvalidUpload, match=re.escape(needle)):
        store.create_version(name, images, place_names=place_names)
    assert _stored_anything(store) == []
    assert store.list_maps() == []


def test_duplicate_file_names_are_refused_as_place_names(store, upload):
    with pytest.raises(InvalidUpload, match="unique"):
        store.create_version("street", upload[:2] + [(upload[0][0], upload[2][1])])
    assert _stored_anything(store) == []


# ------------------------------------------------------------------------- training failures

def test_cancel_from_progress_leaves_cancelled_version_without_artifacts(store, upload):
    store.create_version("street", upload)

    class Cancelled(Exception):
        pass

    def progress(fraction, stage, message):
        if stage == "fit:hog":
            raise Cancelled("operator asked")

    with pytest.raises(Cancelled):
        store.train_version("street", 1, techniques=("sad", "hog", "cohog"), progress=progress)
    info = store.version_info("street", 1)
    assert info.status == "cancelled" and info.error == "operator asked" and info.techniques == {}
    vdir = info.path
    assert not (vdir / "artifacts").exists()
    assert not [p for p in vdir.iterdir() if p.name.startswith(("artifacts.tmp", ".manifest"))]
    with pytest.raises(VersionNotReady, match="no ready version"):
        store.version_info("street")

    # a failed version can be trained again
    assert store.train_version("street", 1, techniques=CHEAP).status == "ready"
    assert store.verify("street", 1) == []


def test_crash_while_saving_is_recorded_as_failed(store, upload, monkeypatch):
    import service.store.models_store as ms

    store.create_version("street", upload)
    real_save = ms.save_technique

    def save_then_crash(tech, path):
        if tech.name == "hog":
            raise OSError(28, "No space left on device")
        return real_save(tech, path)

    monkeypatch.setattr(ms, "save_technique", save_then_crash)
    with pytest.raises(OSError):
        store.train_version("street", 1, techniques=("sad", "hog"))
    info = store.version_info("street", 1)
    assert info.status == "failed" and "No space left" in info.error and not info.error.startswith("cancelled")
    assert not (info.path / "artifacts").exists()
    assert not [p for p in info.path.iterdir() if p.name.startswith("artifacts.tmp")]


def test_training_refusals(store, upload):
    store.create_version("street", upload)
    with pytest.raises(InvalidParameters, match="unknown technique"):
        store.train_version("street", 1, techniques=("sad", "nope"))
    with pytest.raises(InvalidParameters, match="not being trained"):
        store.train_version("street", 1, techniques=("sad",), params={"hog": {}})
    with pytest.raises(InvalidParameters, match=r"sad: unknown parameter\(s\) no_such_option"):
        store.train_version("street", 1, techniques=("sad",), params={"sad": {"no_such_option": 1}})
    assert store.version_info("street", 1).status == "created"  # refused before anything changed
    with pytest.raises(VersionNotFound):
        store.train_version("street", 7, techniques=CHEAP)
    with pytest.raises(MapNotFound):
        store.train_version("avenue", 1, techniques=CHEAP)

    fd = os.open(store.root / "maps" / "street" / "v1" / ".lock", os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)  # another process is training it
    try:
        with pytest.raises(VersionConflict, match="being trained"):
            store.train_version("street", 1, techniques=CHEAP)
        with pytest.raises(VersionConflict, match="being trained"):
            store.delete_version("street", 1)
    finally:
        os.close(fd)
    store.train_version("street", 1, techniques=CHEAP)
    with pytest.raises(VersionConflict, match="immutable"):
        store.train_version("street", 1, techniques=CHEAP)


# ------------------------------------------------------------------------- recovery

def test_recover_marks_orphaned_training_failed_and_removes_strays(store, upload):
    _ready(store, "street", upload)
    store.create_version("street", upload)  # v2: left "training" by a process that died
    _set_status(store, "street", 2, "training")
    v2 = store.root / "maps" / "street" / "v2"
    (v2 / "artifacts.tmp-4242-deadbeef").mkdir()
    (v2 / "artifacts.tmp-4242-deadbeef" / "sad.safetensors").write_bytes(b"half")
    (v2 / "artifacts").mkdir()  # published, but the manifest never said ready
    (v2 / ".manifest.json.4242.abcd.tmp").write_text("{")
    dead_staging = store.root / "tmp" / "create-street-4242-cafe"
    dead_staging.mkdir()
    (dead_staging / "references").mkdir()

    store.create_version("street", upload)  # v3: training right now in another process
    _set_status(store, "street", 3, "training")
    fd = os.open(store.root / "maps" / "street" / "v3" / ".lock", os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        report = store.recover()
    finally:
        os.close(fd)

    assert report.failed == [("street", 2)]
    info = store.version_info("street", 2)
    assert info.status == "failed" and "interrupted" in info.error
    assert sorted(p.name for p in v2.iterdir()) == [".lock", "manifest.json", "places.json", "references"]
    assert not dead_staging.exists()
    assert store.version_info("street", 3).status == "training"  # its trainer is alive
    assert store.version_info("street", 1).status == "ready" and store.verify("street", 1) == []
    assert store.recover().failed == [("street", 3)]  # now its lock is free: the trainer "died"


# ------------------------------------------------------------------------- listing, deleting, verifying

def test_listing_deleting_and_version_numbers_never_reused(store, upload):
    with pytest.raises(MapNotFound):
        store.versions("street")
    _ready(store, "street", upload)
    store.create_version("street", upload)
    store.create_version("avenue", upload)
    assert store.list_maps() == ["avenue", "street"]
    assert [v.version for v in store.versions("street")] == [1, 2]
    assert store.version_info("street").version == 1  # the latest *ready* one
    with pytest.raises(VersionNotReady, match="v1, created"):
        store.version_info("avenue")

    store.delete_version("street", 2)
    assert store.create_version("street", upload).version == 3
    store.delete_map("street")
    assert store.list_maps() == ["avenue"]
    with pytest.raises(MapNotFound):
        store.version_info("street")
    assert store.create_version("street", upload).version == 4
    with pytest.raises(MapNotFound, match="invalid map name"):
        store.versions("../etc")


def test_verify_reports_corruption(store, upload):
    _ready(store, "street", upload, techniques=("sad", "hog"))
    vdir = store.root / "maps" / "street" / "v1"
    _flip_byte(vdir / "artifacts" / "hog.safetensors")
    _flip_byte(vdir / "references" / "000003.png", offset=40)
    problems = store.verify("street", 1)
    assert any("hog: checksum mismatch" in p for p in problems)
    assert any("references_sha256" in p for p in problems)
    assert not any(p.startswith("sad") for p in problems)
    with pytest.raises(ModelFileError, match="checksum"):
        store.load_artifact("street", 1, "hog")


def test_concurrent_creators_get_distinct_versions(store, upload):
    results: list[int] = []
    errors: list[BaseException] = []

    def create() -> None:
        try:
            results.append(store.create_version("street", upload[:3]).version)
        except BaseException as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=create) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and sorted(results) == list(range(1, 9))
    assert all(v.status == "created" and v.n_places == 3 for v in store.versions("street"))
    assert list((store.root / "tmp").iterdir()) == []


def _create_in_process(root: str, upload, n: int) -> list[int]:
    store = ModelsStore(root)
    return [store.create_version("street", upload).version for _ in range(n)]


def test_concurrent_creator_processes_get_distinct_versions(store, upload):
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(2) as pool:
        runs = pool.starmap(_create_in_process, [(str(store.root), upload[:2], 3)] * 2)
    assert sorted(v for run in runs for v in run) == list(range(1, 7))


# ------------------------------------------------------------------------- registry

def test_registry_lru_eviction(store, upload, route):
    for name in ("a", "b", "c"):
        _ready(store, name, upload)
    registry = MapRegistry(store, capacity=2)
    a = registry.get("a")
    b = registry.get("b")
    assert registry.get("a") is a  # cached, and now the most recently used
    registry.get("c")  # evicts b, the least recently used
    assert [(m.map, m.version) for m in registry.loaded()] == [("a", 1), ("c", 1)]
    assert registry.ready("a") and registry.ready("c") and not registry.ready("b")
    assert b.techniques["sad"].score(route[0][5]).argmax() == 5  # an evicted holder keeps working
    assert registry.get("b") is not b  # loaded again on demand
    with pytest.raises(MapNotFound):
        registry.get("nowhere")


def test_registry_swaps_to_new_version_while_old_one_is_in_use(store, upload, other_upload, route):
    _ready(store, "street", upload)
    registry = MapRegistry(store)
    old = registry.get("street")
    old_sad = old.techniques["sad"]
    _ready(store, "street", other_upload)
    assert registry.get("street") is old  # no swap before refresh
    new = registry.refresh("street")
    assert new.version == 2 and registry.get("street") is new and registry.current_version("street") == 2
    # the old LoadedMap is untouched: same version, same technique object, same answers
    assert old.version == 1 and old.techniques["sad"] is old_sad
    assert old_sad.score(route[0][7]).argmax() == 7
    assert registry.get("street", 1).version == 1  # an explicit version is still available
    assert registry.refresh("street") is new and registry.last_error("street") is None


def test_registry_keeps_old_version_when_newer_one_is_corrupt(store, upload, other_upload):
    _ready(store, "street", upload)
    registry = MapRegistry(store)
    old = registry.get("street")
    _ready(store, "street", other_upload)
    _flip_byte(store.root / "maps" / "street" / "v2" / "artifacts" / "sad.safetensors")
    assert registry.refresh("street") is old
    assert registry.get("street") is old and registry.ready("street")
    assert "v2" in registry.last_error("street") and "checksum" in registry.last_error("street")
    # a fresh registry (a restarted server) serves the newest version that loads
    fresh = MapRegistry(store)
    assert fresh.get("street").version == 1 and "v2" in fresh.last_error("street")
    with pytest.raises(ModelFileError):
        fresh.get("street", 2)


def test_registry_refuses_a_model_file_swapped_for_another_valid_one(store, upload, other_upload):
    _ready(store, "street", upload)
    _ready(store, "street", other_upload)
    for ext in ("safetensors", "json"):  # v1's valid model file put in place of v2's
        src = store.root / "maps" / "street" / "v1" / "artifacts" / f"sad.{ext}"
        (store.root / "maps" / "street" / "v2" / "artifacts" / f"sad.{ext}").write_bytes(src.read_bytes())
    registry = MapRegistry(store)
    assert registry.get("street").version == 1
    assert "does not match the checksum recorded" in registry.last_error("street")


def test_registry_loading_one_map_does_not_block_others(store, upload, monkeypatch):
    _ready(store, "slow", upload)
    _ready(store, "fast", upload)
    registry = MapRegistry(store)
    release = threading.Event()
    started = threading.Event()
    calls: list[str] = []
    real_load = store.load_artifact

    def load_artifact(map_name, version, technique):
        calls.append(map_name)
        if map_name == "slow":
            started.set()
            assert release.wait(10)
        return real_load(map_name, version, technique)

    monkeypatch.setattr(store, "load_artifact", load_artifact)
    got: list[object] = []
    slow_threads = [threading.Thread(target=lambda: got.append(registry.get("slow"))) for _ in range(3)]
    for t in slow_threads:
        t.start()
    assert started.wait(10)
    assert registry.get("fast").map == "fast"
    # while "slow" is still loading: its loads wait for `release`, alive only if "fast" did not wait for them
    assert all(t.is_alive() for t in slow_threads) and not release.is_set()
    assert not registry.ready("slow")
    release.set()
    for t in slow_threads:
        t.join(10)
    assert len(got) == 3 and all(g is got[0] for g in got)
    assert calls.count("slow") == 1  # three concurrent first requests, one load


def test_registry_explicit_versions_and_not_ready(store, upload):
    store.create_version("street", upload)
    registry = MapRegistry(store)
    with pytest.raises(VersionNotReady):
        registry.get("street")
    with pytest.raises(VersionNotReady):
        registry.get("street", 1)
    with pytest.raises(VersionNotFound):
        registry.get("street", 9)
    store.train_version("street", 1, techniques=CHEAP)
    assert registry.get("street", 1).version == 1
    assert not registry.ready("street")  # an explicit version is not the map's current one
    assert registry.get("street").version == 1 and registry.ready("street")
    store.delete_map("street")
    with pytest.raises(MapNotFound):
        registry.refresh("street")
    assert not registry.ready("street") and registry.loaded() == []
