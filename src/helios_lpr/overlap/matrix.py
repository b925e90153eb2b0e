"""The overlap matrix of one location in the benchmark's global order (PROTOCOL.md 1.4, NETWORK 5).

Steps (the cost grows with the number of pairs inside the gate, not with N^2):
  1. poses -> world positions; candidate pairs = pose translations within ``gate_m`` in 2-D (a
     KD-tree over positions; farther pairs are 0 without computing: the authors' 200 m gate);
  2. every scan is read, moved to the world frame and voxelised once;
  3. for each scan t (the "destination"): one KD-tree over its centroids, built once, and one
     vectorised query with the centroids of all its candidate partners; an occupancy grid of t
     (cells tau / 4 wide) settles most points first: a centroid in a nearby cell is a sure match,
     none within reach a sure miss (exact cell-distance bounds); the rest go to the KD-tree;
     this gives the counts m(s -> t) for all partners s at once;
  4. Eq. 3 per pair from m(s -> t), m(t -> s) and the voxelised sizes, written to (s, t), (t, s).
Destinations are processed in chunks by a thread pool (cKDTree queries release the GIL), so memory
is the voxelised clouds plus one chunk of queries.

Row shards (``shard=(i, n)``) compute rows ``[i N / n, (i + 1) N / n)`` (every column) and can run
on different machines; ``merge_shards`` adds them back together.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from helios_lpr.overlap.overlap import match_radius, overlap_from_counts, resolve_tau, voxelise
from helios_lpr.types import Location

ScanLoader = Callable[[Path], np.ndarray]


@dataclass
class OverlapMatrix:
    """Overlaps of one location: ``matrix[query, database]`` (CSR float32, no zeros, diagonal 1).

    names: folder names in global order; counts: scans per folder (rows of folder s start at
    ``offsets[s]``). ``shard = (i, n)`` when only the rows of shard i of n are filled ((0, 1) =
    complete). voxel_m / tau_m / gate_m record how it was computed (NaN when unknown, e.g. read from
    benchmark text).
    """

    matrix: sp.csr_matrix
    names: list[str]
    counts: list[int]
    place: str = ""
    voxel_m: float = float("nan")
    tau_m: float = float("nan")
    gate_m: float = float("nan")
    shard: tuple[int, int] = (0, 1)
    offsets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.counts = [int(c) for c in self.counts]
        self.names = [str(n) for n in self.names]
        if len(self.names) != len(self.counts):
            raise ValueError(
                f"OverlapMatrix: {len(self.names)} names but {len(self.counts)} counts"
            )
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        n = int(self.offsets[-1])
        if self.matrix.shape != (n, n):
            raise ValueError(
                f"OverlapMatrix: matrix shape {self.matrix.shape} but the folders hold {n} scans"
            )
        self.matrix = sp.csr_matrix(self.matrix, dtype=np.float32)
        self.matrix.sort_indices()

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def row(self, i: int) -> np.ndarray:
        """Dense (N,) float32 overlaps of query ``i`` with every database scan."""
        return self.matrix.getrow(i).toarray().ravel()

    def rows(self) -> range:
        """Global rows this (possibly sharded) matrix holds."""
        return range(*shard_rows(len(self), self.shard))


def shard_rows(n: int, shard: tuple[int, int]) -> tuple[int, int]:
    """Row range ``[start, stop)`` of shard ``i`` of ``k`` (0 <= i < k): contiguous, sizes differ by
    <= 1."""
    i, k = shard
    if not (k >= 1 and 0 <= i < k):
        raise ValueError(f"shard {i}/{k}: need 0 <= i < n")
    return (i * n) // k, ((i + 1) * n) // k


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> (i, n) with 0 <= i < n."""
    head, sep, tail = text.partition("/")
    try:
        shard = (int(head), int(tail))
    except ValueError:
        shard = None
    if not sep or shard is None:
        raise ValueError(f"shard {text!r} is not of the form i/n (e.g. 0/4)")
    shard_rows(0, shard)
    return shard


