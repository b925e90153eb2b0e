"""load_scan throughput per format against np.fromfile of the same bytes (ratio printed).

Each format gets one synthetic file of a realistic record count (finite random values) in a
temporary directory; calls alternate between the reader and the reference so load drift on a shared
machine hits both alike. Reported: median seconds per call, points/s, and ratio = load_scan /
np.fromfile(uint8).

A second table times ``preprocess.to_benchmark`` on the real sample scans (when present) with the
toolbox's linear voxel-size search against ``search="bisect"`` (ratio = linear / bisect, and whether
both chose the same voxel size).

    python benchmarks/readers.py [--repeats 15]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from helios_lpr.io import RECORD_DTYPES, load_scan
from helios_lpr.io.preprocess import crop_range, to_benchmark, voxel_size_for

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
REAL_SCANS = {
    "kitti": "kitti/hdl64_000000.bin",
    "aeva": "helipr_aeva/000000.bin",
    "avia": "helipr_avia/000000.bin",
}

# Records per file, as in real frames (SENSORS.md): OS2-128 ~120k, VLP-16 28.8k, Avia ~12.3k, ...
SIZES = {
    "ouster": 119_682,
    "velodyne": 28_800,
    "avia": 12_320,
    "aeva29": 68_301,
    "aeva25": 68_301,
    "kitti": 123_389,
    "mulran": 65_536,
    "nclt": 69_000,
    "benchmark": 8192,
}
NAMES = {"aeva25": "1691936557946849179.bin", "aeva29": "1691936557946849180.bin"}
READ_AS = {"aeva25": "aeva", "aeva29": "aeva"}  # exercise the stamp-based layout choice


def synthetic_records(fmt: str, n: int, rng: np.random.Generator) -> np.ndarray:
    dtype = RECORD_DTYPES[fmt]
    records = np.zeros(n, dtype=dtype)
    for name in dtype.names:
        kind = dtype[name]
        if kind.kind == "f":
            records[name] = rng.uniform(-50, 50, n) if name in "xyz" else rng.uniform(0, 255, n)
        else:
            records[name] = rng.integers(0, np.iinfo(kind).max, n, endpoint=True)
    if fmt == "benchmark":
        for name in ("x", "y", "z"):
            records[name] /= 100.0
        records["intensity"] /= 255.0
    return records


def time_pair(path: Path, fmt: str, repeats: int) -> tuple[float, float]:
    reader, reference = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        load_scan(path, fmt)
        t1 = time.perf_counter()
        np.fromfile(path, dtype=np.uint8)
        t2 = time.perf_counter()
        reader.append(t1 - t0)
        reference.append(t2 - t1)
    return float(np.median(reader)), float(np.median(reference))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(
        f"{'format':10s} {'points':>8s} {'MB':>6s} {'load_scan ms':>13s} {'fromfile ms':>12s} "
        f"{'Mpts/s':>7s} {'ratio':>6s}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, n in SIZES.items():
            path = Path(tmp) / NAMES.get(fmt, f"{fmt}.bin")
            synthetic_records(fmt, n, rng).tofile(path)
            load_scan(path, READ_AS.get(fmt, fmt))  # warm the page cache and imports
            reader_s, reference_s = time_pair(path, READ_AS.get(fmt, fmt), args.repeats)
            print(
                f"{fmt:10s} {n:8d} {path.stat().st_size / 1e6:6.2f} {reader_s * 1e3:13.3f} "
                f"{reference_s * 1e3:12.3f} {n / reader_s / 1e6:7.1f} {reader_s / reference_s:6.1f}"
            )
    preprocess_table()


def preprocess_table() -> None:
    print(
        f"\n{'to_benchmark':12s} {'points':>8s} {'linear s':>9s} {'bisect s':>9s} "
        f"{'ratio':>6s} same"
    )
    for fmt, relative in REAL_SCANS.items():
        path = REAL / relative
        if not path.is_file():
            print(f"{fmt:12s} (real sample {relative} not found)")
            continue
        points = load_scan(path, fmt)
        t0 = time.perf_counter()
        to_benchmark(points, np.random.default_rng(0), intensity_full_scale=1.0)
        t1 = time.perf_counter()
        to_benchmark(points, np.random.default_rng(0), intensity_full_scale=1.0, search="bisect")
        t2 = time.perf_counter()
        xyz = crop_range(points)[:, :3]
        same = voxel_size_for(xyz, search="linear") == voxel_size_for(xyz, search="bisect")
        print(
            f"{fmt:12s} {len(points):8d} {t1 - t0:9.3f} {t2 - t1:9.3f} "
            f"{(t1 - t0) / (t2 - t1):6.1f} {same}"
        )


if __name__ == "__main__":
    main()
