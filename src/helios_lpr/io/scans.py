"""``load_scan(path, fmt) -> (N, 4) float32``: x, y, z in metres (sensor frame), intensity 0-1.

What each format returns (records are decoded with NumPy structured dtypes, see `records`):

| fmt | points | intensity in [0, 1] |
|---|---|---|
| ouster, velodyne | every record | intensity f32: min(I, 256) / 256 |
| avia | every record | reflectivity u8 / 256 |
| aeva (aeva25, aeva29) | every record | reflectivity f32: clip(R, 0, 256) / 256 (*) |
| kitti | every record | reflectance, clipped to [0, 1] |
| mulran | records with x = y = z = 0 dropped (empty slots) | intensity f32: min(I, 256) / 256 |
| nclt | every record, metres = raw u16 x 0.005 - 100 (**) | intensity u8 / 256 |
| benchmark | stored xyz x 100 (8192 unless ``benchmark_points=None``) | as stored, in [0, 1] |

(*) the 29-byte layout's dB-like ``intensity`` stays available through ``load_records``.
(**) read unsigned (up to +227.675 m; signed int16 would corrupt values above ~64 m), then turned
from the z-down sensor frame to x forward, y left, z up: (x, -y, -z).

The /256 scaling makes ``preprocess.to_benchmark(points, rng, intensity_full_scale=1.0)`` reproduce
the toolbox's normalisation of the raw values (which treats 256 as full scale and clips above it).

Bad input: a missing file, a size that is not a whole number of records, or a benchmark file without
8192 points raises ScanFormatError naming the file, the record size and what was found. Records with
a NaN/inf coordinate or intensity are **dropped** (never returned as NaN); `count_non_finite`
reports how many a file has. An empty file gives a (0, 4) array; the benchmark preprocessing then
raises.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from helios_lpr.io.errors import ScanFormatError
from helios_lpr.io.records import load_records, resolve_format

RAW_FULL_SCALE = 256.0
NCLT_SCALE_M = 0.005
NCLT_OFFSET_M = -100.0
BENCHMARK_SCALE_M = 100.0

# Which record field becomes the intensity column, per concrete layout.
_INTENSITY_FIELD = {
    "ouster": "intensity",
    "velodyne": "intensity",
    "avia": "reflectivity",
    "aeva25": "reflectivity",
    "aeva29": "reflectivity",
    "kitti": "intensity",
    "mulran": "intensity",
    "benchmark": "intensity",
    "nclt": "intensity",
}
_UNIT_INTENSITY = {"kitti", "benchmark"}  # already in [0, 1]


def load_scan(path: str | Path, fmt: str, benchmark_points: int | None = 8192) -> np.ndarray:
    """Read one scan file as (N, 4) float32: metres and intensity in [0, 1] (module docstring)."""
    path = Path(path)
    layout = resolve_format(path, fmt)
    records = load_records(path, layout)
    if layout == "benchmark" and benchmark_points is not None and len(records) != benchmark_points:
        raise ScanFormatError(
            f"{path}: benchmark scans hold {benchmark_points} points x 16 bytes "
            f"({benchmark_points * 16} bytes); found {len(records)} points"
        )
    points = records_to_points(records, layout)
    if np.isfinite(points).all():  # the common case: one fast reduction over the whole block
        return points
    return np.compress(finite_rows(points), points, axis=0)


def records_to_points(records: np.ndarray, layout: str) -> np.ndarray:
    """Records of ``layout`` -> (N, 4) float32 metres + intensity in [0, 1] (may hold NaN)."""
    with np.errstate(over="ignore", invalid="ignore"):  # overflow -> inf, dropped by the caller
        return _decode(records, layout)


def _decode(records: np.ndarray, layout: str) -> np.ndarray:
    points = np.empty((len(records), 4), dtype=np.float32)  # (N, 4)
    if layout == "nclt":
        for column, field in enumerate(("x", "y", "z")):
            points[:, column] = records[field].astype(np.float32) * NCLT_SCALE_M + NCLT_OFFSET_M
        points[:, 1:3] *= -1.0  # z-down sensor frame -> x forward, y left, z up
    elif records.dtype.itemsize % 4:  # packed odd-sized records: fields are unaligned
        points[:, :3] = _leading_xyz(records)
    else:
        for column, field in enumerate(("x", "y", "z")):
            points[:, column] = records[field]
    if layout == "benchmark":
        points[:, :3] *= BENCHMARK_SCALE_M
    intensity = records[_INTENSITY_FIELD[layout]].astype(np.float32)
    if layout not in _UNIT_INTENSITY:
        intensity /= RAW_FULL_SCALE
    # inf -> NaN before the clip (which would turn it into 0 or 1), so the caller drops the point
    intensity[~np.isfinite(intensity)] = np.nan
    points[:, 3] = np.clip(intensity, 0.0, 1.0)
    if layout == "mulran":
        # empty slots are stored as zeros; column-wise tests beat a small-axis reduction
        returns = (points[:, 0] != 0) | (points[:, 1] != 0) | (points[:, 2] != 0)
        if not returns.all():
            points = np.compress(returns, points, axis=0)
    return points


def _leading_xyz(records: np.ndarray) -> np.ndarray:
    """x, y, z float32 at byte offsets 0, 4, 8 of every record -> (N, 3) float32.

    Copying the first 12 bytes of each packed record and reinterpreting them is several times faster
    than three strided, unaligned field copies (26-byte Ouster records).
    """
    fields = records.dtype.fields
    assert all(fields[name][1] == 4 * i for i, name in enumerate("xyz"))  # layout invariant
    raw = records.view(np.uint8).reshape(len(records), records.dtype.itemsize)  # (N, record bytes)
    return np.ascontiguousarray(raw[:, :12]).view("<f4")  # (N, 3)


def count_non_finite(path: str | Path, fmt: str) -> int:
    """How many records of a file ``load_scan`` drops for a NaN/inf coordinate or intensity."""
    layout = resolve_format(path, fmt)
    points = records_to_points(load_records(path, layout), layout)
    return int(np.count_nonzero(~finite_rows(points)))


def finite_rows(points: np.ndarray) -> np.ndarray:
    """(N, C) -> (N,) bool, True where every value of the row is finite."""
    keep = np.isfinite(points[:, 0])
    for column in range(1, points.shape[1]):
        keep &= np.isfinite(points[:, column])
    return keep