def world_poses(location: Location) -> np.ndarray:
    """(N, 4, 4) sensor -> world poses in global order; ValueError naming the folder when they are
    unusable."""
    blocks = []
    for seq in location.sequences:
        where = seq.root if seq.root is not None else seq.name
        if seq.poses is None:
            raise ValueError(
                f"{where}: no poses (poses.csv) for its {len(seq)} scans; the overlap needs them"
            )
        poses = np.asarray(seq.poses, dtype=np.float64)
        if poses.shape != (len(seq), 4, 4):
            raise ValueError(
                f"{where}: {poses.shape[0] if poses.ndim else 0} poses for {len(seq)} scans "
                f"(shape {poses.shape})"
            )
        if not np.all(np.isfinite(poses)):
            raise ValueError(f"{where}: poses contain NaN/inf")
        blocks.append(poses)
    return np.concatenate(blocks) if blocks else np.zeros((0, 4, 4))


def candidate_pairs(positions_xy: np.ndarray, gate_m: float) -> np.ndarray:
    """(P, 2) int64 pairs i < j whose 2-D distance is <= ``gate_m`` (sorted), from a KD-tree over
    positions."""
    if len(positions_xy) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = cKDTree(positions_xy).query_pairs(gate_m * (1 + 1e-9) + 1e-9, output_type="ndarray")
    pairs = np.sort(pairs.astype(np.int64), axis=1)
    # One exact rule for the boundary, shared with the naive reference (benchmarks/overlap.py).
    pairs = pairs[within_gate(positions_xy[pairs[:, 0]], positions_xy[pairs[:, 1]], gate_m)]
    order = np.lexsort((pairs[:, 1], pairs[:, 0]))
    return pairs[order]


def within_gate(a_xy: np.ndarray, b_xy: np.ndarray, gate_m: float) -> np.ndarray:
    """Whether 2-D positions are at most ``gate_m`` apart (squared distances, no sqrt)."""
    d = np.asarray(a_xy, dtype=np.float64) - np.asarray(b_xy, dtype=np.float64)
    return d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] <= gate_m * gate_m


def default_loader(path: Path) -> np.ndarray:
    """Benchmark scan in metres, sensor frame (``helios_lpr.io.load_scan(path, "benchmark")``)."""
    from helios_lpr.io import load_scan

    return load_scan(path, "benchmark")


@dataclass
class _Clouds:
    """Voxelised world-frame clouds of the scans in use, concatenated: scan s =
    points[start[s]:start[s+1]]."""

    points: np.ndarray  # (P, 3) float64 centroids, each scan's sorted by cell x
    cells: np.ndarray  # (P, 3) int32 cell of each centroid, cells tau / 4 wide (pre-filter)
    start: np.ndarray  # (N + 1,) int64
    sizes: np.ndarray  # (N,) int64 voxelised counts
    xkey: np.ndarray  # (P,) int64 scan << 32 | cell x: ascending, to cut x ranges by bisection


