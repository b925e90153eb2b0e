"""Livox Avia non-repetitive rosette: the two-wedge parametric model of SENSORS.md 4.

In sine space s = sin(az) cos(el) + i sin(el), laser b at sensor time t follows
s_b(t) = i d_b - a1 e^{i 2 pi f1 t} - a2 e^{i 2 pi f2 t} - a3 e^{i 2 pi (2 f1 - f2) t} - a4 e^{i 2
pi (2 f2 - f1) t}.
A frame starts at a random pattern time tau in [0, period), so consecutive frames cover different
cells.
"""

from __future__ import annotations

import numpy as np

from helios_lpr.sensors.specs import FRAME_PERIOD_S, RayPattern, SensorSpec

AVIA_F1_HZ = -40.800
AVIA_F2_HZ = 131.550
AVIA_AMPLITUDES = (0.2860, 0.2734, 0.0148, 0.0012)  # a1 .. a4
AVIA_LASER_OFFSETS = np.array([0.0407, 0.0244, 0.0081, -0.0081, -0.0244, -0.0407])  # d_0 .. d_5
AVIA_LASER_RATE_HZ = 40_000.0  # per laser; six lasers fire together
AVIA_PERIOD_S = 1.0 / 0.15  # 1 / gcd(40.80, 131.55) = 6.67 s


def avia_sine_space(time_s: np.ndarray) -> np.ndarray:
    """(T,) sensor times -> (T, 6) complex sine-space positions of the six lasers."""
    a1, a2, a3, a4 = AVIA_AMPLITUDES
    f1, f2 = AVIA_F1_HZ, AVIA_F2_HZ
    w = 2j * np.pi * time_s[:, None]  # (T, 1)
    base = (
        -a1 * np.exp(w * f1)
        - a2 * np.exp(w * f2)
        - a3 * np.exp(w * (2 * f1 - f2))
        - a4 * np.exp(w * (2 * f2 - f1))
    )
    return base + 1j * AVIA_LASER_OFFSETS[None, :]  # (T, 6)


def avia_pattern(tau_s: float, duration_s: float = FRAME_PERIOD_S) -> RayPattern:
    """Rays of one Avia frame starting at pattern time tau (x forward, y left, z up).

    Re s = -y / r and Im s = z / r (SENSORS.md 4); channel = HeLiPR `line` = 5 - laser.
    Rows are in firing order (the six lasers of a sample consecutive).
    """
    k = np.arange(int(round(duration_s * AVIA_LASER_RATE_HZ)))
    offset_s = k / AVIA_LASER_RATE_HZ
    s = avia_sine_space(tau_s + offset_s).reshape(-1)  # (T * 6,)
    y = -s.real
    z = s.imag
    x = np.sqrt(np.clip(1.0 - y**2 - z**2, 0.0, None))
    dirs = np.stack([x, y, z], axis=1)
    laser = np.tile(np.arange(6), len(k))
    return RayPattern(
        origins_m=np.zeros_like(dirs),
        directions=dirs,
        time_offset_s=np.repeat(offset_s, 6),
        channel=(5 - laser).astype(np.int16),
    )


def _avia(rng: np.random.Generator) -> RayPattern:
    return avia_pattern(float(rng.uniform(0.0, AVIA_PERIOD_S)))


AVIA = SensorSpec(
    name="Avia",
    model="Livox Avia",
    pattern=_avia,
    min_range_m=1.0,
    max_range_m=450.0,  # nominal 450 m at 80 %
    ref_range_m=190.0,  # nominal 190 m at 10 %
    range_noise_m=0.02,
    dropout=0.32,  # calibrated: ~18.2k simulated returns in demo towns -> ~12.3k as in HeLiPR
    channels=6,
    fov_azimuth_deg=(-35.31, 35.31),
    fov_elevation_deg=(-38.59, 38.59),
    emitted_per_frame=24_000,
    real_returns_per_frame=(12_280, 12_320),
    spinning=False,
    random_pattern=True,
)
