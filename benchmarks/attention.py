"""Local spherical attention: ms per 8192-point scan, bucketed windows vs one global pad (same run).

For each of HeLiOS's six attention modules (NETWORK.md 3.3: L1-L4 blocks, TD1/TD2 laterals) the
voxels of one 8192-point scan at the module's stride get random features; the module runs with a
cold cache (window plan + RPE indices built, as for every new scan) and warm (plan reused: the
second module at a level). Reference: the same module with every window padded to the largest one
("global"). Also prints the spherical window-size histogram per level. Run:

    python benchmarks/attention.py                      # LiDAR-like synthetic scan
    python benchmarks/attention.py --scan ../shared/data/real/kitti/hdl64_000000.bin --format kitti
    python benchmarks/attention.py --scan ../shared/data/real/helipr_avia/000000.bin --format avia
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from helios_lpr.model.attention import LocalSphericalAttention
from helios_lpr.model.sparse import SparseTensor

# (name, channels, stride, level) of the six modules (NETWORK.md 2 and 3.3)
MODULES = [
    ("L1", 64, 2, 0),
    ("L2", 128, 4, 1),
    ("L3", 64, 8, 2),
    ("L4", 32, 16, 3),
    ("TD1", 256, 8, 2),
    ("TD2", 256, 4, 1),
]


def lidar_like_scan(rng: np.random.Generator, n: int = 8192) -> np.ndarray:
    """(n, 3) metres: 64 rings, ground at -1.8 m, walls 10-90 m away depending on the azimuth."""
    elevation = np.deg2rad(rng.choice(np.linspace(-25.0, 3.0, 64), n))
    azimuth = rng.uniform(-np.pi, np.pi, n)
    wall_m = 10.0 + 80.0 * np.abs(np.sin(2.5 * azimuth + 0.3)) * np.abs(np.cos(0.7 * azimuth))
    ground_m = np.where(elevation < 0, 1.8 / np.maximum(-np.sin(elevation), 1e-6), np.inf)
    r = np.minimum(ground_m, wall_m) + rng.normal(0.0, 0.05, n)
    return np.stack(
        [
            r * np.cos(elevation) * np.cos(azimuth),
            r * np.cos(elevation) * np.sin(azimuth),
            r * np.sin(elevation),
        ],
        axis=1,
    )


def real_scan(path: Path, fmt: str, rng: np.random.Generator) -> np.ndarray:
    """A scan file -> benchmark preprocessing (crop 100 m, 8192 points) -> (8192, 3) metres."""
    from helios_lpr.io import load_scan
    from helios_lpr.io.preprocess import to_benchmark

    return to_benchmark(load_scan(path, fmt), rng)[:, :3].astype(np.float64) * 100.0


def coords_at(points_m: np.ndarray, stride: int) -> torch.Tensor:
    voxels = np.unique(
        np.floor_divide(np.floor(points_m).astype(np.int64), stride) * stride, axis=0
    )
    return torch.from_numpy(np.concatenate([np.zeros((len(voxels), 1), np.int64), voxels], axis=1))


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = time.perf_counter


def time_ms(fn, repeats: int) -> float:
    """Median time of fn() in ms on the chosen clock."""
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append((clock() - start) * 1e3)
    return float(np.median(times))


def forward(module: LocalSphericalAttention, level_input: tuple, cache: dict, train: bool) -> None:
    coords, feats, stride = level_input
    with torch.set_grad_enabled(train):
        out = module(SparseTensor(coords, feats, stride, 1, cache))
        if train:
            out.square().sum().backward()


def run(points_m: np.ndarray, repeats: int, train: bool) -> None:
    torch.manual_seed(0)
    total = {"pow2": [0.0, 0.0], "global": [0.0, 0.0]}
    histograms = []
    print(
        f"{'module':6} {'voxels':>6} {'cold pow2':>10} {'cold glob':>10} {'warm pow2':>10} "
        f"{'warm glob':>10} {'ratio':>6}  spherical window sizes (size: count)"
    )
    for name, channels, stride, level in MODULES:
        coords = coords_at(points_m, stride)
        feats = torch.randn(len(coords), channels, requires_grad=train)
        modules = {
            b: LocalSphericalAttention(channels, level, bucketing=b) for b in ("pow2", "global")
        }
        modules["global"].load_state_dict(modules["pow2"].state_dict())
        row = {}
        level_input = (coords, feats, stride)
        for bucketing, module in modules.items():
            warm_cache: dict = {}
            forward(module, level_input, warm_cache, train)
            cold = time_ms(lambda m=module, i=level_input: forward(m, i, {}, train), repeats)
            warm = time_ms(
                lambda m=module, i=level_input, c=warm_cache: forward(m, i, c, train), repeats
            )
            row[bucketing] = (cold, warm)
            total[bucketing][0] += cold
            total[bucketing][1] += warm
        cubic, spherical = modules["pow2"].plans(SparseTensor(coords, feats, stride, 1))
        hist = spherical.size_histogram()
        shown = ", ".join(f"{s}: {c}" for s, c in list(hist.items())[:8])
        histograms.append((name, stride, cubic.size_histogram(), hist))
        print(
            f"{name:6} {len(coords):6d} {row['pow2'][0]:10.2f} {row['global'][0]:10.2f} "
            f"{row['pow2'][1]:10.2f} {row['global'][1]:10.2f} "
            f"{row['global'][0] / row['pow2'][0]:6.2f}  "
            f"{shown}{' ...' if len(hist) > 8 else ''} (max {max(hist)})"
        )
    p, g = total["pow2"], total["global"]
    print(
        f"{'total':6} {'':6} {p[0]:10.2f} {g[0]:10.2f} {p[1]:10.2f} {g[1]:10.2f} {g[0] / p[0]:6.2f}"
    )
    print(
        f"ratio global / pow2 (cold, all six modules): {g[0] / p[0]:.2f}x; warm: {g[1] / p[1]:.2f}x"
    )
    print("window sizes per level (size: windows)")
    for name, stride, cubic_hist, spherical_hist in histograms:
        print(f"  {name} stride {stride:2d}: cubic {cubic_hist}; spherical {spherical_hist}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--scan", type=Path, help="a scan file (default: LiDAR-like synthetic)")
    parser.add_argument("--format", default="kitti", help="its load_scan format (kitti, avia, ...)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--train", action="store_true", help="time forward + backward")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="wall",
        help="cpu = process CPU time (with --threads 1, robust to a shared, oversubscribed box)",
    )
    args = parser.parse_args()
    global clock
    clock = CLOCKS[args.clock]
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    points = real_scan(args.scan, args.format, rng) if args.scan else lidar_like_scan(rng)
    source = args.scan.name if args.scan else "LiDAR-like synthetic"
    mode = "forward + backward" if args.train else "forward"
    print(
        f"scan: {source}, 8192 points; {mode}; {args.threads} threads; median of {args.repeats}; "
        f"ms ({args.clock} clock)"
    )
    run(points, args.repeats, args.train)


if __name__ == "__main__":
    main()
