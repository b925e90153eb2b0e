"""Ouster OS2-128 (HeLiPR) and OS1-64 gen1 (MulRan): beam tables and the pixel-to-ray model of
SENSORS.md 2.

The OS2-128 table is the calibration of the unit in `OS-2-128-U1_v2.3.0_1024x10.json` (ouster-sdk
test data,
BSD-3), embedded so the simulator never needs the shared folder; a test checks it equals the JSON.
"""

from __future__ import annotations

import numpy as np

from helios_lpr.sensors.specs import FRAME_PERIOD_S, RayPattern, SensorSpec

# fmt: off
OS2_128_ALTITUDES_DEG = np.array([
    10.76, 10.58, 10.42, 10.24, 10.1, 9.93, 9.76, 9.57, 9.41, 9.24, 9.09, 8.91, 8.75, 8.57, 8.41,
    8.23,
    8.08, 7.9, 7.74, 7.55, 7.39, 7.21, 7.03, 6.86, 6.7, 6.53, 6.35, 6.18, 6.02, 5.83, 5.67, 5.5,
    5.32,
    5.14, 4.97, 4.81, 4.63, 4.46, 4.28, 4.11, 3.95, 3.76, 3.58, 3.43, 3.24, 3.07, 2.9, 2.72, 2.55,
    2.37,
    2.21, 2.03, 1.87, 1.69, 1.51, 1.32, 1.16, 0.98, 0.81, 0.63, 0.46, 0.29, 0.11, -0.05, -0.25,
    -0.42,
    -0.58, -0.76, -0.93, -1.11, -1.28, -1.45, -1.63, -1.81, -1.97, -2.16, -2.32, -2.5, -2.68, -2.85,
    -3.02, -3.19, -3.37, -3.55, -3.73, -3.9, -4.07, -4.25, -4.4, -4.58, -4.75, -4.94, -5.11, -5.28,
    -5.46, -5.64, -5.8, -5.96, -6.15, -6.32, -6.49, -6.66, -6.84, -7, -7.17, -7.35, -7.51, -7.69,
    -7.86,
    -8.04, -8.22, -8.38, -8.55, -8.72, -8.89, -9.06, -9.23, -9.4, -9.57, -9.74, -9.91, -10.07,
    -10.24,
    -10.41, -10.58, -10.75, -10.92, -11.09,
])
OS2_128_AZIMUTHS_DEG = np.array([
    2.07, 0.66, -0.71, -2.08, 2.07, 0.69, -0.7, -2.09, 2.06, 0.67, -0.71, -2.06, 2.06, 0.69, -0.71,
    -2.07,
    2.07, 0.69, -0.71, -2.07, 2.07, 0.69, -0.7, -2.08, 2.05, 0.68, -0.69, -2.06, 2.06, 0.69, -0.69,
    -2.07,
    2.08, 0.69, -0.69, -2.06, 2.08, 0.69, -0.69, -2.07, 2.08, 0.69, -0.69, -2.05, 2.08, 0.7, -0.68,
    -2.06,
    2.09, 0.7, -0.67, -2.05, 2.08, 0.7, -0.68, -2.05, 2.08, 0.71, -0.67, -2.06, 2.08, 0.71, -0.68,
    -2.05,
    2.07, 0.71, -0.67, -2.05, 2.08, 0.7, -0.68, -2.05, 2.09, 0.71, -0.66, -2.05, 2.09, 0.71, -0.67,
    -2.05,
    2.09, 0.71, -0.66, -2.05, 2.1, 0.71, -0.66, -2.05, 2.09, 0.73, -0.67, -2.05, 2.1, 0.72, -0.66,
    -2.05,
    2.09, 0.72, -0.66, -2.05, 2.11, 0.73, -0.69, -2.03, 2.1, 0.72, -0.65, -2.04, 2.11, 0.72, -0.67,
    -2.05,
    2.1, 0.72, -0.66, -2.04, 2.11, 0.72, -0.66, -2.04, 2.1, 0.72, -0.65, -2.03, 2.11, 0.73, -0.66,
    -2.04,
])
OS2_128_BEAM_ORIGIN_MM = 13.762
OS2_128_LIDAR_Z_MM = 78.296  # lidar_to_sensor_transform: 180 deg about z, then +78.296 mm along z

