"""Shared helpers of the model tests: LiDAR-like synthetic scans in benchmark units."""

from __future__ import annotations

import numpy as np
import torch


def lidar_like_scan(
    rng: np.random.Generator, n: int = 2000, radius_m: float = 60.0
) -> torch.Tensor:
    """(n, 3) float32 /100 units: ground ring + walls + poles around a sensor at the origin."""
    k = n // 3
    r = radius_m * np.sqrt(rng.uniform(0.01, 1, k))
    a = rng.uniform(-np.pi, np.pi, k)
    ground = np.stack([r * np.cos(a), r * np.sin(a), np.full(k, -1.8) + rng.normal(0, 0.05, k)], 1)
    t = rng.uniform(-radius_m, radius_m, k)
    side = rng.choice([-12.0, 15.0], k)
    walls = np.stack([t, side + rng.normal(0, 0.1, k), rng.uniform(-1.8, 6, k)], 1)
    m = n - 2 * k
    centres = rng.uniform(-radius_m / 2, radius_m / 2, (8, 2))[rng.integers(0, 8, m)]
    poles = np.concatenate([centres + rng.normal(0, 0.2, (m, 2)), rng.uniform(-1.8, 8, (m, 1))], 1)
    return torch.from_numpy((np.concatenate([ground, walls, poles]) / 100.0).astype(np.float32))


def real_benchmark_scans(real_file) -> list[torch.Tensor]:
    """The real HeLiPR Aeva and Avia samples after the benchmark preprocessing (/100 units, 8192
    points; ``real_file`` is conftest's fixture, which skips when a sample is absent)."""
    from helios_lpr.io import load_scan
    from helios_lpr.io.preprocess import to_benchmark

    rng = np.random.default_rng(0)
    scans = []
    for relative, fmt in (("helipr_aeva/000000.bin", "aeva"), ("helipr_avia/000000.bin", "avia")):
        points_m = load_scan(real_file(relative), fmt)
        scans.append(torch.from_numpy(to_benchmark(points_m, rng)[:, :3]))
    return scans


def trained_looking_model(name: str, seed: int = 5, **overrides) -> torch.nn.Module:
    """A model whose BatchNorms hold non-trivial statistics and affine parameters (a fresh BN is
    the identity in eval, which would fold to nothing)."""
    from helios_lpr.model import build_model
    from helios_lpr.model.sparse import SparseBatchNorm

    torch.manual_seed(seed)
    model = build_model(name, **overrides)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, SparseBatchNorm):
                c = module.num_features
                module.running_mean.copy_(torch.rand(c, generator=generator) - 0.5)
                module.running_var.copy_(0.5 + 1.5 * torch.rand(c, generator=generator))
                module.weight.copy_(0.5 + torch.rand(c, generator=generator))
                module.bias.copy_(0.4 * torch.rand(c, generator=generator) - 0.2)
    return model.eval()
