"""Realism measures used by the tests, the benchmark and docs/SIMULATION.md (numpy only).

- `angular_coverage`: share of angular cells (of a given size) hit by a frame inside a window.
- `centre_edge_density`: returns per deg^2 within 5 deg of the boresight over those in the 30-35 deg
ring.
- `range_histogram`: normalised histogram of log10 range, and `histogram_intersection` of two of
them.
"""

from __future__ import annotations

import numpy as np

from helios_lpr.geometry import cartesian_to_spherical


def _angles_deg(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    sph = cartesian_to_spherical(np.asarray(points)[:, :3])
    return np.rad2deg(sph[:, 1]), np.rad2deg(sph[:, 2])


def angular_coverage(
    points: np.ndarray,
    cell_deg: float = 1.0,
    azimuth_deg: tuple[float, float] = (-35.0, 35.0),
    elevation_deg: tuple[float, float] = (-25.0, 20.0),
) -> float:
    """Fraction of cell_deg x cell_deg cells of the window that hold at least one point."""
    az, el = _angles_deg(points)
    nx = int(round((azimuth_deg[1] - azimuth_deg[0]) / cell_deg))
    ny = int(round((elevation_deg[1] - elevation_deg[0]) / cell_deg))
    hist, _, _ = np.histogram2d(az, el, bins=[nx, ny], range=[azimuth_deg, elevation_deg])
    return float((hist > 0).mean())


def centre_edge_density(
    points: np.ndarray, centre_deg: float = 5.0, ring_deg: tuple[float, float] = (30.0, 35.0)
) -> float:
    """Density (points per deg^2) within `centre_deg` of the x axis over the density in the off-axis
    ring.

    Off-axis angle = angle to +x; only the lower half (elevation <= 0) of the ring is used, where
    real
    frames have returns rather than sky.
    """
    xyz = np.asarray(points)[:, :3].astype(np.float64)
    off_axis = np.rad2deg(
        np.arccos(np.clip(xyz[:, 0] / np.maximum(np.linalg.norm(xyz, axis=1), 1e-9), -1, 1))
    )
    centre = np.count_nonzero(off_axis <= centre_deg) / (np.pi * centre_deg**2)
    ring = (off_axis > ring_deg[0]) & (off_axis <= ring_deg[1]) & (xyz[:, 2] <= 0)
    ring_area = 0.5 * np.pi * (ring_deg[1] ** 2 - ring_deg[0] ** 2)
    return float(centre / max(np.count_nonzero(ring) / ring_area, 1e-9))


def range_histogram(
    points: np.ndarray, bins: int = 30, range_m: tuple[float, float] = (1.0, 200.0)
) -> np.ndarray:
    """(bins,) normalised histogram of log10 3-D range."""
    r = np.linalg.norm(np.asarray(points)[:, :3], axis=1)
    hist, _ = np.histogram(np.log10(np.clip(r, *range_m)), bins=bins, range=np.log10(range_m))
    return hist / max(hist.sum(), 1)


def histogram_intersection(a: np.ndarray, b: np.ndarray) -> float:
    """sum(min(a, b)) of two normalised histograms: 1 = same shape, 0 = disjoint."""
    return float(np.minimum(a, b).sum())
