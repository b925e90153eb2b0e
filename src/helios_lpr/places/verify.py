"""Geometric verification of place candidates with small_gicp (GICP, CPU).

A query cloud is registered to each candidate cloud: a coarse GICP from several yaw guesses
(candidates of a place may face any way: an opposite drive is 180 degrees off), then a fine one
from the best. The score is the fitness after alignment: inlier pairs closer than
``fine_distance_m`` over the smaller cloud's voxel count (capped at 1), i.e. the overlap of Eq. 3
measured in the direction in which it is largest. The pose is ``T_candidate_query`` (4x4): it maps
query-frame points into the candidate's sensor frame.

Degenerate clouds score 0 before any registration: too few points, or a line or a plane, told by
the spread (square roots of the covariance eigenvalues) of the cloud. A small line or disc fits
inside any scene, so its fitness would otherwise beat real matches.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class VerifyConfig:
    voxel_m: float = 1.0  # clouds are stored at this voxel size
    max_range_m: float = 100.0  # crop before downsampling (the benchmark range)
    yaw_guesses: int = 4  # initial yaws of the coarse stage, 360 / n degrees apart
    coarse_voxel_m: float = 4.0  # the coarse stage registers these voxel centroids
    coarse_distance_m: float = 4.0  # its correspondence gate
    coarse_iterations: int = 8
    fine_voxel_m: float = 2.0  # the fine stage (and the score) at this voxel size
    fine_distance_m: float = 1.0  # gate of the fine GICP and of the inlier count (the score)
    fine_iterations: int = 10
    num_neighbors: int = 10  # covariance estimation
    num_threads: int = 1
    min_points: int = 100  # fewer voxel centroids than this: not verifiable
    min_spread_m: float = 2.0  # second principal spread below this: a line
    min_thickness_m: float = 0.25  # third principal spread below this: a plane (scans: 1.5-3.3 m)


@dataclass(frozen=True)
class Registration:
    score: float  # fitness in [0, 1]
    relative_pose: np.ndarray  # (4, 4) float64 T_candidate_query
    inliers: int
    rejected: str = ""  # why the pair was not registered (a degenerate cloud), else ""


def prepare_cloud(scan_m: np.ndarray, config: VerifyConfig = VerifyConfig()) -> np.ndarray:
    """(N, 3|4) metres -> (M, 3) float64 voxel centroids within ``max_range_m``."""
    import small_gicp

    points = np.asarray(scan_m)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"expected (N, 3) or (N, 4) points in metres, got shape {points.shape}")
    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float64)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    xyz = xyz[np.einsum("ij,ij->i", xyz, xyz) <= config.max_range_m**2]
    cloud = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(xyz), config.voxel_m, 1)
    return np.ascontiguousarray(cloud.points()[:, :3], dtype=np.float64)


def degeneracy(points_m: np.ndarray, config: VerifyConfig = VerifyConfig()) -> str:
    """Why (M, 3) voxel centroids cannot be verified ("" when they can): too few, linear, planar."""
    xyz = np.asarray(points_m, dtype=np.float64)[:, :3]
    if len(xyz) < config.min_points:
        return f"{len(xyz)} points (< {config.min_points})"
    eigenvalues = np.linalg.eigvalsh(np.cov(xyz.T))  # ascending
    thickness, spread, _ = np.sqrt(np.clip(eigenvalues, 0.0, None))
    if spread < config.min_spread_m:
        return f"linear (second spread {spread:.2f} m < {config.min_spread_m} m)"
    if thickness < config.min_thickness_m:
        return f"planar (third spread {thickness:.2f} m < {config.min_thickness_m} m)"
    return ""


class _Level:
    """Voxel centroids of one resolution with covariances and a k-d tree (a GICP source/target)."""

    def __init__(self, points_m: np.ndarray, voxel_m: float, config: VerifyConfig) -> None:
        import small_gicp

        xyz = np.ascontiguousarray(np.asarray(points_m)[:, :3], dtype=np.float64)
        # (N, 3) only: small_gicp reads a 4th column as the homogeneous coordinate
        self.cloud = small_gicp.voxelgrid_sampling(small_gicp.PointCloud(xyz), voxel_m, 1)
        self.size = self.cloud.size()
        self.tree = small_gicp.KdTree(self.cloud, config.num_threads)
        small_gicp.estimate_covariances(
            self.cloud, self.tree, config.num_neighbors, config.num_threads
        )


class PreparedCloud:
    """A cloud ready for `register`: a coarse and a fine level (built once, reused per pair)."""

    def __init__(self, points_m: np.ndarray, config: VerifyConfig = VerifyConfig()) -> None:
        self.degenerate = degeneracy(points_m, config)  # "" for a cloud worth registering
        self.coarse = _Level(points_m, config.coarse_voxel_m, config)
        self.fine = _Level(points_m, config.fine_voxel_m, config)


def _yaw(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    return pose


def _align(
    target: _Level,
    source: _Level,
    init: np.ndarray,
    gate_m: float,
    iterations: int,
    config: VerifyConfig,
) -> Any:
    import small_gicp

    return small_gicp.align(
        target.cloud,
        source.cloud,
        target.tree,
        init_T_target_source=init,
        registration_type="GICP",
        max_correspondence_distance=gate_m,
        num_threads=config.num_threads,
        max_iterations=iterations,
    )


def register(
    query: PreparedCloud, candidate: PreparedCloud, config: VerifyConfig = VerifyConfig()
) -> Registration:
    """Align ``query`` (source) to ``candidate`` (target): the best yaw guess, refined."""
    for name, cloud in (("query", query), ("candidate", candidate)):
        if cloud.degenerate:
            return Registration(0.0, np.eye(4), 0, f"{name}: {cloud.degenerate}")
    levels = (query.coarse, query.fine, candidate.coarse, candidate.fine)
    if min(level.size for level in levels) < config.num_neighbors:
        return Registration(0.0, np.eye(4), 0, "too few voxels")
    coarse = [
        _align(
            candidate.coarse,
            query.coarse,
            _yaw(2.0 * np.pi * i / config.yaw_guesses),
            config.coarse_distance_m,
            config.coarse_iterations,
            config,
        )
        for i in range(config.yaw_guesses)
    ]
    best = max(coarse, key=lambda r: r.num_inliers)  # first of equals: the guesses' order
    init = np.asarray(best.T_target_source)
    fine = _align(
        candidate.fine, query.fine, init, config.fine_distance_m, config.fine_iterations, config
    )
    score = min(1.0, fine.num_inliers / min(query.fine.size, candidate.fine.size))
    pose = np.array(fine.T_target_source, dtype=np.float64)
    return Registration(float(score), pose, int(fine.num_inliers))


def rerank_order(scores: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """(K,) scores (higher is better) and descriptor distances -> (K,) order of the candidates.

    Best score first; equal scores keep the descriptor order (smaller distance first).
    """
    return np.lexsort((np.arange(len(scores)), np.asarray(distances), -np.asarray(scores)))


class LocationReranker:
    """`evaluate(reranker=...)`: re-rank each query's first ``depth`` neighbours by fitness.

    Scans are read from the location's folders (benchmark files, metres) and prepared once each;
    ``clouds`` and ``scores`` (per (query, candidate) scan pair) may be shared by the rerankers of
    several methods on one location. ``seconds`` and ``queries`` add up the verification cost
    (scan preparation included, when it happens here); ``registrations`` counts those run here.
    """

    def __init__(
        self,
        location: Any,
        depth: int = 10,
        config: VerifyConfig = VerifyConfig(),
        loader: Callable[[Path], np.ndarray] | None = None,
        clouds: dict[tuple[str, int], PreparedCloud] | None = None,
        scores: dict[tuple[str, int, str, int], float] | None = None,
    ) -> None:
        if depth < 1:
            raise ValueError(f"rerank depth must be >= 1, got {depth}")
        self.location, self.depth, self.config = location, depth, config
        self._loader = loader
        self._clouds = {} if clouds is None else clouds  # (folder, row) -> prepared cloud
        self._scores = {} if scores is None else scores  # (q folder, row, db folder, row) -> score
        self.seconds, self.cpu_seconds, self.queries, self.registrations = 0.0, 0.0, 0, 0

    def _cloud(self, folder: str, row: int) -> PreparedCloud:
        key = (folder, int(row))
        if key not in self._clouds:
            if self._loader is None:
                from helios_lpr.io import load_scan

                self._loader = lambda path: load_scan(path, "benchmark")
            seq = self.location.sequences[self.location.names.index(folder)]
            scan_m = self._loader(seq.scan_paths[int(row)])
            self._clouds[key] = PreparedCloud(prepare_cloud(scan_m, self.config), self.config)
        return self._clouds[key]

    def __call__(
        self, database: str, query: str, query_rows: np.ndarray, candidates: np.ndarray
    ) -> np.ndarray:
        """(Q,) query rows, (Q, K) database rows (-1 = none) -> (Q, K) column order."""
        start, start_cpu = time.perf_counter(), time.process_time()
        orders = np.empty(candidates.shape, np.int64)
        for i, (row, cand) in enumerate(zip(query_rows, candidates, strict=True)):
            scores = np.full(len(cand), -np.inf)  # missing candidates stay last
            for j, c in enumerate(cand):
                if c >= 0:
                    scores[j] = self._score(query, int(row), database, int(c))
            orders[i] = rerank_order(scores, np.arange(len(cand), dtype=np.float64))
        self.seconds += time.perf_counter() - start
        self.cpu_seconds += time.process_time() - start_cpu
        self.queries += len(query_rows)
        return orders

    def _score(self, query: str, row: int, database: str, candidate: int) -> float:
        key = (query, row, database, candidate)
        if key not in self._scores:
            source, target = self._cloud(query, row), self._cloud(database, candidate)
            self._scores[key] = register(source, target, self.config).score
            self.registrations += 1
        return self._scores[key]

    @property
    def ms_per_query(self) -> float:
        """Wall time per query."""
        return 1e3 * self.seconds / self.queries if self.queries else float("nan")

    @property
    def cpu_ms_per_query(self) -> float:
        """CPU time per query (this process): the cost on a machine shared with other work."""
        return 1e3 * self.cpu_seconds / self.queries if self.queries else float("nan")
