"""How far apart are SALAD's clusters, and does the learned assignment help? (docs/RESULTS.md 8.5)

For each checkpoint (or `init:SEED`, HeLiOS-S's initial weights for a training seed with BN
statistics estimated on DATA/train, or `shipped`, the packaged simhelipr weights) it prints, over a
sample of test scans:
- cluster_cos: mean cosine between the m cluster vectors V_k of one scan (1: every cluster is the
  same mean pooling, as at initialisation);
- assign_entropy: entropy of each voxel's split over the m clusters, / log m (1: uniform);
- dustbin_frac: the share of the transport mass the dustbin takes ((n - m) / (n + m) by the
  marginals, so about 0.99 for n ~ 1000 voxels and m = 8).
With `--evaluate WORLD` (repeatable) it also gives mean AR@1 over WORLD/test's Table I cells with
the assignment as trained and with SALAD's last score layer zeroed (exact mean pooling: every
cluster then gets the same uniform plan).

Example:

    python scripts/salad_clusters.py --scans heldout/town11/test --data train4 init:0 shipped \\
        lc_long/run/best.safetensors --evaluate heldout/town11 --evaluate heldout/town12
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("models", nargs="+", help="checkpoint path, init:SEED or shipped")
    parser.add_argument("--scans", type=Path, required=True,
                        help="a split in the benchmark layout (sequence folders with LiDAR/)")
    parser.add_argument("--data", type=Path, help="dataset root of init:SEED's BN statistics")
    parser.add_argument("--per-sequence", type=int, default=4, help="scans drawn per sequence")
    parser.add_argument("--evaluate", type=Path, action="append", default=[],
                        help="dataset whose test split is evaluated as trained and mean-pooled")
    parser.add_argument("--cache", type=Path, default=Path("salad_clusters_cache"),
                        help="descriptor cache folder of --evaluate")
    args = parser.parse_args()

    from helios_lpr.io.scans import load_scan

    files = [
        f
        for seq in sorted(p for p in args.scans.iterdir() if (p / "LiDAR").is_dir())
        for f in sorted((seq / "LiDAR").glob("*.bin"))[::40][: args.per_sequence]
    ]
    if not files:
        parser.error(f"--scans {args.scans}: no sequence folder with LiDAR/*.bin")
    scans = [load_scan(f, "benchmark") for f in files]
    report: dict[str, dict[str, float]] = {}
    for name in args.models:
        model = load(name, args.data, parser)
        report[name] = cluster_statistics(model, scans)
        for world in args.evaluate:
            tag = f"{world.name}_test_mean_ar1"
            report[name][tag] = held_out_ar1(model, world, args.cache / slug(name) / "trained")
            report[name][f"{tag}_mean_pooled"] = held_out_ar1(
                mean_pooled(model), world, args.cache / slug(name) / "mean_pooled")
    print(json.dumps({"scans": len(scans), **report}, indent=1))


def load(name: str, data: Path | None, parser: argparse.ArgumentParser) -> nn.Module:
    from helios_lpr.model import build_model
    from helios_lpr.training.checkpoint import load_model

    if name == "shipped":
        return build_model("helios-s", weights="simhelipr").eval()
    if name.startswith("init:"):
        if data is None:
            parser.error(f"{name} needs --data (its BN statistics come from DATA/train)")
        from helios_lpr.demo import get_preset, training_config
        from helios_lpr.training.bn_stats import untrained_reference

        seed = int(name.split(":", 1)[1])
        config = training_config(get_preset("demo"), "helios-s", seed)
        return untrained_reference(config, data / "train", seed)
    return load_model(name)


def salad_of(model: nn.Module) -> nn.Module:
    from helios_lpr.model.aggregation import SALAD

    found = [m for m in model.modules() if isinstance(m, SALAD)]
    if not found:
        raise ValueError(f"{type(model).__name__} has no SALAD aggregation")
    return found[0]


def cluster_statistics(model: nn.Module, scans: list[np.ndarray]) -> dict[str, float]:
    """Run the scans through the model and measure SALAD's plan on the way (a forward hook)."""
    from helios_lpr.inference import describe

    salad, got = salad_of(model), {}

    def hook(module: nn.Module, inputs: tuple, _output: torch.Tensor) -> None:
        plan, local, mask = module.assignment(*inputs)  # (B, m, N), (B, N, l), (B, N)
        v = F.normalize(torch.einsum("bnl,bmn->blm", local, plan), dim=1)  # (B, l, m)
        cos = torch.einsum("blm,blk->bmk", v, v)  # (B, m, m)
        m = cos.shape[1]
        mass = plan.sum(1)  # (B, N) cluster mass per voxel; the rest is the dustbin's
        split = plan / mass.clamp(min=1e-12)[:, None]
        entropy = -(split * split.clamp(min=1e-12).log()).sum(1) / math.log(m)  # (B, N)
        real = mask.float()
        got.update(
            cluster_cos=float(cos[:, ~torch.eye(m, dtype=torch.bool)].mean()),
            assign_entropy=float((entropy * real).sum() / real.sum()),
            dustbin_frac=float(1 - (mass * real).sum() / real.sum()),
        )

    handle = salad.register_forward_hook(hook)
    try:
        describe(model, scans, batch_size=len(scans))
    finally:
        handle.remove()
    return got


def mean_pooled(model: nn.Module) -> nn.Module:
    """A copy whose SALAD scores are all zero: a uniform plan, every cluster the same mean."""
    import copy

    twin = copy.deepcopy(model)
    last = salad_of(twin).score[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.zero_()
    return twin


def held_out_ar1(model: nn.Module, world: Path, cache: Path) -> float:
    from helios_lpr.demo import describe_and_evaluate
    from helios_lpr.evaluation.descriptors import model_describer
    from helios_lpr.training.validation import mean_ar1

    cache = cache / world.name
    cache.mkdir(parents=True, exist_ok=True)
    return mean_ar1(describe_and_evaluate("model", model_describer(model), None, world, cache,
                                          False, "test"))


def slug(name: str) -> str:
    return name.replace("/", "_").replace(":", "_")


if __name__ == "__main__":
    main()
