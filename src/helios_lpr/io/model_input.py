"""Scans in metres -> the network's input: benchmark points in /100 units (no torch here, so the
ONNX deployment path, `helios_lpr.deploy.OnnxDescriber`, runs without it)."""

from __future__ import annotations

import numpy as np

BENCHMARK_POINTS = 8192
BENCHMARK_RANGE_M = 100.0
BENCHMARK_SCALE_M = 100.0  # benchmark units = metres / 100
READY_LIMIT_M = 1.0e4  # --no-preprocess: farther points are a unit or format error, not a scan


def to_model_input(
    scan_m: np.ndarray,
    rng: np.random.Generator,
    preprocess: bool = True,
    source: str | None = None,
    voxel_search: str = "linear",
) -> np.ndarray:
    """(N, 3|4) metres -> (M, 3) float32 benchmark units.

    With ``preprocess`` the benchmark steps run (crop 100 m, 8192 points, / 100), except for scans
    that already are 8192 points within 100 m (benchmark files): downsampling them again would
    change them. ``voxel_search``: the target-size search of ``to_benchmark``, "linear" (the
    toolbox's walk, the default) or "bisect" (as ``helios prepare`` uses: the same output on the
    real samples, 1.3-6.6x faster; the walk takes 60-210 ms on a raw scan, docs/BENCHMARKS.md).
    """
    points = np.asarray(scan_m)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        where = f"{source}: " if source else ""
        raise ValueError(
            f"{where}expected (N, 3) or (N, 4) points in metres, got shape {points.shape}"
        )
    xyz = points[:, :3].astype(np.float64)
    if not preprocess:
        _check_ready(xyz, source)
        return (xyz / BENCHMARK_SCALE_M).astype(np.float32)
    in_range = np.einsum("ij,ij->i", xyz, xyz) <= BENCHMARK_RANGE_M**2
    if len(xyz) == BENCHMARK_POINTS and bool(in_range.all()) and np.isfinite(xyz).all():
        return (xyz / BENCHMARK_SCALE_M).astype(np.float32)
    from helios_lpr.io.preprocess import to_benchmark

    bench = to_benchmark(
        points,
        rng,
        max_range_m=BENCHMARK_RANGE_M,
        n_points=BENCHMARK_POINTS,
        scale_m=BENCHMARK_SCALE_M,
        intensity_full_scale=1.0,
        source=source,
        search=voxel_search,
    )  # (8192, 4) in /100 units
    return np.ascontiguousarray(bench[:, :3], dtype=np.float32)


def _check_ready(xyz_m: np.ndarray, source: str | None) -> None:
    """A scan passed without preprocessing must be finite and no farther than READY_LIMIT_M: the
    networks quantise /100 coordinates to int64 voxels, which 1e30 m would overflow silently."""
    where = f"{source}: " if source else ""
    if not np.isfinite(xyz_m).all():
        raise ValueError(f"{where}points contain NaN or inf; drop --no-preprocess (it skips that "
                         "filtering) or clean the scan")
    farthest_m = float(np.abs(xyz_m).max()) if len(xyz_m) else 0.0
    if farthest_m > READY_LIMIT_M:
        raise ValueError(
            f"{where}a coordinate of {farthest_m:.3g} m is beyond {READY_LIMIT_M:.0f} m: not a "
            f"benchmark-ready scan in metres (wrong --fmt?); drop --no-preprocess to crop at "
            f"{BENCHMARK_RANGE_M:.0f} m"
        )