def overlap_matrix(
    location: Location,
    voxel_m: float = 4.0,
    tau_m: float | None = None,
    gate_m: float = 200.0,
    workers: int = 0,
    shard: tuple[int, int] | None = None,
    progress: bool = True,
    chunk_rows: int = 64,
    scan_loader: ScanLoader | None = None,
) -> OverlapMatrix:
    """Eq. 3 for every pair of scans of ``location`` within ``gate_m`` (2-D pose distance), else 0.

    Scans are read with ``scan_loader`` (default ``helios_lpr.io.load_scan(path, "benchmark")``,
    metres in the sensor frame) and moved to the world frame with ``Sequence.poses``. ``workers``
    threads (0 = all cores); ``shard=(i, n)`` fills only the rows of shard i. Entries equal
    ``float32(overlap(a, b))``.
    """
    tau = resolve_tau(voxel_m, tau_m)
    if not gate_m > 0:
        raise ValueError(f"overlap gate must be > 0 m, got {gate_m}")
    shard = (0, 1) if shard is None else shard
    n = len(location)
    row_lo, row_hi = shard_rows(n, shard)
    poses = world_poses(location)  # (N, 4, 4)
    paths = [p for seq in location.sequences for p in seq.scan_paths]
    workers = workers if workers > 0 else (os.cpu_count() or 1)

    pairs = candidate_pairs(poses[:, :2, 3], gate_m)
    in_shard = lambda idx: (idx >= row_lo) & (idx < row_hi)  # noqa: E731
    pairs = pairs[in_shard(pairs[:, 0]) | in_shard(pairs[:, 1])]
    needed = np.zeros(n, dtype=bool)
    needed[pairs.ravel()] = True
    clouds = _voxelise_all(
        paths, poses, needed, voxel_m, tau, scan_loader or default_loader, workers, progress
    )

    # Directed work: for pair (i, j), m(i -> j) is counted at destination j and m(j -> i) at i.
    src = np.concatenate([pairs[:, 0], pairs[:, 1]])
    dst = np.concatenate([pairs[:, 1], pairs[:, 0]])
    order = np.lexsort((src, dst))
    src, dst = src[order], dst[order]
    matches = _count_all(clouds, src, dst, tau, workers, chunk_rows, progress)

    values = _pair_values(pairs, src, dst, matches, clouds.sizes)  # (P,) float32
    matrix = _assemble(n, pairs, values, row_lo, row_hi)
    return OverlapMatrix(
        matrix,
        location.names,
        [len(s) for s in location.sequences],
        location.place,
        float(voxel_m),
        float(tau),
        float(gate_m),
        shard,
    )


def _voxelise_all(
    paths: list[Path],
    poses: np.ndarray,
    needed: np.ndarray,
    voxel_m: float,
    tau_m: float,
    loader: ScanLoader,
    workers: int,
    progress: bool,
) -> _Clouds:
    """Read, transform and voxelise each needed scan once (threads: file reads and sorts release the
    GIL)."""
    from tqdm import tqdm

    def one(i: int) -> np.ndarray:
        scan = np.asarray(loader(paths[i]))
        if scan.ndim != 2 or scan.shape[1] < 3:
            raise ValueError(f"{paths[i]}: scan must be (N, 3+) points, got shape {scan.shape}")
        xyz = scan[:, :3].astype(np.float64) @ poses[i, :3, :3].T + poses[i, :3, 3]  # (N, 3) world
        centroids = voxelise(xyz, voxel_m)
        # Order inside a scan does not change Eq. 3; sorting by cell x lets a destination take
        # each partner's points within its x range as one slice.
        return centroids[np.argsort(np.floor(centroids[:, 0] / cell_m), kind="stable")]

    cell_m = tau_m * CELL_FRACTION
    todo = np.flatnonzero(needed)
    clouds: list[np.ndarray] = [np.zeros((0, 3))] * len(paths)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        bar = tqdm(total=len(todo), desc="voxelise", unit="scan", disable=not progress)
        for i, cloud in zip(todo, pool.map(one, todo), strict=False):
            clouds[i] = cloud
            bar.update(1)
        bar.close()
    sizes = np.array([len(c) for c in clouds], dtype=np.int64)
    points = np.concatenate(clouds) if len(clouds) else np.zeros((0, 3))
    cells = np.floor(points / cell_m)
    if len(cells) and np.abs(cells).max() >= 2**30:
        raise ValueError(f"world coordinates up to {np.abs(points).max():.3g} m: too far from 0")
    cells = cells.astype(np.int32)  # (P, 3)
    scan_of = np.repeat(np.arange(len(sizes), dtype=np.int64), sizes)
    xkey = (scan_of << 32) | (cells[:, 0].astype(np.int64) + 2**30)
    start = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return _Clouds(points, cells, start, sizes, xkey)


