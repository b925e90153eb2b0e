"""The inference entry point: clouds in metres -> benchmark preprocessing -> model -> descriptors.

The network package (`helios_lpr.model`) sees tensors only; this module is where scans meet it
(`helios_lpr.io.preprocess` for the benchmark steps), and `helios_lpr.places` builds on it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from helios_lpr.io.model_input import (  # noqa: F401  (re-exported: the public names)
    BENCHMARK_POINTS,
    BENCHMARK_RANGE_M,
    BENCHMARK_SCALE_M,
    READY_LIMIT_M,
    to_model_input,
)


def describe(
    model: nn.Module,
    scans_m: Sequence[np.ndarray],
    batch_size: int = 16,
    device: torch.device | str | None = None,
    preprocess: bool = True,
    rng: np.random.Generator | None = None,
    progress: bool = False,
    sources: Sequence[str] | None = None,
    amp: str | bool = "auto",
    voxel_search: str = "linear",
) -> np.ndarray:
    """(B,) clouds (N_i, 3|4) in metres, sensor frame -> (B, D) float32 descriptors.

    The model runs in eval mode under ``torch.inference_mode`` (its training flag is restored
    after); ``rng`` draws the padding points of short clouds (default: seed 0, so reruns are
    identical). ``sources`` (file names) only improve error messages. A scan's descriptor does not
    depend on the other scans of its batch. ``amp``: bf16 autocast, "auto" (CUDA with bf16, CPUs
    with AMX), "on" or "off" (``helios_lpr.model.precision``). ``voxel_search``: "linear" (the
    toolbox's voxel-size walk) or "bisect" (faster, as ``helios prepare``; ``to_model_input``).
    """
    from helios_lpr.model.precision import amp_enabled, bf16_autocast

    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    rng = np.random.default_rng(0) if rng is None else rng
    if device is None:
        device = next(model.parameters()).device
    device = torch.device(device)
    use_amp = amp_enabled(amp, device)
    names = list(sources) if sources is not None else [None] * len(scans_m)
    inputs = [
        to_model_input(s, rng, preprocess, n, voxel_search)
        for s, n in zip(scans_m, names, strict=True)
    ]
    dim = int(getattr(model, "descriptor_dim", 0))
    chunks: list[np.ndarray] = []
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode(), bf16_autocast(device, use_amp):
            starts = range(0, len(inputs), batch_size)
            for start in tqdm(starts, desc="describe", unit="batch", disable=not progress):
                batch = [torch.from_numpy(p).to(device) for p in inputs[start : start + batch_size]]
                chunks.append(model(batch).float().cpu().numpy())
    finally:
        model.train(was_training)
    if not chunks:
        return np.zeros((0, dim), dtype=np.float32)
    return np.concatenate(chunks).astype(np.float32, copy=False)
