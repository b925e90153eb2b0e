"""Velodyne VLP-16 (HeLiPR) and HDL-64E (KITTI, for the realism check) ray patterns (SENSORS.md
3)."""

from __future__ import annotations

import numpy as np

from helios_lpr.sensors.specs import FRAME_PERIOD_S, RayPattern, SensorSpec

# Laser ids 0..15 in firing order.
VLP16_ELEVATIONS_DEG = np.array(
    [-15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0, -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0]
)
VLP16_VERTICAL_OFFSETS_MM = np.array(
    [11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2]
)
VLP16_FIRING_US = 2.304  # between two lasers of a cycle
VLP16_CYCLE_US = 55.296  # 16 x 2.304 us + 18.43 us idle
VLP16_COLUMNS = 1800  # 600 rpm: 0.2 deg steps

# HDL-64E: two blocks of 32 lasers (upper +2 .. -8.33 deg, lower -8.83 .. -24.9 deg); an even
# spacing inside
# each block approximates the per-unit calibration, which is not uniform.
HDL64_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)])
HDL64_COLUMNS = 2083  # about 0.173 deg at 10 Hz: ~133k slots, ~120k returns in a KITTI frame


def spinning_pattern(
    elevations_deg: np.ndarray,
    columns: int,
    firing_offsets_s: np.ndarray,
    vertical_offsets_m: np.ndarray | None = None,
) -> RayPattern:
    """Rays of a clockwise-spinning multi-beam sensor (Velodyne spins clockwise seen from above).

    The azimuth of each firing follows its own time, so lasers fired later in a cycle sit slightly
    further
    round. Channel = the ROS `ring` (0 = lowest beam), as in HeLiPR.
    """
    beams = len(elevations_deg)
    col = np.repeat(np.arange(columns), beams)  # (C * B,)
    laser = np.tile(np.arange(beams), columns)
    time_s = col * (FRAME_PERIOD_S / columns) + firing_offsets_s[laser]
    azimuth = -2.0 * np.pi * time_s / FRAME_PERIOD_S  # clockwise from x
    azimuth = np.mod(azimuth + np.pi, 2.0 * np.pi) - np.pi
    el = np.deg2rad(elevations_deg[laser])
    cos_el = np.cos(el)
    dirs = np.stack([cos_el * np.cos(azimuth), cos_el * np.sin(azimuth), np.sin(el)], axis=1)
    origins = np.zeros_like(dirs)
    if vertical_offsets_m is not None:
        origins[:, 2] = vertical_offsets_m[laser]
    ring = np.argsort(np.argsort(elevations_deg))[laser]  # rank by elevation
    return RayPattern(origins, dirs, time_s, ring.astype(np.int16))


def _vlp16(rng: np.random.Generator) -> RayPattern:
    firing = np.arange(16) * VLP16_FIRING_US * 1e-6
    return spinning_pattern(
        VLP16_ELEVATIONS_DEG, VLP16_COLUMNS, firing, VLP16_VERTICAL_OFFSETS_MM / 1000.0
    )


def _hdl64(rng: np.random.Generator) -> RayPattern:
    return spinning_pattern(HDL64_ELEVATIONS_DEG, HDL64_COLUMNS, np.zeros(64))


VLP16 = SensorSpec(
    name="Velodyne",
    model="Velodyne VLP-16",
    pattern=_vlp16,
    min_range_m=0.5,
    max_range_m=120.0,
    ref_range_m=100.0,  # nominal 100 m
    range_noise_m=0.02,
    dropout=0.0,
    channels=16,
    fov_azimuth_deg=(-180.0, 180.0),
    fov_elevation_deg=(-15.0, 15.0),
    emitted_per_frame=VLP16_COLUMNS * 16,
    real_returns_per_frame=(28_800, 28_800),  # slots; HeLiPR frames are close to full in the city
    spinning=True,
)

HDL64 = SensorSpec(
    name="HDL64",
    model="Velodyne HDL-64E (KITTI)",
    pattern=_hdl64,
    min_range_m=2.0,
    max_range_m=120.0,  # nominal; the KITTI sample reaches 80 m
    ref_range_m=60.0,
    range_noise_m=0.02,
    dropout=0.0,
    channels=64,
    fov_azimuth_deg=(-180.0, 180.0),
    fov_elevation_deg=(-24.9, 2.0),
    emitted_per_frame=HDL64_COLUMNS * 64,
    real_returns_per_frame=(120_000, 123_389),
    spinning=True,
    notes="for the realism check against the KITTI sample only",
)