def _count_all(
    clouds: _Clouds,
    src: np.ndarray,
    dst: np.ndarray,
    tau_m: float,
    workers: int,
    chunk_rows: int,
    progress: bool,
) -> np.ndarray:
    """(D,) int64 m(src[k] -> dst[k]) for directed pairs sorted by destination."""
    from tqdm import tqdm

    dests, first = np.unique(dst, return_index=True)
    bounds = np.append(first, len(dst))
    groups = [(int(dests[k]), int(bounds[k]), int(bounds[k + 1])) for k in range(len(dests))]
    chunks = [groups[k : k + chunk_rows] for k in range(0, len(groups), chunk_rows)]
    matches = np.zeros(len(dst), dtype=np.int64)

    def run(chunk: list[tuple[int, int, int]]) -> int:
        for t, lo, hi in chunk:
            matches[lo:hi] = _count_into(clouds, t, src[lo:hi], tau_m)
        return len(chunk)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        bar = tqdm(total=len(groups), desc="overlap", unit="scan", disable=not progress)
        for done in pool.map(run, chunks):
            bar.update(done)
        bar.close()
    return matches


def _count_into(clouds: _Clouds, t: int, sources: np.ndarray, tau_m: float) -> np.ndarray:
    """(S,) matches of each source scan's centroids in destination t (NN closer than tau)."""
    t_pts = clouds.points[clouds.start[t] : clouds.start[t + 1]]
    if len(t_pts) == 0:
        return np.zeros(len(sources), dtype=np.int64)
    t_cells = clouds.cells[clouds.start[t] : clouds.start[t + 1]]
    # Each source's points inside t's x range (plus the reach) are one slice: bisect the keys.
    x_lo = np.int64(t_cells[:, 0].min()) - REACH_CELLS + 2**30
    x_hi = np.int64(t_cells[:, 0].max()) + REACH_CELLS + 2**30
    first = np.searchsorted(clouds.xkey, (sources << 32) | x_lo, side="left")
    stop = np.searchsorted(clouds.xkey, (sources << 32) | x_hi, side="right")
    lengths = stop - first
    label = np.repeat(np.arange(len(sources)), lengths)  # (Q,) source of each query point
    idx = np.arange(int(lengths.sum())) + np.repeat(first - np.cumsum(lengths) + lengths, lengths)
    verdict = _grid_verdict(t_cells, clouds.cells[idx])
    counts = np.bincount(label[verdict == SURE], minlength=len(sources))
    maybe = verdict == MAYBE
    if maybe.any():
        dist, _ = cKDTree(t_pts).query(
            clouds.points[idx[maybe]], k=1, distance_upper_bound=match_radius(tau_m)
        )
        counts += np.bincount(label[maybe][dist < tau_m], minlength=len(sources))
    return counts.astype(np.int64)


NO, MAYBE, SURE = 0, 1, 2
# The pre-filter grid: cells of tau / K (a hair less: rounding in floor() cannot break the bounds).
# Two points in cells offset by d (per axis) are closer than s * sqrt(sum((|d| + 1)^2)) and farther
# than s * sqrt(sum(max(|d| - 1, 0)^2)). So a destination centroid at an offset with the first sum
# <= K^2 is a sure match (< K s < tau); with the second sum > K^2 for every centroid, a sure miss.
CELLS_PER_TAU = 4
CELL_FRACTION = (1.0 - 1e-9) / CELLS_PER_TAU
REACH_CELLS = CELLS_PER_TAU + 1


@lru_cache(maxsize=1)
def _stencils() -> tuple[np.ndarray, np.ndarray]:
    """(K_sure, 3) and (K_maybe, 3) int64 cell offsets (57 and 667 of them for K = 4)."""
    r = np.arange(-REACH_CELLS, REACH_CELLS + 1)
    d = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)  # (R^3, 3)
    k2 = CELLS_PER_TAU**2
    sure = ((np.abs(d) + 1) ** 2).sum(axis=1) <= k2
    maybe = (np.maximum(np.abs(d) - 1, 0) ** 2).sum(axis=1) <= k2
    return d[sure], d[maybe]


