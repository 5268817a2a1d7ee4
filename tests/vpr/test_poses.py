"""Poses: validation, interpolation in time (linear, slerp), distances (Euclidean, haversine), CSV files."""
from __future__ import annotations

import math

import numpy as np
import pytest

from service.vpr.poses import (
    GEO_FRAME,
    Poses,
    PosesError,
    distances,
    haversine_m,
    interpolate,
    path_length,
    read_poses_csv,
    slerp,
    yaw_quaternion,
)


def line(n: int, spacing: float = 2.0, frame: str = "map", yaw: bool = True) -> Poses:
    x = np.arange(n) * spacing
    return Poses("xyz", np.stack([x, np.zeros(n), np.zeros(n)], axis=1),
                 yaw_quaternion(0.1 * np.arange(n)) if yaw else None, frame)


def test_poses_round_trip_through_json_exactly():
    poses = line(5)
    back = Poses.from_json(poses.to_json())
    assert back.kind == "xyz" and back.frame_id == "map"
    np.testing.assert_array_equal(back.position, poses.position)
    np.testing.assert_array_equal(back.orientation, poses.orientation)
    assert poses.pose(2) == {"frame_id": "map", "position": {"x": 4.0, "y": 0.0, "z": 0.0},
                             "orientation": {"x": 0.0, "y": 0.0, "z": pytest.approx(math.sin(0.1)),
                                             "w": pytest.approx(math.cos(0.1))}}


def test_geo_poses_are_in_wgs84_and_say_latitude_longitude():
    geo = Poses("geo", [[63.43, 10.39, 5.0]])
    assert geo.frame_id == GEO_FRAME
    assert geo.pose(0) == {"frame_id": "wgs84", "latitude": 63.43, "longitude": 10.39, "altitude": 5.0}


@pytest.mark.parametrize("kind, position, orientation, message", [
    ("polar", [[0, 0, 0]], None, "pose kind"),
    ("xyz", [[0, np.nan, 0]], None, "not finite"),
    ("geo", [[91.0, 0, 0]], None, "out of range"),
    ("geo", [[10.0, 0, 0]], [[0, 0, 0, 1]], "no orientation"),
    ("xyz", [[0, 0, 0]], [[0, 0, 0, 0]], "not a quaternion"),
    ("xyz", [[0, 0, 0], [1, 0, 0]], [[0, 0, 0, 1]], "1 orientations for 2 positions"),
])
def test_malformed_poses_are_refused_with_a_reason(kind, position, orientation, message):
    with pytest.raises(PosesError, match=message):
        Poses(kind, np.asarray(position, dtype=float), None if orientation is None else np.asarray(orientation, float))


def test_interpolation_is_linear_in_position_and_slerp_in_orientation():
    times = np.array([0.0, 1.0, 2.0])
    poses = Poses("xyz", [[0, 0, 0], [10, 0, 0], [10, 10, 0]], yaw_quaternion([0.0, math.pi / 2, math.pi]), "odom")
    at, inside = interpolate(times, poses, [-0.1, 0.0, 0.25, 1.5, 2.0, 2.1])
    assert inside.tolist() == [False, True, True, True, True, False]
    np.testing.assert_allclose(at.position, [[0, 0, 0], [2.5, 0, 0], [10, 5, 0], [10, 10, 0]])
    yaw = 2 * np.arctan2(at.orientation[:, 2], at.orientation[:, 3])
    np.testing.assert_allclose(yaw, [0.0, math.pi / 8, 3 * math.pi / 4, math.pi], atol=1e-12)
    assert at.frame_id == "odom"


def test_interpolation_leaves_out_stamps_in_a_gap_longer_than_allowed():
    times = np.array([0.0, 1.0, 5.0, 6.0])
    poses = line(4)
    _, inside = interpolate(times, poses, [0.5, 3.0, 5.5], max_gap=2.0)
    assert inside.tolist() == [True, False, True]


def test_interpolation_needs_increasing_stamps():
    with pytest.raises(PosesError, match="strictly increasing"):
        interpolate([0.0, 0.0], line(2), [0.0])


def test_slerp_takes_the_shorter_arc():
    q0 = yaw_quaternion([0.1])
    q1 = -yaw_quaternion([0.3])  # the same rotation as +q, on the far side of the sphere
    mid = slerp(q0, q1, np.array([0.5]))
    assert 2 * np.arctan2(mid[0, 2], mid[0, 3]) == pytest.approx(0.2, abs=1e-12)


