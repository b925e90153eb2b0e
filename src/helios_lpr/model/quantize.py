"""Benchmark-unit points -> 1 m voxels with a constant feature (NETWORK.md 1)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from helios_lpr.model.sparse import SparseTensor, coords_to_keys, keys_to_coords, sorted_unique

# Points are in /100 units, so a 0.01 quantisation step is a 1 m voxel.
QUANTIZATION_STEP = 0.01


def quantize(
    points: list[torch.Tensor],
    step: float | tuple[float, float, float] = QUANTIZATION_STEP,
    device: torch.device | None = None,
    coordinates: Callable[[torch.Tensor], torch.Tensor] | None = None,
    keep_zero_points: bool = False,
) -> SparseTensor:
    """(B,) list of (N_i, >=3) float clouds in /100 units -> stride-1 SparseTensor with feature 1.

    Voxel = floor(c / step) with c = coordinates(xyz) ((N, 3) -> (N, 3); default xyz itself, CASSPR
    passes (r, azimuth, elevation)) and one step or one per axis; duplicate voxels of a scan merge.
    All-zero points are dropped first: augmentation "removes" points by zeroing them, which would
    otherwise occupy the origin voxel (NETWORK.md bug 7). Rows come out sorted by (batch, x, y, z),
    so the result does not depend on the point order or on the other scans of the batch.
    ``keep_zero_points=True`` keeps them, as the authors' quantiser does (their checkpoints).
    """
    if len(points) == 0:
        raise ValueError("quantize needs at least one scan")
    keys = []
    for b, cloud in enumerate(points):
        if cloud.ndim != 2 or cloud.shape[1] < 3:
            raise ValueError(
                f"scan {b}: expected an (N, 3) or (N, 4) array, got shape {tuple(cloud.shape)}"
            )
        xyz = cloud[:, :3].to(device=device, dtype=torch.float32)
        if not bool(torch.isfinite(xyz).all()):
            raise ValueError(f"scan {b}: points contain NaN or inf")
        if not keep_zero_points:
            xyz = xyz[(xyz != 0).any(dim=1)]
        if xyz.shape[0] == 0:
            raise ValueError(f"scan {b}: no non-zero points to describe")
        grid = xyz if coordinates is None else coordinates(xyz)
        scale = step if isinstance(step, float) else torch.tensor(step, device=xyz.device)
        voxel = torch.floor(grid / scale).to(torch.int64)  # (N, 3)
        batch = torch.full((voxel.shape[0], 1), b, dtype=torch.int64, device=voxel.device)
        keys.append(coords_to_keys(torch.cat([batch, voxel], dim=1)))
    unique_keys = sorted_unique(torch.cat(keys))
    coords = keys_to_coords(unique_keys)  # (N_voxels, 4)
    feats = torch.ones(coords.shape[0], 1, dtype=torch.float32, device=coords.device)
    return SparseTensor(coords, feats, stride=1, batch_size=len(points))
