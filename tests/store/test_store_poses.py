"""Places with poses: stored with the version (poses.json, checked by the manifest's checksum), read back
by the store and the registry, carried over by extensions; versions without poses load as before."""
from __future__ import annotations

import json

import numpy as np
import pytest

from service.api.schemas import VersionOut
from service.store import InvalidUpload, MapRegistry, ModelsStore, StoreError
from service.vpr.poses import Poses, read_poses_csv
from tests.support.recordings import read_images, write_recording


def along_x(n: int, start: float = 0.0, frame: str = "map", orientation: bool = False) -> Poses:
    x = start + 2.0 * np.arange(n)
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)) if orientation else None
    return Poses("xyz", np.stack([x, np.zeros(n), np.zeros(n)], axis=1), q, frame)


@pytest.fixture(scope="module")
def corridor():
    from tests.support import shared_data

    folder = shared_data("corridor", "reference")
    files = sorted(folder.iterdir())[:10]
    return [(p.name, p.read_bytes()) for p in files]


def test_a_version_keeps_its_places_poses(tmp_path, corridor):
    store = ModelsStore(tmp_path)
    info = store.create_version("corridor", corridor, poses=along_x(10, orientation=True))
    assert info.has_poses and info.poses == {"kind": "xyz", "frame_id": "map", "orientation": True,
                                             "sha256": info.poses["sha256"]}
    again = store.version_info("corridor", info.version)
    assert again.poses == info.poses
    back = store.place_poses("corridor", info.version)
    np.testing.assert_array_equal(back.position, along_x(10).position)
    assert store.verify("corridor", info.version) == []
    shown = VersionOut.of(again).model_dump()
    assert shown["has_poses"] is True and shown["poses"] == {"kind": "xyz", "frame_id": "map", "orientation": True}


def test_a_version_without_poses_has_no_file_no_record_and_loads(tmp_path, corridor):
    store = ModelsStore(tmp_path)
    info = store.create_version("corridor", corridor)
    manifest = json.loads((info.path / "manifest.json").read_text())
    assert "poses" not in manifest and not (info.path / "poses.json").exists()
    assert store.place_poses("corridor", info.version) is None and not info.has_poses
    assert VersionOut.of(info).model_dump()["has_poses"] is False
    store.train_version("corridor", info.version, techniques=("sad",))
    loaded = MapRegistry(store).get("corridor")
    assert loaded.poses is None and loaded.pose(0) is None


def test_the_registry_hands_out_each_places_pose(tmp_path, corridor):
    store = ModelsStore(tmp_path)
    info = store.create_version("corridor", corridor, poses=along_x(10))
    store.train_version("corridor", info.version, techniques=("sad",))
    loaded = MapRegistry(store).get("corridor")
    assert loaded.pose(3) == {"frame_id": "map", "position": {"x": 6.0, "y": 0.0, "z": 0.0}}
    assert loaded.pose(10) is None and loaded.pose(-1) is None


def test_a_wrong_number_of_poses_stores_nothing(tmp_path, corridor):
    store = ModelsStore(tmp_path)
    with pytest.raises(InvalidUpload, match="9 poses for 10 images"):
        store.create_version("corridor", corridor, poses=along_x(9))
    assert store.list_maps() == [] and list((tmp_path / "tmp").iterdir()) == []


def test_damaged_or_swapped_poses_are_refused(tmp_path, corridor):
    store = ModelsStore(tmp_path)
    info = store.create_version("corridor", corridor, poses=along_x(10))
    store.train_version("corridor", info.version, techniques=("sad",))
    path = info.path / "poses.json"
    path.write_text(json.dumps(along_x(10, start=5.0).to_json()))  # valid poses, but not these places'
    with pytest.raises(StoreError, match="poses.json: does not match the checksum"):
        store.place_poses("corridor", info.version)
    assert any("poses.json" in p for p in store.verify("corridor", info.version))
    with pytest.raises(StoreError, match="checksum"):
        MapRegistry(store).get("corridor")
    path.unlink()
    with pytest.raises(StoreError, match="records poses but they cannot be read"):
        store.place_poses("corridor", info.version)


def test_extending_a_map_with_poses_needs_the_new_places_poses(tmp_path, corridor):
    store = ModelsStore(tmp_path)
    base = store.create_version("corridor", corridor[:6], poses=along_x(6)).version
    store.train_version("corridor", base, techniques=("sad",))
    with pytest.raises(InvalidUpload, match="v1's places have poses: give the new places' poses too"):
        store.extend_version("corridor", corridor[6:])
    with pytest.raises(InvalidUpload, match="do not fit v1's.*frame"):
        store.extend_version("corridor", corridor[6:], poses=along_x(4, frame="odom"))
    with pytest.raises(InvalidUpload, match="3 poses of the new places for 4 images"):
        store.extend_version("corridor", corridor[6:], poses=along_x(3))
    assert [v.version for v in store.versions("corridor")] == [base]
    grown = store.extend_version("corridor", corridor[6:], poses=along_x(4, start=12.0))
    assert grown.n_places == 10
    np.testing.assert_array_equal(store.place_poses("corridor", grown.version).position, along_x(10).position)
    assert MapRegistry(store).get("corridor").pose(9)["position"]["x"] == 18.0


def test_a_map_without_poses_cannot_gain_some(tmp_path, corridor):
    store = ModelsStore(tmp_path)
    base = store.create_version("corridor", corridor[:6]).version
    store.train_version("corridor", base, techniques=("sad",))
    with pytest.raises(InvalidUpload, match="v1's places have no poses"):
        store.extend_version("corridor", corridor[6:], poses=along_x(4))


def test_a_map_from_a_folder_and_its_poses_csv(tmp_path, corridor):
    csv = tmp_path / "poses.csv"
    csv.write_text("image,latitude,longitude\n" + "".join(f"{name},{63 + i * 1e-4},10.4\n"
                                                           for i, (name, _) in enumerate(reversed(corridor))))
    poses = read_poses_csv(csv, [name for name, _ in corridor])
    store = ModelsStore(tmp_path / "store")
    info = store.create_version("corridor", corridor, poses=poses)
    back = store.place_poses("corridor", info.version)
    assert back.kind == "geo" and back.position[0, 0] == pytest.approx(63 + 9e-4)  # matched by name


def test_a_map_from_a_recording_keeps_each_frames_pose(tmp_path):
    from service.recordings import read_recording
    from tests.support import shared_data

    images = read_images(shared_data("nordland", "summer"), 20, start=300)
    path = write_recording(tmp_path / "route", "ros2-mcap", images, raw="rgb8", pose_topic="/odom", spacing=5.0)
    rec = read_recording(path, "/camera/image", "/odom", every="10m")
    store = ModelsStore(tmp_path / "store")
    info = store.create_version("nordland", rec.images(), place_names=rec.place_names(), poses=rec.poses)
    store.train_version("nordland", info.version, techniques=("sad",))
    loaded = MapRegistry(store).get("nordland")
    assert loaded.n_places == 10 and loaded.place_names[1] == rec.frames[1].name
    assert [loaded.pose(i) for i in range(10)] == [f.pose for f in rec.frames]
    assert loaded.pose(2)["position"]["x"] == pytest.approx(20.0)
