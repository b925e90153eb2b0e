"""Sensor ray patterns against SENSORS.md: beams, elevations, FOV bounds, timing, the Avia
rosette."""

from __future__ import annotations

import json

import numpy as np
import pytest

from helios_lpr.geometry import cartesian_to_spherical
from helios_lpr.sensors import SENSOR_SPECS, get_sensor, mounting_pose
from helios_lpr.sensors.aeva import AEVA_LINE_ELEVATIONS_DEG, aeva_sweep_groups
from helios_lpr.sensors.livox import AVIA_PERIOD_S, avia_pattern, avia_sine_space
from helios_lpr.sensors.ouster import OS2_128_ALTITUDES_DEG, OS2_128_AZIMUTHS_DEG


def _az_el_deg(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sph = cartesian_to_spherical(directions)
    return np.rad2deg(sph[:, 1]), np.rad2deg(sph[:, 2])


def test_embedded_os2_128_table_equals_the_calibration_json(real_file):
    meta = json.loads(real_file("ouster/OS-2-128-U1_v2.3.0_1024x10.json").read_text())
    np.testing.assert_array_equal(OS2_128_ALTITUDES_DEG, meta["beam_altitude_angles"])
    np.testing.assert_array_equal(OS2_128_AZIMUTHS_DEG, meta["beam_azimuth_angles"])


@pytest.mark.parametrize(
    ("name", "channels", "emitted"),
    [
        ("Ouster", 128, 131_072),
        ("Velodyne", 16, 28_800),
        ("Avia", 6, 24_000),
        ("Aeva", 64, 128_000),
        ("OS1", 64, 65_536),
        ("HDL64", 64, 133_312),
    ],
)
def test_pattern_has_the_sensor_channels_and_slots(name, channels, emitted, rng):
    sensor = get_sensor(name)
    pattern = sensor.pattern(rng)
    assert len(pattern) == emitted == sensor.emitted_per_frame
    assert len(np.unique(pattern.channel)) == channels == sensor.channels
    np.testing.assert_allclose(np.linalg.norm(pattern.directions, axis=1), 1.0, atol=1e-9)
    assert pattern.time_offset_s.min() >= 0.0 and pattern.time_offset_s.max() < 0.1


@pytest.mark.parametrize("name", ["Ouster", "Velodyne", "Avia", "Aeva", "OS1", "HDL64"])
def test_pattern_stays_inside_the_documented_fov(name, rng):
    sensor = get_sensor(name)
    az, el = _az_el_deg(sensor.pattern(rng).directions)
    lo, hi = sensor.fov_elevation_deg
    tol = (
        0.3 if name != "Avia" else 0.6
    )  # Ouster azimuth offsets tilt rays a little; Avia model +-0.5 deg
    assert el.min() >= lo - tol and el.max() <= hi + tol
    assert el.min() <= lo + 1.0 and el.max() >= hi - 1.0  # and fills it
    if not sensor.spinning:
        assert (
            az.min() >= sensor.fov_azimuth_deg[0] - tol
            and az.max() <= sensor.fov_azimuth_deg[1] + tol
        )


def test_ouster_elevations_are_the_beam_table():
    pattern = get_sensor("Ouster").pattern(np.random.default_rng(0))
    _, el = _az_el_deg(pattern.directions)
    per_beam = np.array([np.median(el[pattern.channel == b]) for b in range(128)])
    np.testing.assert_allclose(per_beam, OS2_128_ALTITUDES_DEG, atol=0.02)


def test_vlp16_rings_are_a_2_degree_grid_numbered_from_the_bottom():
    pattern = get_sensor("Velodyne").pattern(np.random.default_rng(0))
    _, el = _az_el_deg(pattern.directions)
    per_ring = np.array([np.median(el[pattern.channel == r]) for r in range(16)])
    np.testing.assert_allclose(per_ring, np.arange(-15.0, 16.0, 2.0), atol=1e-6)
    # one firing cycle lasts 55.296 us: the 16th laser fires 15 x 2.304 us after the first
    assert pattern.time_offset_s[15] - pattern.time_offset_s[0] == pytest.approx(15 * 2.304e-6)


def test_aeva_lines_follow_the_table_and_sweep_timing():
    pattern = get_sensor("Aeva").pattern(np.random.default_rng(0))
    az, el = _az_el_deg(pattern.directions)
    per_line = np.array([np.median(el[pattern.channel == line]) for line in range(64)])
    np.testing.assert_allclose(per_line, AEVA_LINE_ELEVATIONS_DEG, atol=1e-6)
    groups = aeva_sweep_groups()
    assert len(groups) == 16 and sorted(sum(groups, ())) == list(range(64))
    t = pattern.time_offset_s
    assert t.min() == pytest.approx(7.3e-3) and t.max() == pytest.approx(0.0994, abs=2e-4)
    first = pattern.channel == 0
    assert np.all(np.diff(az[first]) < 0)  # sweeps run from left (+) to right (-)
    assert np.median(-np.diff(az[first])) == pytest.approx(0.0497, abs=1e-3)


def test_avia_rosette_matches_the_reference_pattern_statistics():
    pattern = avia_pattern(0.0)
    az, el = _az_el_deg(pattern.directions)
    assert abs(az).max() == pytest.approx(35.3, abs=0.6) and abs(el).max() == pytest.approx(
        38.3, abs=0.7
    )
    assert not np.any((np.abs(az) > 30) & (np.abs(el) > 30))  # empty corners
    laser0 = pattern.channel == 5
    step = np.rad2deg(
        np.arccos(
            np.clip(
                (pattern.directions[laser0][1:] * pattern.directions[laser0][:-1]).sum(1), -1, 1
            )
        )
    )
    assert np.median(step) == pytest.approx(0.40, abs=0.05)
    off = np.rad2deg(np.arccos(pattern.directions[:, 0]))
    centre = np.count_nonzero(off <= 5) / (np.pi * 25)
    ring = np.count_nonzero((off > 30) & (off <= 35)) / (np.pi * (35**2 - 30**2))
    assert centre == pytest.approx(31.7, rel=0.15) and ring == pytest.approx(5.1, rel=0.25)


def test_avia_frame_coverage_against_integration_time():
    """SENSORS.md 4: 0.1 s covers ~80 % of the 1-degree cells that 4 s cover (59 % of 0.5-degree
    cells)."""
    union = avia_pattern(0.0, duration_s=4.0)
    frame = avia_pattern(0.0)
    for cell, expected in ((1.0, 0.805), (0.5, 0.59)):

        def cells(p, cell=cell):
            az, el = _az_el_deg(p.directions)
            return set(
                zip(np.floor(az / cell).astype(int), np.floor(el / cell).astype(int), strict=True)
            )

        assert len(cells(frame)) / len(cells(union)) == pytest.approx(expected, abs=0.06)


def test_avia_frames_differ_with_the_drawn_tau():
    sensor = get_sensor("Avia")
    a = sensor.pattern(np.random.default_rng(1)).directions
    b = sensor.pattern(np.random.default_rng(2)).directions
    assert not np.allclose(a, b)


def test_avia_model_fits_a_real_frame_with_a_searched_tau(real_file):
    from helios_lpr.io import load_records

    rec = load_records(real_file("helipr_avia/000000.bin"), "avia")
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    keep = r > 1.0
    observed = (-xyz[keep, 1] + 1j * xyz[keep, 2]) / r[keep]  # sine space, SENSORS.md 4 mapping
    offset = rec["offset_time"][keep] * 1e-9
    laser = 5 - rec["line"][keep].astype(int)
    sub = np.random.default_rng(0).choice(len(offset), 400, replace=False)

    def error(tau: np.ndarray) -> np.ndarray:  # (T,) candidate taus -> median error in sine space
        s = np.stack(
            [avia_sine_space(t + offset[sub])[np.arange(len(sub)), laser[sub]] for t in tau]
        )
        return np.median(np.abs(s - observed[sub]), axis=1)

    coarse = np.arange(0.0, AVIA_PERIOD_S, 2e-4)
    errs = np.concatenate([error(chunk) for chunk in np.array_split(coarse, 40)])
    best = coarse[np.argmin(errs)]
    fine = np.linspace(best - 2e-4, best + 2e-4, 81)
    tau = fine[np.argmin(error(fine))]
    s = avia_sine_space(tau + offset)[np.arange(len(offset)), laser]
    err_deg = np.rad2deg(np.abs(s - observed))
    assert np.median(err_deg) < 0.35  # SENSORS.md: 0.25 deg with tau = 1.659 s
    assert tau == pytest.approx(1.659, abs=0.01)


def test_mountings_put_spinning_sensors_on_the_roof_and_narrow_ones_forward():
    ouster = mounting_pose("Ouster")
    assert ouster[2, 3] == pytest.approx(1.9, abs=0.05)
    assert 1.5 < mounting_pose("Velodyne")[2, 3] < 2.0
    for name in ("Avia", "Aeva"):
        pose = mounting_pose(name)
        assert pose[0, 0] > 0.99 and pose[0, 3] > 0.0  # facing forward, ahead of the Ouster
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)


def test_unknown_sensor_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown sensor 'Lidar'"):
        get_sensor("Lidar")
    assert {"Aeva", "Avia", "Ouster", "Velodyne", "OS1"} <= set(SENSOR_SPECS)