# MulRan-like OS1-64 gen1 (ouster-sdk `2_0_0_os1-991913000010-64.json`, SENSORS.md 2), top to
# bottom.
OS1_64_ALTITUDES_DEG = np.array([
    16.73, 16.12, 15.54, 14.99, 14.53, 13.94, 13.38, 12.84, 12.38, 11.80, 11.25, 10.70, 10.25, 9.69,
    9.14,
    8.60, 8.15, 7.59, 7.05, 6.51, 6.06, 5.50, 4.96, 4.42, 3.97, 3.42, 2.88, 2.33, 1.88, 1.34, 0.79,
    0.24,
    -0.20, -0.76, -1.39, -1.85, -2.30, -2.84, -3.39, -3.94, -4.39, -4.93, -5.47, -6.03, -6.47,
    -7.02, -7.56,
    -8.12, -8.57, -9.11, -9.66, -10.23, -10.69, -11.23, -11.78, -12.35, -12.81, -13.35, -13.90,
    -14.49,
    -14.97, -15.50, -16.08, -16.68,
])
# fmt: on
# SENSORS.md gives only "about +-3.1-3.4 and +-0.9-1.3 deg" repeating over 4 beams: a representative
# cycle.
OS1_64_AZIMUTH_CYCLE_DEG = np.array([3.2, 1.1, -1.1, -3.2])
OS1_64_BEAM_ORIGIN_MM = 12.163
OS1_64_LIDAR_Z_MM = 36.18  # OS1 gen1 lidar_to_sensor z offset (nominal)


def ouster_pattern(
    altitudes_deg: np.ndarray,
    azimuths_deg: np.ndarray,
    beam_origin_mm: float,
    lidar_z_mm: float,
    columns: int = 1024,
) -> RayPattern:
    """Rays of every pixel (beam b, column c) in the sensor frame, following SENSORS.md 2.

    theta_enc = 2 pi (1 - c / C), theta = theta_enc - az_b, phi = alt_b; the ray starts on the beam-
    origin
    circle of radius n; lidar_to_sensor rotates 180 deg about z (x -> -x, y -> -y) and lifts by
    lidar_z.
    Rows are column-major (all beams of column 0 first), like the sensor's packets.
    """
    beams = len(altitudes_deg)
    col = np.repeat(np.arange(columns), beams)  # (C * B,)
    beam = np.tile(np.arange(beams), columns)
    theta_enc = 2.0 * np.pi * (1.0 - col / columns)
    theta = theta_enc - np.deg2rad(azimuths_deg[beam])
    phi = np.deg2rad(altitudes_deg[beam])
    n_m = beam_origin_mm / 1000.0
    lidar_dirs = np.stack(
        [np.cos(theta) * np.cos(phi), np.sin(theta) * np.cos(phi), np.sin(phi)], axis=1
    )
    lidar_origins = np.stack(
        [n_m * np.cos(theta_enc), n_m * np.sin(theta_enc), np.zeros_like(theta)], axis=1
    )
    flip = np.array([-1.0, -1.0, 1.0])  # 180 deg about z
    origins = lidar_origins * flip + np.array([0.0, 0.0, lidar_z_mm / 1000.0])
    return RayPattern(
        origins_m=origins,
        directions=lidar_dirs * flip,
        time_offset_s=col * (FRAME_PERIOD_S / columns),
        channel=beam.astype(np.int16),
    )


def _os2_128(rng: np.random.Generator) -> RayPattern:
    return ouster_pattern(
        OS2_128_ALTITUDES_DEG, OS2_128_AZIMUTHS_DEG, OS2_128_BEAM_ORIGIN_MM, OS2_128_LIDAR_Z_MM
    )


def _os1_64(rng: np.random.Generator) -> RayPattern:
    azimuths = np.resize(OS1_64_AZIMUTH_CYCLE_DEG, len(OS1_64_ALTITUDES_DEG))
    return ouster_pattern(OS1_64_ALTITUDES_DEG, azimuths, OS1_64_BEAM_ORIGIN_MM, OS1_64_LIDAR_Z_MM)


OS2_128 = SensorSpec(
    name="Ouster",
    model="Ouster OS2-128",
    pattern=_os2_128,
    min_range_m=1.0,
    max_range_m=350.0,  # a real frame has returns up to 331 m
    ref_range_m=240.0,  # nominal 240 m at 10 %
    range_noise_m=0.02,
    dropout=0.0,
    channels=128,
    fov_azimuth_deg=(-180.0, 180.0),
    fov_elevation_deg=(-11.09, 10.76),
    emitted_per_frame=1024 * 128,
    real_returns_per_frame=(119_682, 119_682),
    spinning=True,
)

OS1_64 = SensorSpec(
    name="OS1",
    model="Ouster OS1-64 gen1 (MulRan)",
    pattern=_os1_64,
    min_range_m=0.8,
    max_range_m=120.0,  # nominal
    ref_range_m=60.0,  # nominal 120 m at 80 % -> about 42-60 m at 10 %
    range_noise_m=0.03,
    dropout=0.0,
    channels=64,
    fov_azimuth_deg=(-180.0, 180.0),
    fov_elevation_deg=(-16.68, 16.73),
    emitted_per_frame=1024 * 64,
    real_returns_per_frame=(65_536, 65_536),  # MulRan keeps empty slots as zeros; returns are fewer
    spinning=True,
    notes="unseen sensor (not in the HeLiPR training set)",
)
