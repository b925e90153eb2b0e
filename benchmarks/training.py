"""Training throughput: scans/s of one multistage step (stage 1 + loss + stage 3 + Adam) per model,
against a forward-only pass (eval mode, no grad) of the same scans measured in the same run, and
the single-pass step (the whole batch as one chunk: stage 1's graph is kept, no re-forward).

    python benchmarks/training.py                          # helios-s and helios, CPU
    python benchmarks/training.py --batch 16 --chunk 8 --models helios-s --device cuda

Scans: LiDAR-like synthetic clouds (64 rings, ground, walls), 8192 points in /100 units, or
`--data SPLIT_ROOT` to read benchmark scans of a split (first `--batch` scans of its tuples.npz).
Masks come from a synthetic overlap block (pairs of positives, a band of semi-positives).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from helios_lpr.config import LossConfig
from helios_lpr.losses import build_loss, masks_from_overlap
from helios_lpr.model import build_model
from helios_lpr.training.multistage import multistage_step


def lidar_like_scan(rng: np.random.Generator, n: int = 8192) -> np.ndarray:
    """(n, 3) in /100 units: 64 rings, ground at -1.8 m, walls 10-90 m away by azimuth."""
    elevation = np.deg2rad(rng.choice(np.linspace(-25.0, 3.0, 64), n))
    azimuth = rng.uniform(-np.pi, np.pi, n)
    wall_m = 10.0 + 80.0 * (0.5 + 0.5 * np.sin(3 * azimuth + rng.uniform(0, 6)))
    ground_m = np.where(elevation < 0, 1.8 / np.tan(-np.minimum(elevation, -1e-3)), np.inf)
    r = np.minimum(wall_m, ground_m) + rng.normal(0, 0.05, n)
    xyz = np.stack(
        [
            r * np.cos(elevation) * np.cos(azimuth),
            r * np.cos(elevation) * np.sin(azimuth),
            r * np.sin(elevation),
        ],
        axis=1,
    )
    return (xyz / 100.0).astype(np.float32)


def scans_from(args: argparse.Namespace) -> list[np.ndarray]:
    if args.data is None:
        rng = np.random.default_rng(0)
        return [lidar_like_scan(rng) for _ in range(args.batch)]
    from helios_lpr.overlap.mining import PairIndex
    from helios_lpr.training.dataset import ScanStore

    index = PairIndex.load(f"{args.data}/tuples.npz")
    return ScanStore(args.data, index.scan_paths).load_many(range(args.batch))


def synthetic_masks(b: int):
    ov = np.zeros((b, b), np.float32)
    for i in range(b):
        for j in range(b):
            gap = abs(i // 2 - j // 2)
            ov[i, j] = 1.0 if gap == 0 else (0.3 if gap == 1 else 0.0)
    return masks_from_overlap(ov, np.arange(b))


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def bench(name: str, scans: list[np.ndarray], args: argparse.Namespace) -> dict[str, float]:
    device = torch.device(args.device)
    torch.manual_seed(0)
    model = build_model(name).to(device)
    points = [torch.from_numpy(s).to(device) for s in scans]
    masks = synthetic_masks(len(points)).to(device)
    loss_fn = build_loss(LossConfig(kind="helios"))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-4)

    def forward_only() -> None:
        model.eval()
        with torch.no_grad():
            for k in range(0, len(points), args.chunk):
                model(points[k : k + args.chunk])
        sync(device)

    def train_step(chunk: int) -> None:
        model.train()
        optimizer.zero_grad(set_to_none=True)
        multistage_step(model, points, loss_fn, masks, chunk)
        optimizer.step()
        sync(device)

    def multistage() -> None:
        train_step(args.chunk)

    def single_pass() -> None:
        train_step(len(points))

    forward_only()  # warm-up (allocators, caches)
    multistage()
    single_pass()
    t_fwd, t_train, t_single = [], [], []
    for _ in range(args.repeats):  # alternate so load changes hit all alike
        t_fwd.append(timed(forward_only, 1))
        t_train.append(timed(multistage, 1))
        t_single.append(timed(single_pass, 1))
    fwd, train = float(np.median(t_fwd)), float(np.median(t_train))
    single = float(np.median(t_single))
    return {
        "forward_scans_s": len(points) / fwd,
        "train_scans_s": len(points) / train,
        "single_scans_s": len(points) / single,
        "ratio": train / fwd,
        "single_ratio": single / train,
    }


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["helios-s", "helios"])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--chunk", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--data", default=None, help="split root with tuples.npz (optional)")
    args = parser.parse_args()
    scans = scans_from(args)
    print(
        f"device {args.device}, threads {torch.get_num_threads()}, batch {args.batch}, "
        f"chunk {args.chunk}, repeats {args.repeats}"
    )
    print(
        "| model | forward-only scans/s | multistage training scans/s | ratio train/forward time "
        "| single-pass training scans/s | ratio single-pass/multistage time |"
    )
    print("|---|---|---|---|---|---|")
    for name in args.models:
        r = bench(name, scans, args)
        print(
            f"| {name} | {r['forward_scans_s']:.2f} | {r['train_scans_s']:.2f} | {r['ratio']:.2f} "
            f"| {r['single_scans_s']:.2f} | {r['single_ratio']:.2f} |"
        )


if __name__ == "__main__":
    main()
