"""NetVLAD with context gating ("NetVLADLoupe", Arandjelovic et al. 2016 / PointNetVLAD 2018).

Works on packed per-point features of a batch of variable-size clouds, so no scan is padded or
resampled: ``forward(feats (N, D), batch (N,) long, batch_size) -> (B, output_dim)``. With
equal-size scans it computes what the PointNetVLAD reference computes on its (B, N, D) tensor:
soft-assignment with BatchNorm over the clusters (no bias), residuals to learned centres,
intra-normalisation over features, global L2 normalisation, a linear projection to ``output_dim``
with BatchNorm, and context gating (a sigmoid gate with BatchNorm). The output is not normalised.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class ContextGating(nn.Module):
    """y = x * sigmoid(BN(x W)) (the reference's ``GatingContext`` with batch norm)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(dim, dim) / math.sqrt(dim))
        self.bn = nn.BatchNorm1d(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(self.bn(x @ self.weight))


class NetVLAD(nn.Module):
    """Packed NetVLAD + projection (+ optional context gating)."""

    def __init__(
        self, feature_dim: int, clusters: int = 64, output_dim: int = 256, gating: bool = True
    ) -> None:
        super().__init__()
        self.feature_dim, self.clusters, self.output_dim = feature_dim, clusters, output_dim
        scale = 1.0 / math.sqrt(feature_dim)
        self.cluster_weights = nn.Parameter(torch.randn(feature_dim, clusters) * scale)
        self.centres = nn.Parameter(torch.randn(1, feature_dim, clusters) * scale)
        self.assignment_bn = nn.BatchNorm1d(clusters)
        self.projection = nn.Parameter(torch.randn(clusters * feature_dim, output_dim) * scale)
        self.output_bn = nn.BatchNorm1d(output_dim)
        self.gating = ContextGating(output_dim) if gating else None

    def forward(self, feats: torch.Tensor, batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        if feats.ndim != 2 or feats.shape[1] != self.feature_dim:
            raise ValueError(
                f"NetVLAD expects features (N, {self.feature_dim}), got {tuple(feats.shape)}"
            )
        counts = scan_counts(batch, batch_size, "NetVLAD")
        assignment = F.softmax(self.assignment_bn(feats @ self.cluster_weights), dim=1)  # (N, K)
        vlad = feats.new_zeros(batch_size, self.clusters, self.feature_dim)  # (B, K, D)
        mass = feats.new_zeros(batch_size, self.clusters)  # (B, K)
        for b, (w, f) in enumerate(zip(assignment.split(counts), feats.split(counts), strict=True)):
            if len(w):
                vlad[b], mass[b] = w.T @ f, w.sum(dim=0)
        residual = vlad.transpose(1, 2) - mass[:, None, :] * self.centres  # (B, D, K)
        residual = F.normalize(residual, dim=1)  # intra-normalisation over features
        flat = F.normalize(residual.reshape(batch_size, -1), dim=1)  # (B, D * K), d-major
        out = self.output_bn(flat @ self.projection)  # (B, output_dim)
        return self.gating(out) if self.gating is not None else out


def scan_counts(batch: torch.Tensor, batch_size: int, where: str) -> list[int]:
    """Points per scan of a packed batch; the rows must be grouped by scan in ascending order."""
    if len(batch) > 1 and bool((batch[1:] < batch[:-1]).any()):
        raise ValueError(f"{where}: packed points must be sorted by batch index")
    return torch.bincount(batch, minlength=batch_size).tolist()
