"""CASSPR (Xia et al., ICCV 2023) as configured by the HeLiPR benchmark, in pure PyTorch.

Benchmark configuration (``model_casspr/config/model_config_helipr.txt``): MinkLoc3D-S input
(spherical quantisation of (r, azimuth, elevation) with steps 0.025 /100 units = 2.5 m, 2.0 deg,
1.875 deg; constant feature 1); MinkFPN planes (32, 64, 64), layers (1, 1, 1), one top-down level,
k5 stem, 256 channels at stride 4, GeM -> 256-d. Two attention mechanisms:
- cross attention after the stem between the voxels and a per-point PointNet branch (feature and
  input transforms, 32-d point features): 2 pre-norm cross-encoder layers (shared self-attention on
  each set, cross attention both ways, FFN 64), linear attention, 2 heads, learned positional
  embeddings added to queries, keys and values; the voxel side continues;
- three lightweight self-attention layers (Fast Point Transformer) after the stem / cross attention
  and after the first two bottom-up blocks: per head, the weight of the neighbour at kernel offset k
  (3 x 3 x 3) is the cosine between the query and a learned offset encoding, values are summed with
  those weights, a learned MLP of the voxel coordinates is added to the features first.

Trained with the batch-hard triplet loss, margin 0.2 (``loss.kind: batch_hard_triplet``), 35 epochs
in the benchmark (it collapses after 35-40).

Differences from the authors' code: our sparse convolutions and attention are plain PyTorch loops
over neighbour tables (no CUDA kernels), the positional-embedding MLPs are Linear-ReLU-Linear (one
per self-attention layer; the authors share one), and the point branch's positional embedding uses
the real point coordinates (the authors pass the /100 coordinates through
``ME.utils.batched_coordinates``, which casts them to integers, i.e. all zeros).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from helios_lpr.model.aggregation import GeM
from helios_lpr.model.backbone import MinkFPN
from helios_lpr.model.baselines.pointnetvlad import TNet, apply_per_scan, pack_points, shared_mlp
from helios_lpr.model.quantize import quantize
from helios_lpr.model.sparse import (
    SparseTensor,
    submanifold_map,
)

SPHERICAL_STEPS = (0.025, 2.0, 1.875)  # r in /100 units (2.5 m), azimuth deg, elevation deg


def spherical_coordinates(xyz: torch.Tensor) -> torch.Tensor:
    """(N, 3) xyz -> (N, 3) (r, azimuth deg, elevation deg), the grid CASSPR quantises."""
    r = xyz.norm(dim=1)
    azimuth = torch.rad2deg(torch.atan2(xyz[:, 1], xyz[:, 0]))
    elevation = torch.rad2deg(torch.atan2(xyz[:, 2], xyz[:, :2].norm(dim=1)))
    return torch.stack([r, azimuth, elevation], dim=1)


def position_mlp(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, c_out), nn.ReLU(), nn.Linear(c_out, c_out))


class LightweightSelfAttention(nn.Module):
    """Fast Point Transformer's lightweight self-attention on a 3x3x3 neighbourhood (no softmax)."""

    def __init__(self, channels: int, heads: int = 8, kernel_size: int = 3) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"LightweightSelfAttention: {channels} channels, {heads} heads")
        self.heads, self.head_dim, self.kernel_size = heads, channels // heads, kernel_size
        self.position = position_mlp(3, 3)  # CASSPR's PositionEmbeddingLearned(3, 3)
        self.intra_position = nn.Sequential(
            nn.Linear(3, 3, bias=False),
            nn.BatchNorm1d(3),
            nn.ReLU(),
            nn.Linear(3, channels, bias=False),
            nn.BatchNorm1d(channels),
            nn.ReLU(),
            nn.Linear(channels, channels),
        )
        self.to_query = nn.Linear(channels, channels)
        self.to_value = nn.Linear(channels, channels)
        self.offset_encoding = nn.Parameter(torch.randn(kernel_size**3, heads, self.head_dim))
        nn.init.xavier_normal_(self.offset_encoding)
        self.to_out = nn.Linear(channels, channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        feats = x.feats + self.intra_position(self.position(x.coords[:, 1:].float()))
        n = len(feats)
        q = F.normalize(self.to_query(feats).view(n, self.heads, self.head_dim), dim=-1)
        v = self.to_value(feats).view(n, self.heads, self.head_dim)
        nbr = submanifold_map(x, self.kernel_size)  # (N, K), N where absent
        offsets = F.normalize(self.offset_encoding, dim=-1)  # (K, H, d)
        weight = torch.einsum("nhd,khd->nkh", q, offsets) * (nbr < n)[..., None]  # (N, K, H)
        v_padded = torch.cat([v, v.new_zeros(1, self.heads, self.head_dim)])
        out = torch.einsum("nkh,nkhd->nhd", weight, v_padded[nbr])  # (N, H, d)
        return x.replace_feats(self.to_out(out.reshape(n, -1)))


class LinearAttention(nn.Module):
    """Multi-head linear attention (Katharopoulos et al. 2020): phi(x) = elu(x) + 1."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, dim // heads
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """(Nq, C), (Nk, C), (Nk, C) of one scan -> (Nq, C)."""
        h, d = self.heads, self.head_dim
        q = F.elu(self.q(query).view(-1, h, d)) + 1.0  # (Nq, H, d)
        k = F.elu(self.k(key).view(-1, h, d)) + 1.0  # (Nk, H, d)
        v = self.v(value).view(-1, h, d)
        kv = torch.einsum("nhd,nhe->hde", k, v)  # (H, d, d)
        norm = torch.einsum("nhd,hd->nh", q, k.sum(dim=0)).clamp(min=1e-6)  # (Nq, H)
        out = torch.einsum("nhd,hde->nhe", q, kv) / norm[..., None]
        return self.out(out.reshape(len(query), -1))


class CrossEncoderLayer(nn.Module):
    """RegTR's pre-norm cross-encoder layer (self-attention, cross attention both ways, FFN)."""

    def __init__(self, dim: int, heads: int = 2, ffn_dim: int = 64) -> None:
        super().__init__()
        self.self_attn, self.cross_attn = LinearAttention(dim, heads), LinearAttention(dim, heads)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_dim), nn.ReLU(), nn.Linear(ffn_dim, dim))

    def forward(
        self, src: torch.Tensor, tgt: torch.Tensor, src_pos: torch.Tensor, tgt_pos: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        s, t = self.norm1(src) + src_pos, self.norm1(tgt) + tgt_pos  # values carry the embedding
        src, tgt = src + self.self_attn(s, s, s), tgt + self.self_attn(t, t, t)
        s, t = self.norm2(src) + src_pos, self.norm2(tgt) + tgt_pos
        src, tgt = src + self.cross_attn(s, t, t), tgt + self.cross_attn(t, s, s)
        return src + self.ffn(self.norm3(src)), tgt + self.ffn(self.norm3(tgt))


class PointVoxelCrossAttention(nn.Module):
    """Voxel features conditioned on PointNet point features (per scan), voxel side returned."""

    def __init__(self, dim: int, layers: int = 2, heads: int = 2, ffn_dim: int = 64) -> None:
        super().__init__()
        self.position = position_mlp(3, dim)
        self.layers = nn.ModuleList(CrossEncoderLayer(dim, heads, ffn_dim) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)

    def forward(
        self, x: SparseTensor, point_xyz: torch.Tensor, point_feats: torch.Tensor, counts: list[int]
    ) -> SparseTensor:
        voxel_counts = torch.bincount(x.batch_index, minlength=x.batch_size).tolist()
        voxel_pos = self.position(x.coords[:, 1:].float()).split(voxel_counts)
        point_pos = self.position(point_xyz).split(counts)
        out = []
        for src, tgt, sp, tp in zip(
            x.feats.split(voxel_counts),
            point_feats.split(counts),
            voxel_pos,
            point_pos,
            strict=True,
        ):
            for layer in self.layers:
                src, tgt = layer(src, tgt, sp, tp)
            out.append(self.norm(src))
        return x.replace_feats(torch.cat(out))


class PointBranch(nn.Module):
    """PointNet with input and feature transforms -> per-point features (PointNetfeatv1)."""

    def __init__(self, output_dim: int) -> None:
        super().__init__()
        self.input_transform, self.feature_transform = TNet(3), TNet(64)
        self.mlp1 = shared_mlp([3, 64, 64], batch_norm=True)
        self.mlp2 = shared_mlp([64, 64, 128, output_dim], batch_norm=True, last_relu=False)

    def forward(self, xyz: torch.Tensor, counts: list[int]) -> torch.Tensor:
        x = self.mlp1(apply_per_scan(xyz, self.input_transform(xyz, counts), counts))
        return self.mlp2(apply_per_scan(x, self.feature_transform(x, counts), counts))


class CASSPR(nn.Module):
    """``model(points: list[(N_i, 3|4)] /100 units) -> (B, feature_size)``."""

    def __init__(
        self,
        planes: tuple[int, ...] = (32, 64, 64),
        layers: tuple[int, ...] = (1, 1, 1),
        feature_size: int = 256,
        self_attention_heads: int = 8,
        cross_attention_heads: int = 2,
        steps: tuple[float, float, float] = SPHERICAL_STEPS,
    ) -> None:
        super().__init__()
        self.steps = tuple(steps)
        self.descriptor_dim = feature_size
        # MinkFPN with plain BasicBlocks; CASSPR's attention sits between its stages (see forward).
        self.fpn = MinkFPN(1, feature_size, planes, layers, num_top_down=1, attention="none")
        self.point_branch = PointBranch(planes[0])
        self.cross_attention = PointVoxelCrossAttention(planes[0], heads=cross_attention_heads)
        widths = [planes[0], planes[0], planes[1]]  # after the stem, block 1, block 2
        self.self_attention = nn.ModuleList(
            LightweightSelfAttention(w, self_attention_heads) for w in widths
        )
        self.pooling = GeM(channels=feature_size)

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        device = next(self.parameters()).device
        xyz, _ = pack_points(points, "CASSPR")
        xyz = xyz.to(device)
        counts = [len(p) for p in points]
        x = self.fpn.stem(quantize(points, self.steps, device, spherical_coordinates))
        x = self.cross_attention(x, xyz, self.point_branch(xyz, counts), counts)
        x = self.self_attention[0](x)
        levels = []
        for i, (down, block) in enumerate(zip(self.fpn.down, self.fpn.blocks, strict=True)):
            x = block(down(x))
            if i + 1 < len(self.self_attention):
                x = self.self_attention[i + 1](x)
            levels.append(x)
        x = self.fpn.top(x)
        for i, (up, lateral) in enumerate(zip(self.fpn.up, self.fpn.laterals, strict=True)):
            finer = levels[len(levels) - 2 - i]
            x = up(x, finer)
            x = x.replace_feats(x.feats + lateral(finer).feats)
        return self.pooling(x.feats, x.batch_index, x.batch_size)
