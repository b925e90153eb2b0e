"""Simulated frames against SENSORS.md: returns per frame, range limits, FOV, intensity,
determinism."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.geometry import cartesian_to_spherical
from helios_lpr.sensors import get_sensor, mounting_pose
from helios_lpr.simulation import build_world, make_session, scan, scan_full
from helios_lpr.simulation.session import dynamic_scene, make_route, session_path


@pytest.fixture(scope="module")
def drive():
    rng = np.random.default_rng(7)
    world = build_world("town", rng, size_m=150.0)
    route = make_route(world, session_path(world.roads, 0, 150.0, rng, None), rng)
    session = make_session(world, 0, rng, route.positions_m[:, :2])
    frames = np.linspace(10, len(route.poses) - 10, 3).astype(int)
    return world, route, session, frames


def _frames(drive, name: str):
    world, route, session, frames = drive
    out = []
    for k, f in enumerate(frames):
        dyn = dynamic_scene(world, route, int(f), np.random.default_rng(k))
        scenes = [session.scene] + ([dyn] if dyn is not None else [])
        out.append(
            scan_full(
                scenes,
                get_sensor(name),
                route.poses[f] @ mounting_pose(name),
                np.random.default_rng(k),
            )
        )
    return out


@pytest.mark.parametrize("name", ["Ouster", "Velodyne", "Avia", "Aeva"])
def test_returns_per_frame_are_within_20_percent_of_the_real_sensor(drive, name):
    sensor = get_sensor(name)
    counts = [len(r.points) for r in _frames(drive, name)]
    real = np.mean(sensor.real_returns_per_frame)
    assert abs(np.mean(counts) / real - 1.0) < 0.2, (counts, real)


@pytest.mark.parametrize("name", ["Ouster", "Velodyne", "Avia", "Aeva", "OS1"])
def test_returns_respect_range_limits_fov_and_channels(drive, name):
    sensor = get_sensor(name)
    for result in _frames(drive, name)[:2]:
        pts = result.points
        assert pts.dtype == np.float32 and pts.shape[1] == 4 and np.isfinite(pts).all()
        sph = cartesian_to_spherical(pts[:, :3].astype(np.float64))
        assert (
            sph[:, 0].min() >= sensor.min_range_m - 0.1
            and sph[:, 0].max() <= sensor.max_range_m + 0.1
        )
        el = np.rad2deg(sph[sph[:, 0] > 20.0, 2])  # nearer points see the lidar-origin offsets
        assert (
            el.min() >= sensor.fov_elevation_deg[0] - 0.6
            and el.max() <= sensor.fov_elevation_deg[1] + 0.6
        )
        assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0 and pts[:, 3].std() > 0.02
        assert len(np.unique(result.channel)) > 0.8 * sensor.channels
        assert len(result.time_offset_s) == len(pts)


def test_scan_is_deterministic_given_the_generator(drive):
    _, route, session, frames = drive
    pose = route.poses[frames[1]] @ mounting_pose("Avia")
    a = scan(session, "Avia", pose, np.random.default_rng(3))
    b = scan(session, "Avia", pose, np.random.default_rng(3))
    c = scan(session, "Avia", pose, np.random.default_rng(4))
    np.testing.assert_array_equal(a, b)
    assert len(a) != len(c) or not np.array_equal(a, c)


def test_points_are_in_the_sensor_frame(drive):
    """Mapping a frame to the world with its pose lands the ground points on the terrain."""
    world, route, session, frames = drive
    pose = route.poses[frames[0]] @ mounting_pose("Ouster")
    result = scan_full([session.scene], get_sensor("Ouster"), pose, np.random.default_rng(0))
    world_xyz = result.points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    ground = result.material == 0  # asphalt
    dz = world_xyz[ground, 2] - world.terrain.height(world_xyz[ground, 0], world_xyz[ground, 1])
    assert np.median(np.abs(dz)) < 0.1


def test_narrow_sensors_see_only_ahead_and_wide_ones_all_round(drive):
    avia = _frames(drive, "Avia")[0].points
    ouster = _frames(drive, "Ouster")[0].points
    assert np.all(avia[:, 0] > 0)
    az = np.rad2deg(np.arctan2(ouster[:, 1], ouster[:, 0]))
    assert np.histogram(az, bins=36, range=(-180, 180))[0].min() > 0


@pytest.mark.parametrize("name", ["Ouster", "Velodyne", "Avia", "Aeva"])
def test_raw_frames_round_trip_through_the_helipr_readers(drive, name, tmp_path):
    from helios_lpr.io import load_records, load_scan
    from helios_lpr.simulation.raw import write_raw_frame

    result = _frames(drive, name)[0]
    stamp = 1_690_000_000_000_000_000
    path = write_raw_frame(
        tmp_path, "Town01", name, stamp, result, np.array([8.0, 0.0, 0.0]), np.random.default_rng(0)
    )
    assert path == tmp_path / "raw" / "Town01" / "LiDAR" / name / f"{stamp}.bin"
    fmt = name.lower()
    points = load_scan(path, fmt)
    np.testing.assert_allclose(points[:, :3], result.points[:, :3], atol=1e-6)
    records = load_records(path, fmt)
    if name == "Aeva":  # driving forward at 8 m/s: points ahead approach at about -8 m/s x cos
        ahead = np.abs(np.arctan2(result.points[:, 1], result.points[:, 0])) < 0.1
        assert np.median(records["velocity"][ahead]) == pytest.approx(-8.0, abs=0.3)
        np.testing.assert_array_equal(records["line_index"], result.channel)


def test_posed_scans_gives_sensor_frame_clouds_with_their_poses():
    from helios_lpr.simulation import posed_scans

    clouds = posed_scans(
        "town", sensors=("Avia",), n=2, spacing_m=5.0, seed=1, size_m=120.0, sessions=2
    )
    assert len(clouds["Avia"]) == 4
    (p0, pose0), (p1, pose1) = clouds["Avia"][:2]
    assert p0.shape[1] == 4 and len(p0) > 5000 and pose0.shape == (4, 4)
    assert 4.5 < np.linalg.norm(pose1[:2, 3] - pose0[:2, 3]) < 7.0  # 5 m keyframes
