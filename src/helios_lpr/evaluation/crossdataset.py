"""Long-term / unseen-sensor evaluation (PROTOCOL.md 4.6): queries from another dataset root (e.g.
MulRan KAIST01 with an OS1-64) against a HeLiPR-layout database (KAIST04-Ouster).

1. both roots' poses are brought into one frame: ``alignment`` (4x4) maps the query world frame into
   the database world frame (the paper aligns the two ground truths with ELite; pass that
   transform);
2. candidate pairs = query/database scans whose aligned 2-D positions are within ``gate_m``;
3. every scan is moved to the (database) world frame and voxelised once; each candidate pair gets
   Eq. 3 (`helios_lpr.overlap.overlap`'s steps: voxelise, directed match counts,
   `overlap_from_counts`);
4. the overlaps fill a matrix over a combined location (rows = query, cols = database) and
   `evaluate` runs every (database folder, query folder) pair as an inter pair (no temporal
   exclusion).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from helios_lpr.config import EvalConfig
from helios_lpr.evaluation.protocol import EvaluationResult, evaluate
from helios_lpr.types import FolderName, Location


@dataclass
class CrossOverlap:
    """OverlapMatrix-shaped result over the combined location (query rows x database cols)."""

    matrix: sp.csr_matrix
    names: list[str]
    counts: list[int]
    location: Location
    database_folders: list[str]
    query_folders: list[str]


def combine_locations(database: Location, queries: Location) -> Location:
    """One location holding both roots' folders (sorted names); folder names must not collide."""
    clash = set(database.names) & set(queries.names)
    if clash:
        raise ValueError(f"folders {sorted(clash)} exist in both the database and the query root")
    sequences = sorted([*database.sequences, *queries.sequences], key=lambda s: s.name)
    return Location(database.place, sequences)


def _poses(location: Location, alignment: np.ndarray) -> np.ndarray:
    from helios_lpr.overlap.matrix import world_poses

    return np.einsum("ij,njk->nik", alignment, world_poses(location))  # (N, 4, 4)


def cross_overlap(
    database: Location,
    queries: Location,
    alignment: np.ndarray | None = None,
    voxel_m: float = 4.0,
    tau_m: float | None = None,
    gate_m: float = 200.0,
    scan_loader: Callable[[Path], np.ndarray] | None = None,
    progress: bool = False,
) -> CrossOverlap:
    """Overlaps between every query scan and every database scan within ``gate_m`` (Eq. 3)."""
    from tqdm import tqdm

    from helios_lpr.overlap.matrix import default_loader
    from helios_lpr.overlap.overlap import (
        count_matches,
        overlap_from_counts,
        resolve_tau,
        voxelise,
    )

    alignment = np.eye(4) if alignment is None else np.asarray(alignment, dtype=np.float64)
    if alignment.shape != (4, 4) or not np.isfinite(alignment).all():
        raise ValueError(f"alignment must be a finite 4x4 matrix, got shape {alignment.shape}")
    tau = resolve_tau(voxel_m, tau_m)
    loader = scan_loader or default_loader
    db_poses, q_poses = _poses(database, np.eye(4)), _poses(queries, alignment)
    db_paths = [p for s in database.sequences for p in s.scan_paths]
    q_paths = [p for s in queries.sequences for p in s.scan_paths]
    near = cKDTree(db_poses[:, :2, 3]).query_ball_point(q_poses[:, :2, 3], r=gate_m)

    cache: dict[int, tuple[np.ndarray, cKDTree]] = {}

    def db_cloud(j: int) -> tuple[np.ndarray, cKDTree]:
        if j not in cache:
            cache[j] = _world_voxels(loader(db_paths[j]), db_poses[j], voxel_m, voxelise)
        return cache[j]

    rows, cols, vals = [], [], []
    for i in tqdm(range(len(q_paths)), desc="cross overlap", unit="query", disable=not progress):
        if not near[i]:
            continue
        vq, tq = _world_voxels(loader(q_paths[i]), q_poses[i], voxel_m, voxelise)
        for j in sorted(near[i]):
            vd, td = db_cloud(j)
            m_qd = int(np.count_nonzero(count_matches(td, vq, tau)))
            m_dq = int(np.count_nonzero(count_matches(tq, vd, tau)))
            value = float(overlap_from_counts(m_qd, m_dq, len(vq), len(vd)))
            if value > 0:
                rows.append(i)
                cols.append(j)
                vals.append(value)
    combined = combine_locations(database, queries)
    q_global = _global_rows(combined, queries)
    db_global = _global_rows(combined, database)
    n = len(combined)
    matrix = sp.csr_matrix(
        (
            np.asarray(vals, np.float32),
            (q_global[np.asarray(rows, np.int64)], db_global[np.asarray(cols, np.int64)]),
        ),
        shape=(n, n),
    )
    return CrossOverlap(
        matrix,
        combined.names,
        [len(s) for s in combined.sequences],
        combined,
        database.names,
        queries.names,
    )


def _world_voxels(points_m: np.ndarray, pose: np.ndarray, voxel_m: float, voxelise) -> tuple:
    xyz = np.asarray(points_m, dtype=np.float64)[:, :3]
    world = xyz @ pose[:3, :3].T + pose[:3, 3]  # (N, 3) sensor -> world
    vox = voxelise(world, voxel_m)
    return vox, cKDTree(vox)


def _global_rows(combined: Location, part: Location) -> np.ndarray:
    """Global row in ``combined`` of each row of ``part`` (in part's own global order)."""
    return np.concatenate(
        [
            np.arange(combined.slice_of(s.name).start, combined.slice_of(s.name).stop)
            for s in part.sequences
        ]
    ).astype(np.int64)


def evaluate_cross_dataset(
    descriptors: Mapping[str, np.ndarray],
    overlap: CrossOverlap,
    config: EvalConfig | None = None,
    retriever: Any = None,
    method: str | None = None,
) -> EvaluationResult:
    """Recall@N of every (database folder, query folder) pair of a `cross_overlap` (all inter)."""
    pairs = [(d, q) for d in overlap.database_folders for q in overlap.query_folders]
    return evaluate(
        descriptors,
        overlap,
        overlap.location,
        config,
        retriever,
        pairs=pairs,
        groups={
            overlap.location.place: sorted({FolderName.parse(n).session for n in overlap.names})
        },
        method=method,
    )
