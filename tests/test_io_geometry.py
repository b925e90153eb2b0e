"""SE(3) helpers, quaternions, spherical coordinates and the HeLiPR extrinsics table."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from helios_lpr.geometry import (
    cartesian_to_spherical,
    invert_pose,
    make_pose,
    matrix_to_quat,
    pose_from_xyzquat,
    pose_to_xyzquat,
    spherical_to_cartesian,
    transform_points,
    voxel_keys,
)
from helios_lpr.sensors.extrinsics import (
    HELIPR_SENSORS,
    common_from_sensor,
    nav_from_common,
    sensor_pose_from_ins,
    sensor_to_sensor,
)


def test_xyzquat_round_trip_and_scalar_last_convention(rng):
    rows = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(20, 4))], axis=1)
    poses = pose_from_xyzquat(rows)
    back = pose_to_xyzquat(poses)
    assert np.all(back[:, 6] >= 0)
    np.testing.assert_allclose(pose_from_xyzquat(back), poses, atol=1e-12)
    yaw90 = pose_from_xyzquat(np.array([0, 0, 0, 0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]))
    np.testing.assert_allclose(yaw90[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_invert_and_transform_agree_with_matrix_algebra(rng):
    pose = make_pose(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3))
    np.testing.assert_allclose(invert_pose(pose) @ pose, np.eye(4), atol=1e-12)
    points = rng.normal(size=(10, 4)).astype(np.float32)
    moved = transform_points(pose, points)
    assert moved.dtype == np.float32 and np.array_equal(moved[:, 3], points[:, 3])
    np.testing.assert_allclose(
        moved[:, :3], points[:, :3] @ pose[:3, :3].T + pose[:3, 3], atol=1e-5
    )
    np.testing.assert_allclose(matrix_to_quat(pose[:3, :3]), pose_to_xyzquat(pose)[3:])


def test_spherical_round_trip(rng):
    xyz = rng.normal(size=(50, 3)) * 20
    rae = cartesian_to_spherical(xyz)
    np.testing.assert_allclose(spherical_to_cartesian(rae), xyz, atol=1e-9)
    np.testing.assert_allclose(
        cartesian_to_spherical(np.array([[0.0, 2.0, 0.0]]))[0], [2, np.pi / 2, 0]
    )


def test_voxel_keys_use_floor_so_negative_coordinates_do_not_merge():
    keys = voxel_keys(np.array([[-0.5, 0, 0], [0.5, 0, 0], [0.99, 0.2, 0.3], [-1.0, 0, 0]]), 1.0)
    assert keys[1] == keys[2] and keys[0] != keys[1] and keys[0] == keys[3]


@pytest.mark.parametrize("sensor", HELIPR_SENSORS)
def test_extrinsics_are_rotations_close_to_the_printed_table(sensor):
    pose = common_from_sensor(sensor)
    np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    table = {"Avia": [0.2054, -0.3528, 0.0706], "Velodyne": [-1.3720, 0.0668, 0.0297]}
    if sensor in table:
        np.testing.assert_allclose(pose[:3, 3], table[sensor])
    printed_r12 = {"Avia": 0.038388, "Aeva": 0.047143, "Ouster": 0.022345, "Velodyne": 0.000774}
    assert abs(pose[0, 1] - printed_r12[sensor]) < 5e-6


def test_sensor_to_sensor_composes_through_the_common_frame():
    avia_to_aeva = sensor_to_sensor("Avia", "Aeva")
    point = np.array([[10.0, 1.0, 0.5]])
    via_common = transform_points(
        invert_pose(common_from_sensor("Aeva")), transform_points(common_from_sensor("Avia"), point)
    )
    np.testing.assert_allclose(transform_points(avia_to_aeva, point), via_common, atol=1e-12)
    np.testing.assert_allclose(
        sensor_to_sensor("Aeva", "Avia") @ avia_to_aeva, np.eye(4), atol=1e-12
    )
    aeva, avia = common_from_sensor("Aeva"), common_from_sensor("Avia")
    offset = aeva[:3, :3].T @ (avia[:3, 3] - aeva[:3, 3])
    np.testing.assert_allclose(avia_to_aeva[:3, 3], offset, atol=1e-12)
    # the Avia sits 0.71 m to the right of the Aeva
    assert avia_to_aeva[1, 3] == pytest.approx(-0.707, abs=0.005)
    with pytest.raises(ValueError, match="no HeLiPR extrinsic for sensor 'OS1'"):
        common_from_sensor("OS1")


def test_sensor_pose_from_ins_applies_the_nav_yaw():
    yaw = np.degrees(Rotation.from_matrix(nav_from_common()[:3, :3]).as_euler("zyx")[0])
    assert yaw == pytest.approx(90, abs=1.5)
    pose = sensor_pose_from_ins(np.eye(4)[None], "Ouster")[0]
    np.testing.assert_allclose(pose, nav_from_common() @ common_from_sensor("Ouster"))
