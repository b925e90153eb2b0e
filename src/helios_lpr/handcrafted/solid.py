"""R-SOLID: the 40-d range part of SOLID (Kim et al., "Narrowing your FOV with SOLiD", 2024).

As run by the HeLiPR benchmark (``model_solid/evaluate_solid.py``; PROTOCOL.md 5): points in metres,
keep 1 m < 3-D range < 100 m, 0.1 m voxel centroids, then a (40 rings x 128 elevation bins) count
matrix over horizontal range [0, 100) m and elevation [-38.6, 38.6] deg. The per-elevation totals,
min-max normalised, weight the rings: ``r_solid = counts (40, 128) @ w (128,)``. The 60-sector angle
part of SOLID is discarded by the benchmark, and so here. Retrieval is exact Euclidean on the raw
40-d vector (the benchmark's KDTree).

The authors' bug, fixed by default: elevation indices below the lower bound are negative and NumPy
wraps them into the top bins, so points under -38.6 deg are counted as looking up. HeLiPR's sensors
stay inside +-38.6 deg (the Avia reaches -38.59), so it bites on wider sensors (an OS0's +-45 deg, a
tilted mount) and on a few points moved by undistortion. We drop them; ``wrap_below_fov=True``
reproduces the benchmark. Points above the upper bound are clamped into the top bin in both modes,
as the authors do.

Other differences from the authors' code: our voxel grid is ``floor(p / 0.1)`` (Open3D's starts at
the cloud's minimum corner), and a cloud whose per-elevation totals are all equal (empty or
degenerate) yields a zero vector where the authors divide 0 / 0 and return NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from helios_lpr.geometry import voxel_centroids
from helios_lpr.handcrafted.base import check_points


@dataclass(frozen=True)
class Solid:
    """R-SOLID descriptor; the defaults are the benchmark's HeLiPR settings."""

    name: str = "solid"
    num_rings: int = 40
    num_elevation_bins: int = 128
    fov_up_deg: float = 38.6
    fov_down_deg: float = -38.6
    max_length_m: float = 100.0  # ring extent: gap = max_length_m / num_rings = 2.5 m
    min_range_m: float = 1.0
    max_range_m: float = 100.0
    voxel_m: float | None = 0.1  # None: no voxel filter
    wrap_below_fov: bool = False  # True: the authors' negative-index wrap-around (faithful)

    @property
    def descriptor_dim(self) -> int:
        return self.num_rings

    def describe(self, points_m: np.ndarray) -> np.ndarray:
        """(N, 3|4) scan in metres -> (num_rings,) float32 R-SOLID vector."""
        xyz = self._preprocess(check_points(points_m, f"Solid.describe ({self.name})"))
        counts = self.ring_elevation_counts(xyz)  # (R, H)
        weights = _min_max(counts.sum(axis=0))  # (H,)
        return (counts @ weights).astype(np.float32)

    def _preprocess(self, xyz: np.ndarray) -> np.ndarray:
        range_sq = np.einsum("ij,ij->i", xyz, xyz)
        xyz = xyz[(range_sq > self.min_range_m**2) & (range_sq < self.max_range_m**2)]
        if self.voxel_m is not None and len(xyz):
            xyz = voxel_centroids(xyz, self.voxel_m)
        return xyz

    def ring_elevation_counts(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) preprocessed points -> (num_rings, num_elevation_bins) float64 point counts."""
        x = np.where(xyz[:, 0] == 0.0, 0.001, xyz[:, 0])  # the authors' guard, kept for parity
        y = np.where(xyz[:, 1] == 0.0, 0.001, xyz[:, 1])
        horizontal_m = np.hypot(x, y)
        elevation_deg = np.rad2deg(np.arctan2(xyz[:, 2], horizontal_m))

        gap_ring_m = self.max_length_m / self.num_rings
        gap_elevation_deg = (self.fov_up_deg - self.fov_down_deg) / self.num_elevation_bins
        ring = np.minimum(np.floor(horizontal_m / gap_ring_m), self.num_rings - 1).astype(np.int64)
        height = np.floor((elevation_deg - self.fov_down_deg) / gap_elevation_deg).astype(np.int64)
        height = np.minimum(height, self.num_elevation_bins - 1)

        below = height < 0
        if self.wrap_below_fov:
            # NumPy negative indexing; indices under -H raised IndexError, swallowed by the authors.
            keep = height >= -self.num_elevation_bins
            height = np.where(below, height + self.num_elevation_bins, height)
        else:
            keep = ~below
        flat = ring[keep] * self.num_elevation_bins + height[keep]
        counts = np.bincount(flat, minlength=self.num_rings * self.num_elevation_bins)
        return counts.reshape(self.num_rings, self.num_elevation_bins).astype(np.float64)


def _min_max(values: np.ndarray) -> np.ndarray:
    """Min-max normalisation to [0, 1]; all-equal input (0 / 0 in the authors' code) gives zeros."""
    span = values.max() - values.min()
    if span == 0:
        return np.zeros_like(values)
    return (values - values.min()) / span
