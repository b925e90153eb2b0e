"""Rigid transforms, quaternions, spherical coordinates and voxel centroids (numpy + scipy only).

Conventions: poses are 4x4 homogeneous matrices mapping points of the child frame into the parent
frame (``p_parent = R p_child + t``); quaternions are scalar-last ``(qx, qy, qz, qw)`` as in the
HeLiPR ground truth, TUM files and scipy. Angles are radians here; only user-facing options use
degrees.
"""

from __future__ import annotations

import numpy as np


def quat_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) scalar-last quaternions (need not be unit) -> (..., 3, 3) rotation matrices."""
    # scipy.spatial costs ~0.5 s to import: load it on first use, not with the package
    from scipy.spatial.transform import Rotation

    quat = np.asarray(quat_xyzw, dtype=np.float64)
    flat = quat.reshape(-1, 4)  # (M, 4)
    if not np.all(np.isfinite(flat)) or np.any(np.linalg.norm(flat, axis=1) == 0):
        raise ValueError("quaternions must be finite and non-zero")
    return Rotation.from_quat(flat).as_matrix().reshape(*quat.shape[:-1], 3, 3)


def matrix_to_quat(rotation: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (qx, qy, qz, qw) with qw >= 0."""
    from scipy.spatial.transform import Rotation

    rot = np.asarray(rotation, dtype=np.float64)
    quat = Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat()  # (M, 4)
    quat[quat[:, 3] < 0] *= -1.0  # one canonical sign, so round trips compare equal
    return quat.reshape(*rot.shape[:-2], 4)


def pose_from_xyzquat(xyzquat: np.ndarray) -> np.ndarray:
    """(..., 7) rows ``x, y, z, qx, qy, qz, qw`` -> (..., 4, 4) poses."""
    values = np.asarray(xyzquat, dtype=np.float64)
    if values.shape[-1] != 7:
        raise ValueError(f"expected (..., 7) x, y, z, qx, qy, qz, qw; got shape {values.shape}")
    poses = np.zeros((*values.shape[:-1], 4, 4))
    poses[..., :3, :3] = quat_to_matrix(values[..., 3:])
    poses[..., :3, 3] = values[..., :3]
    poses[..., 3, 3] = 1.0
    return poses


def pose_to_xyzquat(poses: np.ndarray) -> np.ndarray:
    """(..., 4, 4) poses -> (..., 7) rows ``x, y, z, qx, qy, qz, qw`` (qw >= 0)."""
    poses = np.asarray(poses, dtype=np.float64)
    return np.concatenate([poses[..., :3, 3], matrix_to_quat(poses[..., :3, :3])], axis=-1)


def pose_from_rows(rows_3x4: np.ndarray) -> np.ndarray:
    """(..., 12) row-major 3x4 matrices (KITTI, MulRan) -> (..., 4, 4) poses."""
    values = np.asarray(rows_3x4, dtype=np.float64)
    if values.shape[-1] != 12:
        raise ValueError(f"expected (..., 12) row-major 3x4 values; got shape {values.shape}")
    poses = np.zeros((*values.shape[:-1], 4, 4))
    poses[..., :3, :] = values.reshape(*values.shape[:-1], 3, 4)
    poses[..., 3, 3] = 1.0
    return poses


def make_pose(
    rotation: np.ndarray | None = None, translation: np.ndarray | None = None
) -> np.ndarray:
    """4x4 pose from a 3x3 rotation (default identity) and a translation in metres (default 0)."""
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    if translation is not None:
        pose[:3, 3] = translation
    return pose


def invert_pose(poses: np.ndarray) -> np.ndarray:
    """(..., 4, 4) rigid poses -> their inverses, using R^T rather than a general matrix inverse."""
    poses = np.asarray(poses, dtype=np.float64)
    rot_t = np.swapaxes(poses[..., :3, :3], -1, -2)
    inverse = np.zeros_like(poses)
    inverse[..., :3, :3] = rot_t
    inverse[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, poses[..., :3, 3])
    inverse[..., 3, 3] = 1.0
    return inverse


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 pose to (N, 3+) points; columns after xyz (intensity, ...) are passed through.

    The result keeps the input dtype (float32 scans stay float32); the product is computed in
    float64.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise ValueError(f"pose must be 4x4, got {pose.shape}")
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+), got {points.shape}")
    out = points.copy()
    xyz = points[:, :3].astype(np.float64)
    out[:, :3] = xyz @ pose[:3, :3].T + pose[:3, 3]
    return out


