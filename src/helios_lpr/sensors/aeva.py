"""Aeva Aeries II as recorded in HeLiPR: 64 lines from 16 polygon sweeps of 4 beams (SENSORS.md
5)."""

from __future__ import annotations

import numpy as np

from helios_lpr.sensors.specs import RayPattern, SensorSpec

# fmt: off
AEVA_LINE_ELEVATIONS_DEG = np.array([
    -11.23, -10.57, -10.06, -9.40, -8.84, -8.19, -7.65, -7.00, -6.33, -5.92, -5.50, -5.17, -4.76,
    -4.34,
    -3.95, -3.55, -3.13, -2.78, -2.38, -1.96, -1.52, -1.40, -1.25, -1.12, -1.00, -0.87, -0.74,
    -0.60,
    -0.48, -0.37, -0.24, -0.10, 0.03, 0.14, 0.28, 0.41, 0.55, 0.67, 0.84, 0.96, 1.10, 1.24, 1.35,
    1.49,
    1.62, 1.75, 1.87, 2.01, 2.14, 2.28, 2.41, 2.53, 2.66, 2.79, 2.93, 3.05, 3.23, 3.83, 4.38, 4.98,
    5.58,
    6.18, 6.75, 7.35,
])
# fmt: on
AEVA_FIRST_SWEEP_S = 7.3e-3  # first sweep starts 7.3 ms after the frame stamp
AEVA_SWEEP_PERIOD_S = 5.867e-3  # "about 5.9 ms" (170 Hz polygon); puts the last sample at 99.4 ms
AEVA_SAMPLE_S = 2.048e-6
AEVA_AZIMUTH_RATE_DEG_S = -24.25e3  # left (+) to right (-) of the car
AEVA_SAMPLES_PER_LINE = 2000  # "up to about 2,000 samples per line": 4.1 ms, 99.3 deg
AEVA_AZIMUTH_START_DEG = (
    45.0,
    55.0,
)  # most lines start near +45 deg (down to -55), some at +55 deg


def aeva_sweep_groups() -> list[tuple[int, ...]]:
    """The 16 groups of four lines fired at the same instant, in firing order."""
    groups = [(0, 2, 4, 6), (1, 3, 5, 7), (8, 11, 14, 17), (9, 12, 15, 18), (10, 13, 16, 19)]
    groups += [
        tuple(20 + j + 9 * q for q in range(4)) for j in range(9)
    ]  # {20,29,38,47} .. {28,37,46,55}
    groups += [(56, 58, 60, 62), (57, 59, 61, 63)]
    return groups


def aeva_pattern() -> RayPattern:
    """Rays of one frame: every fourth sweep starts at +55 deg, the others at +45 deg (and reach -55
    deg)."""
    dirs, times, lines = [], [], []
    for k, group in enumerate(aeva_sweep_groups()):
        start_deg = AEVA_AZIMUTH_START_DEG[1] if k % 4 == 0 else AEVA_AZIMUTH_START_DEG[0]
        step_deg = -AEVA_AZIMUTH_RATE_DEG_S * AEVA_SAMPLE_S  # 0.0497 deg between samples
        samples = AEVA_SAMPLES_PER_LINE
        j = np.arange(samples)
        az = np.deg2rad(start_deg - j * step_deg)
        t = AEVA_FIRST_SWEEP_S + k * AEVA_SWEEP_PERIOD_S + j * AEVA_SAMPLE_S
        for line in group:
            el = np.deg2rad(AEVA_LINE_ELEVATIONS_DEG[line])
            cos_el = np.cos(el)
            dirs.append(
                np.stack(
                    [cos_el * np.cos(az), cos_el * np.sin(az), np.full_like(az, np.sin(el))], 1
                )
            )
            times.append(t)
            lines.append(np.full(samples, line, dtype=np.int16))
    directions = np.concatenate(dirs)
    return RayPattern(
        np.zeros_like(directions), directions, np.concatenate(times), np.concatenate(lines)
    )


def _aeva(rng: np.random.Generator) -> RayPattern:
    return aeva_pattern()


AEVA = SensorSpec(
    name="Aeva",
    model="Aeva Aeries II (HeLiPR configuration)",
    pattern=_aeva,
    min_range_m=2.0,
    max_range_m=300.0,
    ref_range_m=200.0,  # real frames reach 195 m; the nominal 500 m is not seen in HeLiPR
    range_noise_m=0.02,
    dropout=0.44,  # calibrated: ~116k simulated returns in demo towns -> ~65k as in HeLiPR
    channels=64,
    fov_azimuth_deg=(-55.0, 55.0),
    fov_elevation_deg=(-11.23, 7.35),
    emitted_per_frame=64 * AEVA_SAMPLES_PER_LINE,
    real_returns_per_frame=(60_800, 68_301),
    spinning=False,
)
