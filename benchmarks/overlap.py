"""Overlap matrix tool versus the naive reference, measured in the same run.

Data: synthetic posed scans (``helios_lpr.overlap.synthetic``: periodic box city, 4 sensors 0.5 m
apart driving a serpentine street path, keyframes every 5 m, legs 300 m apart), written once in
the benchmark layout under ``--data`` and reused. A size N uses the first N/4 scans of each folder
(so the path, not the density, grows with N).

Naive reference (the authors' tool, NETWORK.md 5): every pair i < j is visited; pairs within the
200 m gate are voxelised afresh and get fresh KD-trees (``helios_lpr.overlap.overlap``). At N = 2000
that takes hours, so it runs on a random sample of the gated pairs (compared value by value with the
tool's matrix) plus the full O(N^2) gate loop, and its total is extrapolated: loop time + pairs in
the gate x mean time per sampled pair. Each size of the tool runs in its own process so that its
peak RSS (ru_maxrss) is its own.

    python benchmarks/overlap.py --data /tmp/helios_overlap_bench --sizes 2000 5000 10000
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SENSORS = ("Aeva", "Avia", "Ouster", "Velodyne")


def ensure_data(root: Path, n_total: int, seed: int = 0) -> None:
    """Write (or reuse) 4 folders of n_total / 4 scans each along one serpentine path.

    The city is periodic (every 100 m block alike), so a scan depends only on the pose modulo the
    block: each distinct (x mod 100, y mod 100, heading, sensor) is ray-cast once and reused. The
    tool and the naive reference never see that (they get posed files like any other).
    """
    from helios_lpr.io.benchmark import write_sequence
    from helios_lpr.overlap.synthetic import (
        FOVS,
        cast_scan,
        make_city,
        sensor_pose,
        serpentine,
    )

    per = n_total // len(SENSORS)
    marker = root / f"done_{per}.txt"
    if marker.exists():
        return
    for stale in root.glob("done_*.txt"):  # the folders are about to be rewritten
        stale.unlink()
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    path = serpentine(per, spacing_m=5.0, leg_m=1000.0, pitch_m=300.0)  # (per, 3) x, y, heading
    city = make_city(rng, float(np.abs(path[:, :2]).max()) + 300.0, periodic=True)
    cache: dict[tuple, np.ndarray] = {}
    for k, sensor in enumerate(SENSORS):
        heading = path[:, 2]
        xy = path[:, :2] + 0.5 * k * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        poses = np.stack([sensor_pose(x, y, h) for (x, y), h in zip(xy, heading, strict=True)])
        scans = []
        for (x, y), h, pose in zip(xy, heading, poses, strict=True):
            key = (sensor, round(x % 100.0, 6), round(y % 100.0, 6), round(h, 6))
            if key not in cache:
                scan = cast_scan(city, pose, FOVS[sensor], rng)
                cache[key] = np.hstack([scan[:, :3] / 100.0, scan[:, 3:]]).astype(np.float32)
            scans.append(cache[key])
        stamps = 10**12 + np.arange(per, dtype=np.int64) * 10**8 + k
        write_sequence(root / f"Bench01-{sensor}", stamps, scans, xy, poses)
    marker.write_text(f"{per} positions x {len(SENSORS)} sensors, {len(cache)} distinct scans\n")
    print(
        f"wrote {per * len(SENSORS)} scans ({len(cache)} ray-cast) in "
        f"{time.perf_counter() - t0:.0f} s",
        file=sys.stderr,
    )


def location_of(root: Path, n: int):
    """The first n / 4 scans of each folder, as a Location (global order kept)."""
    import dataclasses

    from helios_lpr.io import load_location
    from helios_lpr.types import Location

    per = n // len(SENSORS)
    full = load_location(root, "Bench", check_files=False)
    seqs = [
        dataclasses.replace(
            s,
            scan_paths=s.scan_paths[:per],
            timestamps_ns=s.timestamps_ns[:per],
            positions_m=s.positions_m[:per],
            poses=s.poses[:per],
        )
        for s in full.sequences
    ]
    return Location("Bench", seqs)


def run_tool(root: Path, n: int, workers: int, out: Path | None) -> dict:
    """Time one matrix in this process; report peak RSS (ru_maxrss, KiB on Linux)."""
    from helios_lpr.overlap import overlap_matrix, save_overlap

    location = location_of(root, n)
    t0, c0 = time.perf_counter(), cpu_seconds()
    om = overlap_matrix(location, workers=workers, progress=False)
    seconds, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    if out is not None:
        save_overlap(out, om)
    pairs = (om.matrix.nnz - n) // 2
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {
        "n": n,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "peak_rss_mb": peak_mb,
        "nonzero_pairs": int(pairs),
    }


def run_naive(root: Path, n: int, matrix_path: Path, sample: int, seed: int = 1) -> dict:
    """Naive reference on a sample of gated pairs, compared value by value with the tool."""
    from helios_lpr.io import load_scan
    from helios_lpr.overlap import load_overlap, overlap
    from helios_lpr.overlap.matrix import within_gate, world_poses

    location = location_of(root, n)
    dense_rows = load_overlap(matrix_path).matrix.tocsr()
    poses = world_poses(location)
    xy = poses[:, :2, 3]
    paths = [p for s in location.sequences for p in s.scan_paths]
    clouds = [
        load_scan(p, "benchmark")[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        for p, T in zip(paths, poses, strict=True)
    ]

    # The naive O(N^2) visit of every pair with the gate test (vectorised per row: generous).
    t0, c0 = time.perf_counter(), cpu_seconds()
    gated_pairs = []
    for i in range(n - 1):
        j = np.arange(i + 1, n)
        ok = within_gate(xy[i], xy[j], 200.0)
        gated_pairs.append(np.stack([np.full(ok.sum(), i), j[ok]], axis=1))
    gate_seconds, gate_cpu = time.perf_counter() - t0, cpu_seconds() - c0
    gated = np.concatenate(gated_pairs)

    rng = np.random.default_rng(seed)
    pick = gated[rng.choice(len(gated), size=min(sample, len(gated)), replace=False)]
    t0, c0 = time.perf_counter(), cpu_seconds()
    values = np.array([overlap(clouds[i], clouds[j]) for i, j in pick], dtype=np.float32)
    per_pair = (time.perf_counter() - t0) / len(pick)
    per_pair_cpu = (cpu_seconds() - c0) / len(pick)
    tool = np.array([dense_rows[i, j] for i, j in pick], dtype=np.float32)
    tool_t = np.array([dense_rows[j, i] for i, j in pick], dtype=np.float32)
    far = rng.integers(0, n, size=(2000, 2))
    far = far[~within_gate(xy[far[:, 0]], xy[far[:, 1]], 200.0)]
    return {
        "n": n,
        "gated_pairs": int(len(gated)),
        "sampled_pairs": int(len(pick)),
        "sample_identical": bool(np.array_equal(values, tool) and np.array_equal(values, tool_t)),
        "sample_mismatches": int(np.count_nonzero(values != tool)),
        "sample_nonzero": int(np.count_nonzero(values)),
        "far_pairs_zero": bool(all(dense_rows[i, j] == 0 for i, j in far)),
        "gate_loop_seconds": gate_seconds,
        "seconds_per_pair": per_pair,
        "extrapolated_seconds": gate_seconds + per_pair * len(gated),
        "extrapolated_cpu_seconds": gate_cpu + per_pair_cpu * len(gated),
    }


def cpu_seconds() -> float:
    """User + system CPU time of this process (all threads): robust to a shared, loaded machine."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def subprocess_json(args: list[str]) -> dict:
    cmd = [sys.executable, __file__, *args]
    done = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--data", type=Path, default=Path("/tmp/helios_overlap_bench"))
    parser.add_argument("--sizes", type=int, nargs="+", default=[2000, 5000, 10000])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--naive-at", type=int, default=2000)
    parser.add_argument("--naive-sample", type=int, default=1500)
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--naive", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--matrix", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.one is not None:  # child: one size of the tool
        print(json.dumps(run_tool(args.data, args.one, args.workers, args.matrix)))
        return
    if args.naive is not None:  # child: the naive reference
        print(json.dumps(run_naive(args.data, args.naive, args.matrix, args.naive_sample)))
        return

    args.data.mkdir(parents=True, exist_ok=True)
    ensure_data(args.data, max(args.sizes + [args.naive_at]))
    results = []
    for n in args.sizes:
        extra = ["--matrix", str(args.data / f"matrix_{n}.npz")] if n == args.naive_at else []
        res = subprocess_json(
            ["--data", str(args.data), "--one", str(n), "--workers", str(args.workers), *extra]
        )
        results.append(res)
        print(
            f"tool  N={n:6d}: {res['seconds']:8.1f} s wall, {res['cpu_seconds']:8.1f} s CPU, "
            f"peak RSS {res['peak_rss_mb']:6.0f} MB, {res['nonzero_pairs']} non-zero pairs",
            flush=True,
        )
    if args.naive_at in args.sizes:
        naive = subprocess_json(
            ["--data", str(args.data), "--naive", str(args.naive_at), "--matrix",
             str(args.data / f"matrix_{args.naive_at}.npz"), "--naive-sample",
             str(args.naive_sample)]
        )  # fmt: skip
        tool = next(r for r in results if r["n"] == args.naive_at)
        print(
            f"naive N={args.naive_at}: {naive['gated_pairs']} pairs in the gate; per pair (fresh "
            f"voxels + KD-trees) {naive['seconds_per_pair'] * 1e3:.2f} ms wall, "
            f"gate loop {naive['gate_loop_seconds']:.1f} s -> "
            f"{naive['extrapolated_seconds']:.0f} s wall, "
            f"{naive['extrapolated_cpu_seconds']:.0f} s CPU"
        )
        print(
            f"values: {naive['sampled_pairs']} sampled pairs identical: "
            f"{naive['sample_identical']} ({naive['sample_nonzero']} non-zero), "
            f"sampled far pairs zero: {naive['far_pairs_zero']}"
        )
        wall = naive["extrapolated_seconds"] / tool["seconds"]
        cpu = naive["extrapolated_cpu_seconds"] / tool["cpu_seconds"]
        print(f"RATIO naive / tool at N={args.naive_at}: {wall:.1f}x wall, {cpu:.1f}x CPU")
    if len(results) >= 2:
        n = np.log([r["n"] for r in results])
        for key in ("seconds", "cpu_seconds"):
            slope = np.polyfit(n, np.log([r[key] for r in results]), 1)[0]
            print(
                f"growth exponent ({key} ~ N^k over {[r['n'] for r in results]}): k = {slope:.2f}"
            )


if __name__ == "__main__":
    main()