def _grid_verdict(t_cells: np.ndarray, q_cells: np.ndarray) -> np.ndarray:
    """(Q,) uint8 NO / MAYBE / SURE for query cells against the destination's occupied cells.

    Exact (see the stencils above); the KD-tree decides only the MAYBE points.
    """
    sure_d, maybe_d = _stencils()
    lo = t_cells.min(axis=0).astype(np.int64) - REACH_CELLS
    shape = t_cells.max(axis=0).astype(np.int64) + REACH_CELLS + 1 - lo  # (3,) box of t, in cells
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    rel_t = (t_cells - lo).astype(np.int64)  # (V, 3), every stencil offset stays inside the box
    occ = np.unique(rel_t[:, 0] * strides[0] + rel_t[:, 1] * strides[1] + rel_t[:, 2])
    flat = np.zeros(int(np.prod(shape)) + 1, dtype=np.uint8)  # last entry: outside the box
    flat[(occ[:, None] + maybe_d @ strides).ravel()] = MAYBE  # (V * K_maybe,)
    flat[(occ[:, None] + sure_d @ strides).ravel()] = SURE
    rel = q_cells.astype(np.int64) - lo  # (Q, 3)
    inside = np.all(rel.view(np.uint64) < shape.astype(np.uint64), axis=1)  # negatives wrap
    key = rel[:, 0] * strides[0] + rel[:, 1] * strides[1] + rel[:, 2]
    key[~inside] = len(flat) - 1
    return flat[key]


def _pair_values(
    pairs: np.ndarray, src: np.ndarray, dst: np.ndarray, matches: np.ndarray, sizes: np.ndarray
) -> np.ndarray:
    """(P,) float32 Eq. 3 for each unordered pair from both directed counts."""
    n = int(sizes.shape[0])
    key = src * n + dst
    order = np.argsort(key, kind="stable")
    key_sorted = key[order]

    def lookup(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        pos = np.searchsorted(key_sorted, a * n + b)
        return matches[order[pos]]

    i, j = pairs[:, 0], pairs[:, 1]
    ov = overlap_from_counts(lookup(i, j), lookup(j, i), sizes[i], sizes[j])
    return ov.astype(np.float32)


def _assemble(
    n: int, pairs: np.ndarray, values: np.ndarray, row_lo: int, row_hi: int
) -> sp.csr_matrix:
    """Symmetric CSR of the non-zero pair values plus the unit diagonal, restricted to rows [row_lo,
    row_hi)."""
    nz = values > 0
    i, j, v = pairs[nz, 0], pairs[nz, 1], values[nz]
    diag = np.arange(row_lo, row_hi)
    rows = np.concatenate([i, j, diag])
    cols = np.concatenate([j, i, diag])
    vals = np.concatenate([v, v, np.ones(len(diag), dtype=np.float32)])
    keep = (rows >= row_lo) & (rows < row_hi)
    return sp.csr_matrix((vals[keep], (rows[keep], cols[keep])), shape=(n, n), dtype=np.float32)


def merge_shards(shards: list[OverlapMatrix]) -> OverlapMatrix:
    """Add row shards ``0/n .. n-1/n`` of one location back into the complete matrix."""
    if not shards:
        raise ValueError("merge_shards: no shards given")
    first = shards[0]
    k = first.shard[1]
    seen = sorted(s.shard[0] for s in shards)
    for s in shards:
        if s.names != first.names or s.counts != first.counts:
            raise ValueError(
                f"merge_shards: shard {s.shard[0]}/{s.shard[1]} covers other folders "
                f"({s.names[:3]}...) than shard {first.shard[0]}/{k} ({first.names[:3]}...)"
            )
        if s.shard[1] != k:
            raise ValueError(
                f"merge_shards: shard {s.shard[0]}/{s.shard[1]} is not one of {k} shards"
            )
        for name in ("voxel_m", "tau_m", "gate_m"):
            a, b = getattr(s, name), getattr(first, name)
            if not (a == b or (np.isnan(a) and np.isnan(b))):
                raise ValueError(f"merge_shards: shards disagree on {name} ({a} vs {b})")
    if seen != list(range(k)):
        raise ValueError(
            f"merge_shards: need each of the shards 0..{k - 1} of {k} once, got {seen}"
        )
    total = shards[0].matrix.copy()
    for s in shards[1:]:
        total = total + s.matrix
    return OverlapMatrix(
        total.tocsr(),
        first.names,
        first.counts,
        first.place,
        first.voxel_m,
        first.tau_m,
        first.gate_m,
        (0, 1),
    )
