"""Training augmentations of MinkLoc3Dv2 (NETWORK.md 8), on xyz in benchmark /100 units.

Per scan: jitter, random point removal, translation, block (xy rectangle) removal, and (off by
default, not in MinkLoc3Dv2) a yaw of its own about the sensor. Per batch (one draw for all
scans): a small rotation about z, then a flip of x or y. Unlike the authors' code, removed points
are dropped rather than moved to (0, 0, 0), which would add a fake voxel at the sensor origin
(NETWORK.md bug 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    jitter_sigma: float = 0.001  # /100 units (0.1 m)
    jitter_clip: float = 0.002
    max_remove_fraction: float = 0.1
    translate_sigma: float = 0.01  # /100 units (1 m)
    block_probability: float = 0.4
    block_scale: tuple[float, float] = (0.02, 0.1)  # fraction of the xy bounding-box area
    block_aspect: tuple[float, float] = (0.3, 3.3)
    max_rotation_deg: float = 5.0
    flip_probability: float = 0.25
    # per-scan yaw, uniform in +-scan_yaw_deg about the sensor (0: off). The batch rotation turns
    # anchor and positive together; this one teaches invariance to the heading of a revisit.
    scan_yaw_deg: float = 0.0


def jitter(xyz: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    noise = np.clip(rng.normal(0.0, cfg.jitter_sigma, xyz.shape), -cfg.jitter_clip, cfg.jitter_clip)
    return xyz + noise.astype(xyz.dtype)


def remove_random_points(
    xyz: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig
) -> np.ndarray:
    fraction = rng.uniform(0.0, cfg.max_remove_fraction)
    keep = rng.random(len(xyz)) >= fraction
    return xyz[keep]


def translate(xyz: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    return xyz + rng.normal(0.0, cfg.translate_sigma, (1, 3)).astype(xyz.dtype)


def remove_block(xyz: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """With probability p, drop the points inside a random xy rectangle of the bounding box."""
    if rng.random() >= cfg.block_probability or len(xyz) == 0:
        return xyz
    lo, hi = xyz[:, :2].min(axis=0), xyz[:, :2].max(axis=0)
    size = hi - lo  # (2,)
    area = rng.uniform(*cfg.block_scale) * size[0] * size[1]
    aspect = rng.uniform(*cfg.block_aspect)
    w, h = np.sqrt(area * aspect), np.sqrt(area / aspect)
    x0 = rng.uniform(lo[0], max(lo[0], hi[0] - w))
    y0 = rng.uniform(lo[1], max(lo[1], hi[1] - h))
    inside = (xyz[:, 0] >= x0) & (xyz[:, 0] < x0 + w) & (xyz[:, 1] >= y0) & (xyz[:, 1] < y0 + h)
    return xyz[~inside]


def z_rotation(angle_rad: float) -> np.ndarray:
    """(3, 3) rotation about z."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_yaw(xyz: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Rotate about the sensor's z axis by an angle uniform in +-scan_yaw_deg."""
    angle = np.deg2rad(rng.uniform(-cfg.scan_yaw_deg, cfg.scan_yaw_deg))
    return xyz @ z_rotation(angle).astype(xyz.dtype).T


def augment_scan(xyz: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """(N, 3) -> (M, 3), M <= N; never returns an empty scan (falls back to the jittered input)."""
    if cfg.scan_yaw_deg > 0:  # no draw when off: runs without it keep their random stream
        xyz = rotate_yaw(xyz, rng, cfg)
    jittered = jitter(xyz, rng, cfg)
    kept = remove_block(remove_random_points(jittered, rng, cfg), rng, cfg)
    if len(kept) == 0:
        kept = jittered
    return translate(kept, rng, cfg)


def batch_transform(rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """One (3, 3) matrix for the whole batch: rotation about z, then flip x (p) else flip y (p)."""
    rotation = z_rotation(np.deg2rad(rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg)))
    flip = np.eye(3)
    if rng.random() < cfg.flip_probability:
        flip[0, 0] = -1.0
    elif rng.random() < cfg.flip_probability:
        flip[1, 1] = -1.0
    return flip @ rotation


def augment_batch(
    scans: list[np.ndarray], rng: np.random.Generator, cfg: AugmentConfig | None = None
) -> list[np.ndarray]:
    """Per-scan augmentations, then the shared rotation/flip; xyz (N_i, 3) float32 in /100 units."""
    cfg = cfg or AugmentConfig()
    out = [augment_scan(xyz, rng, cfg) for xyz in scans]
    transform = batch_transform(rng, cfg).astype(np.float32)
    return [(xyz @ transform.T).astype(np.float32) for xyz in out]
