"""The interface every handcrafted descriptor implements (numpy only, metres in)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class HandcraftedMethod(Protocol):
    """A handcrafted place descriptor.

    ``describe`` maps one scan in metres (sensor frame, (N, 3|4); a 4th intensity column is
    ignored) to a (D,) float32 vector. Methods whose distance is not Euclidean also define
    ``search(db (M, D), queries (Q, D), k) -> (indices (Q, k) int64, distances (Q, k) float32)``;
    the evaluation uses exact Euclidean nearest neighbours otherwise.
    """

    name: str

    def describe(self, points_m: np.ndarray) -> np.ndarray: ...


def check_points(points_m: np.ndarray, where: str) -> np.ndarray:
    """(N, 3|4) -> (N, 3) float64 xyz; a ValueError naming ``where`` on a bad shape or NaN."""
    points_m = np.asarray(points_m)
    if points_m.ndim != 2 or points_m.shape[1] not in (3, 4):
        raise ValueError(f"{where}: expected points of shape (N, 3|4), got {points_m.shape}")
    xyz = points_m[:, :3].astype(np.float64)
    if not np.all(np.isfinite(xyz)):
        raise ValueError(f"{where}: points contain NaN or inf")
    return xyz


def check_search_inputs(db: np.ndarray, queries: np.ndarray, k: int, dim: int, where: str) -> int:
    """Validates (M, D) / (Q, D) descriptors; returns the number of neighbours to return."""
    for label, arr in (("db", db), ("queries", queries)):
        if arr.ndim != 2 or arr.shape[1] != dim:
            raise ValueError(f"{where}: {label} must have shape (n, {dim}), got {arr.shape}")
    if k < 1:
        raise ValueError(f"{where}: k must be >= 1, got {k}")
    if len(db) == 0:
        raise ValueError(f"{where}: the database is empty")
    return min(k, len(db))