def cartesian_to_spherical(xyz: np.ndarray) -> np.ndarray:
    """(N, 3) points -> (N, 3) ``range_m, azimuth_rad, elevation_rad``.

    Azimuth is atan2(y, x) in (-pi, pi], elevation atan2(z, hypot(x, y)) in [-pi/2, pi/2] (x
    forward, y left, z up; the convention of the toolbox's ``isInFOV``).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    horizontal = np.hypot(xyz[:, 0], xyz[:, 1])
    return np.stack(
        [
            np.sqrt(horizontal**2 + xyz[:, 2] ** 2),
            np.arctan2(xyz[:, 1], xyz[:, 0]),
            np.arctan2(xyz[:, 2], horizontal),
        ],
        axis=1,
    )


def spherical_to_cartesian(range_az_el: np.ndarray) -> np.ndarray:
    """(N, 3) ``range_m, azimuth_rad, elevation_rad`` -> (N, 3) xyz in metres."""
    r, az, el = np.asarray(range_az_el, dtype=np.float64).T
    return np.stack(
        [r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1
    )


def voxel_indices(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, 3) points -> (N, 3) int64 voxel indices ``floor(p / voxel_m)`` (toolbox voxel filter)."""
    if not voxel_m > 0:
        raise ValueError(f"voxel size must be > 0, got {voxel_m}")
    return np.floor(np.asarray(xyz, dtype=np.float64) / voxel_m).astype(np.int64)


class VoxelCounter:
    """Occupied-voxel keys and counts of one cloud at many voxel sizes (the toolbox's size search).

    Keeps the coordinates column-wise and their bounds, so each size costs three floors and one
    sort. Keys are ``(ix * ny + iy) * nz + iz`` of the indices ``floor(p / v)`` shifted to start at
    0; the packing is done in float64, exact while the grid has fewer than 2^53 cells (checked).
    """

    def __init__(self, xyz: np.ndarray) -> None:
        self.columns = np.ascontiguousarray(np.asarray(xyz, dtype=np.float64).T)  # (3, N)
        self.n = self.columns.shape[1]
        if self.n:
            self.low, self.high = self.columns.min(axis=1), self.columns.max(axis=1)

    def keys(self, voxel_m: float) -> np.ndarray:
        """(N,) int64 keys, equal exactly when two points share a voxel of size ``voxel_m``."""
        if not voxel_m > 0:
            raise ValueError(f"voxel size must be > 0, got {voxel_m}")
        if self.n == 0:
            return np.zeros(0, dtype=np.int64)
        offset = np.floor(self.low / voxel_m)  # floor is monotone: the smallest index per axis
        extent = np.floor(self.high / voxel_m) - offset + 1
        if np.prod(extent) >= 2.0**53:
            raise ValueError(f"voxel grid of {extent.tolist()} cells is too large to index")
        key = np.floor(self.columns[0] / voxel_m) - offset[0]
        for axis in (1, 2):
            key = key * extent[axis] + (np.floor(self.columns[axis] / voxel_m) - offset[axis])
        return key.astype(np.int64)

    def count(self, voxel_m: float) -> int:
        """Number of occupied voxels of size ``voxel_m``."""
        keys = self.keys(voxel_m)
        if len(keys) == 0:
            return 0
        keys.sort()
        return int(np.count_nonzero(keys[1:] != keys[:-1]) + 1)


def voxel_keys(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N,) int64 keys, equal exactly when two points share the voxel ``floor(p / voxel_m)``."""
    return VoxelCounter(xyz).keys(voxel_m)


def count_voxels(xyz: np.ndarray, voxel_m: float) -> int:
    """Number of occupied voxels of size ``voxel_m``."""
    return VoxelCounter(xyz).count(voxel_m)


def voxel_centroids(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """(N, C>=3) points -> (V, C) per-voxel means of every column (centroid, mean intensity...).

    Voxels are ``floor(p / voxel_m)``; rows come out in ascending voxel-key order (deterministic).
    Means are computed in float64 and returned as float64.
    """
    points = np.asarray(points)
    keys = voxel_keys(points[:, :3], voxel_m)
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)  # numpy 2 may return the input's shape
    sums = np.stack(
        [
            np.bincount(inverse, weights=col, minlength=len(counts))
            for col in points.astype(np.float64).T
        ],
        axis=1,
    )  # (V, C)
    return sums / counts[:, None]