def test_haversine_matches_a_known_distance():
    # one degree of latitude on the mean sphere: 2 pi R / 360
    assert haversine_m(0.0, 0.0, 1.0, 0.0) == pytest.approx(2 * math.pi * 6_371_008.8 / 360, rel=1e-12)
    # Oslo to Trondheim, about 392 km as the crow flies
    assert haversine_m(59.9139, 10.7522, 63.4305, 10.3951) / 1e3 == pytest.approx(392, abs=2)


def test_path_length_and_distances_in_both_kinds():
    assert path_length(line(4, spacing=2.5)).tolist() == [0.0, 2.5, 5.0, 7.5]
    north = Poses("geo", [[63.0, 10.0, 0], [63.0 + math.degrees(100 / 6_371_008.8), 10.0, 0]])
    assert path_length(north)[-1] == pytest.approx(100.0, rel=1e-9)
    with pytest.raises(PosesError, match="cannot be compared"):
        distances(line(2), north)
    with pytest.raises(PosesError, match="frame 'map'.*'odom'"):
        distances(line(2), line(2, frame="odom"))


def test_concat_keeps_one_kind_and_frame():
    both = line(2).concat(line(3))
    assert len(both) == 5
    with pytest.raises(PosesError, match="orientations"):
        line(2).concat(line(2, yaw=False))
    with pytest.raises(PosesError, match="frame"):
        line(2).concat(line(2, frame="odom"))


# ----------------------------------------------------------------------------- CSV

def test_csv_in_image_order_with_quaternions(tmp_path):
    path = tmp_path / "poses.csv"
    path.write_text("x,y,z,qx,qy,qz,qw,frame_id\n0,0,0,0,0,0,1,map\n2,0,0,0,0,0,1,map\n4,1,0,0,0,0,1,map\n")
    poses = read_poses_csv(path, ["a.jpg", "b.jpg", "c.jpg"])
    assert poses.frame_id == "map" and poses.has_orientation
    np.testing.assert_array_equal(poses.position[:, :2], [[0, 0], [2, 0], [4, 1]])


def test_csv_matched_by_image_name_in_any_order_with_yaw(tmp_path):
    path = tmp_path / "poses.csv"
    path.write_text("image,x,y,yaw\nc.jpg,4,0,3.14159\na.jpg,0,0,0\nsub/b.jpg,2,0,1.5\n")
    poses = read_poses_csv(path, ["a.jpg", "b.jpg", "c.jpg"])
    assert poses.position[:, 0].tolist() == [0.0, 2.0, 4.0]
    assert 2 * np.arctan2(poses.orientation[1, 2], poses.orientation[1, 3]) == pytest.approx(1.5)


def test_csv_with_latitude_longitude(tmp_path):
    path = tmp_path / "gps.csv"
    path.write_text("lat,lon\n63.43,10.39\n63.44,10.39\n")
    poses = read_poses_csv(path, ["a.png", "b.png"])
    assert poses.kind == "geo" and poses.position[:, 2].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("text, message", [
    ("", "empty"),
    ("a,b\n1,2\n1,2\n", "must name x, y"),
    ("x,y\n1,2\n", "1 pose rows for 2 images"),
    ("x,y\n1,zz\n1,2\n", "line 2: y 'zz' is not a number"),
    ("x,y\n1\n1,2\n", "line 2: no value for y"),
    ("x,y,qx,qy\n1,2,0,0\n1,2,0,0\n", "all four columns"),
    ("latitude\n1\n2\n", "both a latitude and a longitude"),
    ("lat,lon,yaw\n1,2,0\n1,2,0\n", "no orientation"),
    ("lat,lon\n100,2\n1,2\n", "out of range"),
    ("x,y,frame_id\n1,2,map\n1,2,odom\n", "one frame"),
    ("image,x,y\na.jpg,1,2\na.jpg,1,2\n", "two rows"),
    ("image,x,y\na.jpg,1,2\nz.jpg,1,2\n", "no pose row for 1 image"),
    ("image,x,y\na.jpg,1,2\nb.jpg,1,2\nz.jpg,1,2\n", "1 row\\(s\\) name no image"),
    ("x,y\ninf,2\n1,2\n", "not finite"),
])
def test_bad_csv_files_are_refused_in_one_line(text, message):
    with pytest.raises(PosesError, match=message) as info:
        read_poses_csv(None, ["a.jpg", "b.jpg"], text=text)
    assert "\n" not in str(info.value)


def test_an_unreadable_csv_names_the_file(tmp_path):
    with pytest.raises(PosesError, match="missing.csv: cannot read"):
        read_poses_csv(tmp_path / "missing.csv", ["a.jpg"])
