"""Hand-made LiDAR-like scenes in metres for the handcrafted tests (no simulator needed)."""

from __future__ import annotations

import numpy as np


def scene(seed: int, n_points: int = 6000, sensor_height_m: float = 1.8) -> np.ndarray:
    """(N, 3) points of a toy place: ground disk plus seeded walls/poles, sensor frame."""
    rng = np.random.default_rng(seed)
    n_ground = n_points // 3
    radius = 60.0 * np.sqrt(rng.random(n_ground)) + 2.0
    azimuth = rng.uniform(0, 2 * np.pi, n_ground)
    ground_z = np.full(n_ground, -sensor_height_m)
    ground = np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth), ground_z], axis=1)
    parts = [ground]
    n_objects = 8
    per_object = (n_points - n_ground) // n_objects
    for _ in range(n_objects):
        centre_range = rng.uniform(5.0, 60.0)
        centre_az = rng.uniform(0, 2 * np.pi)
        centre = centre_range * np.array([np.cos(centre_az), np.sin(centre_az)])
        length, height = rng.uniform(1.0, 15.0), rng.uniform(1.0, 12.0)
        direction = rng.uniform(0, np.pi)
        t = rng.uniform(-length / 2, length / 2, per_object)
        xy = centre + t[:, None] * np.array([np.cos(direction), np.sin(direction)])
        z = rng.uniform(-sensor_height_m, height - sensor_height_m, per_object)
        parts.append(np.column_stack([xy, z]))
    return np.concatenate(parts).astype(np.float64)


def yaw(points: np.ndarray, angle_deg: float) -> np.ndarray:
    """Rotates (N, 3) points about z by ``angle_deg`` (counter-clockwise)."""
    a = np.deg2rad(angle_deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return points @ rot.T
