"""Local spherical attention: ms per 8192-point scan, bucketed windows vs one global pad (same run).

For each of HeLiOS's six attention modules (NETWORK.md 3.3: L1-L4 blocks, TD1/TD2 laterals) the voxels of
one 8192-point scan at the module's stride get fresh random features; the module runs with a cold cache
(window plan + RPE indices built, as for every new scan) and warm (plan reused, the second module at a
level). Reference: the same module with every window padded to the largest one ("global"). Also prints the
window-size histogram per level. Run:

    python benchmarks/attention.py                      # LiDAR-like synthetic scan
    python benchmarks/attention.py --scan ../shared/data/real/kitti/hdl64_000000.bin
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


def kitti_scan(path: Path, rng: np.random.Generator, n: int = 8192) -> np.ndarray:
    """KITTI .bin (float32 x 4, metres) -> benchmark-like: within 100 m, n random points."""
    xyz = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    xyz = xyz[np.linalg.norm(xyz, axis=1) <= 100.0]
    return xyz[rng.choice(len(xyz), size=n, replace=len(xyz) < n)]


def coords_at(points_m: np.ndarray, stride: int) -> torch.Tensor:
    voxels = np.unique(
        np.floor_divide(np.floor(points_m).astype(np.int64), stride) * stride, axis=0
    )
    return torch.from_numpy(np.concatenate([np.zeros((len(voxels), 1), np.int64), voxels], axis=1))


def time_ms(fn, repeats: int) -> float:
    """Median wall time of fn() in ms."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return float(np.median(times))


def run(points_m: np.ndarray, repeats: int, train: bool) -> None:
    torch.manual_seed(0)
    total = {"pow2": [0.0, 0.0], "global": [0.0, 0.0]}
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
        for bucketing, module in modules.items():

            def call(cache: dict, module=module) -> None:
                x = SparseTensor(coords, feats, stride, 1, cache)
                with torch.set_grad_enabled(train):
                    out = module(x)
                    if train:
                        out.square().sum().backward()

            warm_cache: dict = {}
            call(warm_cache)
            cold = time_ms(lambda call=call: call({}), repeats)
            warm = time_ms(lambda call=call, cache=warm_cache: call(cache), repeats)
            row[bucketing] = (cold, warm)
            total[bucketing][0] += cold
            total[bucketing][1] += warm
        _, spherical = modules["pow2"].plans(SparseTensor(coords, feats, stride, 1))
        hist = spherical.size_histogram()
        shown = ", ".join(f"{s}: {c}" for s, c in list(hist.items())[:8])
        print(
            f"{name:6} {len(coords):6d} {row['pow2'][0]:10.2f} {row['global'][0]:10.2f} "
            f"{row['pow2'][1]:10.2f} {row['global'][1]:10.2f} {row['global'][0] / row['pow2'][0]:6.2f}  "
            f"{shown}{' ...' if len(hist) > 8 else ''} (max {max(hist)})"
        )
    p, g = total["pow2"], total["global"]
    print(
        f"{'total':6} {'':6} {p[0]:10.2f} {g[0]:10.2f} {p[1]:10.2f} {g[1]:10.2f} {g[0] / p[0]:6.2f}"
    )
    print(
        f"ratio global / pow2 (cold, all six modules): {g[0] / p[0]:.2f}x; warm: {g[1] / p[1]:.2f}x"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--scan", type=Path, help="KITTI-format .bin (float32 x 4, metres)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--train", action="store_true", help="time forward + backward")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    points = kitti_scan(args.scan, rng) if args.scan else lidar_like_scan(rng)
    source = args.scan.name if args.scan else "LiDAR-like synthetic"
    mode = "forward + backward" if args.train else "forward"
    print(
        f"scan: {source}, 8192 points; {mode}; {args.threads} threads; median of {args.repeats}; ms"
    )
    run(points, args.repeats, args.train)


if __name__ == "__main__":
    main()
