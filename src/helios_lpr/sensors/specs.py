"""Sensor specifications shared by the simulator and the tests: geometry, timing, range and return
model.

A `SensorSpec` says where a LiDAR sends its rays in one 100 ms frame (`pattern(rng)`, in the sensor
frame:
x forward, y left, z up), how far it sees and which returns it loses. The numbers come from
SENSORS.md;
values marked *nominal* there are defaults, not facts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

FRAME_PERIOD_S = 0.1  # every HeLiPR LiDAR runs at 10 Hz


@dataclass(frozen=True)
class RayPattern:
    """The rays of one frame in the sensor frame.

    origins_m: (M, 3) float64 ray origins (beam-origin offsets of spinning sensors; zeros
    otherwise).
    directions: (M, 3) float64 unit vectors.
    time_offset_s: (M,) float64 firing time after the frame stamp.
    channel: (M,) int16 beam / laser / line index in the sensor's own numbering (ring, line,
    line_index).
    """

    origins_m: np.ndarray
    directions: np.ndarray
    time_offset_s: np.ndarray
    channel: np.ndarray

    def __len__(self) -> int:
        return len(self.directions)


@dataclass(frozen=True)
class SensorSpec:
    """One LiDAR model.

    name: the benchmark folder token (`Ouster`, `Velodyne`, `Avia`, `Aeva`, `OS1`, `HDL64`).
    pattern: rng -> RayPattern of one frame (rng is used by patterns that change per frame, e.g.
    Avia tau).
    min_range_m / max_range_m: hard limits of a return.
    ref_range_m: range at which a 10 % Lambertian target at normal incidence is still detected; a
    target of
        reflectivity rho at incidence cosine c is detected up to ref_range_m * sqrt(rho c / 0.1).
    range_noise_m: sigma of the Gaussian range noise.
    dropout: random loss of returns (calibrated so frames hold as many returns as the real sensor).
    channels: number of beams / lines; fov_*_deg: (min, max) of the emitted pattern.
    emitted_per_frame / real_returns_per_frame: slots per frame and returns a real frame holds
    (SENSORS.md).
    """

    name: str
    model: str
    pattern: Callable[[np.random.Generator], RayPattern]
    min_range_m: float
    max_range_m: float
    ref_range_m: float
    range_noise_m: float
    dropout: float
    channels: int
    fov_azimuth_deg: tuple[float, float]
    fov_elevation_deg: tuple[float, float]
    emitted_per_frame: int
    real_returns_per_frame: tuple[int, int]
    spinning: bool
    random_pattern: bool = (
        False  # True when the rays change from frame to frame (Avia); else cached
    )
    notes: str = ""
    extra: dict = field(default_factory=dict)


def directions_from_angles(azimuth_rad: np.ndarray, elevation_rad: np.ndarray) -> np.ndarray:
    """(M,) azimuth (atan2(y, x)) and elevation -> (M, 3) unit vectors, x forward, y left, z up."""
    cos_el = np.cos(elevation_rad)
    return np.stack(
        [cos_el * np.cos(azimuth_rad), cos_el * np.sin(azimuth_rad), np.sin(elevation_rad)], axis=1
    )
