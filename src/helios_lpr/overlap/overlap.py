"""Eq. 3 of the paper: the overlap between two clouds that are already in one world frame.

    O^(P1, P2) = 2 * #{p in P1 : NN(p, P2) < tau} / (N1 + N2)
    O(P1, P2)  = min(1, max(O^(P1, P2), O^(P2, P1)))

as the authors' tool computes it (NETWORK.md 5): both clouds are voxelised first (one centroid per
occupied ``voxel_m`` cell, PCL VoxelGrid semantics: cells ``floor(p / voxel_m)`` of the world
frame), N1 and N2 are the voxelised counts, a match is a nearest neighbour strictly closer than
``tau`` (default 1.5 x voxel).

The matrix code (`matrix.py`) uses the same steps (`voxelise`, a KD-tree query,
`overlap_from_counts`), so a matrix entry equals ``float32(overlap(a, b))`` bit for bit.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from helios_lpr.geometry import voxel_centroids

TAU_FACTOR = 1.5  # tau = 1.5 x voxel (paper, Sec. III-C)


def resolve_tau(voxel_m: float, tau_m: float | None) -> float:
    """The match radius: ``tau_m`` if given, else 1.5 x ``voxel_m``; both must be > 0."""
    if not voxel_m > 0:
        raise ValueError(f"overlap voxel size must be > 0 m, got {voxel_m}")
    tau = TAU_FACTOR * voxel_m if tau_m is None else float(tau_m)
    if not tau > 0:
        raise ValueError(f"overlap tau must be > 0 m, got {tau}")
    return tau


def voxelise(points_m: np.ndarray, voxel_m: float = 4.0) -> np.ndarray:
    """(N, 3+) world-frame points in metres -> (V, 3) float64 voxel centroids (xyz only).

    Rows come out in ascending voxel order, so the result is deterministic for a given cloud.
    """
    points = np.asarray(points_m)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+) metres, got shape {points.shape}")
    if len(points) == 0:
        return np.zeros((0, 3), dtype=np.float64)
    xyz = points[:, :3].astype(np.float64)
    if not np.all(np.isfinite(xyz)):
        raise ValueError("points contain NaN/inf")
    return voxel_centroids(xyz, voxel_m)


def match_radius(tau_m: float) -> float:
    """Search bound for ``cKDTree.query``: a hair above tau; the strict ``d < tau`` test comes
    after."""
    return float(np.nextafter(tau_m, np.inf)) * (1.0 + 1e-9)


def count_matches(tree: cKDTree, points: np.ndarray, tau_m: float) -> np.ndarray:
    """(M,) bool: whether the nearest neighbour of each point in ``tree`` is strictly closer than
    tau."""
    if len(points) == 0 or tree.n == 0:
        return np.zeros(len(points), dtype=bool)
    dist, _ = tree.query(points, k=1, distance_upper_bound=match_radius(tau_m))
    return dist < tau_m


def overlap_from_counts(
    matches_ab: np.ndarray | int,
    matches_ba: np.ndarray | int,
    n_a: np.ndarray | int,
    n_b: np.ndarray | int,
) -> np.ndarray:
    """Eq. 3 from the match counts and voxelised sizes (arrays broadcast); 0 where both clouds are
    empty."""
    m_ab = np.asarray(matches_ab, dtype=np.float64)
    m_ba = np.asarray(matches_ba, dtype=np.float64)
    total = np.asarray(n_a, dtype=np.float64) + np.asarray(n_b, dtype=np.float64)
    safe = np.where(total > 0, total, 1.0)
    ov = np.maximum(2.0 * m_ab / safe, 2.0 * m_ba / safe)
    return np.where(total > 0, np.minimum(ov, 1.0), 0.0)


def overlap(
    a: np.ndarray, b: np.ndarray, voxel_m: float = 4.0, tau_m: float | None = None
) -> float:
    """Eq. 3 for two (N, 3+) clouds in metres, both already in the same (world) frame.

    Symmetric by construction (the max of both directions); a cloud with itself gives 1, disjoint
    clouds 0.
    """
    tau = resolve_tau(voxel_m, tau_m)
    va, vb = voxelise(a, voxel_m), voxelise(b, voxel_m)
    # Fresh trees per call: this is also the naive reference the matrix code is benchmarked against.
    m_ab = int(np.count_nonzero(count_matches(cKDTree(vb), va, tau)))
    m_ba = int(np.count_nonzero(count_matches(cKDTree(va), vb, tau)))
    return float(overlap_from_counts(m_ab, m_ba, len(va), len(vb)))
