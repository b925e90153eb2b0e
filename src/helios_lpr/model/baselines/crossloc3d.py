"""CrossLoc3D (Guan et al., ICCV 2023) as configured by the HeLiPR benchmark, in pure PyTorch.

Benchmark configuration (``model_crossloc3d/configs/helipr.py``; model ``rayguan97/crossloc3d``,
``models/ours/``): three Cartesian quantisations of the /100 cloud (steps 0.01, 0.12, 0.2, i.e. 1,
12 and 20 m; feature 1); per scale a k5 conv (1 -> 64), a k3 stride-2 conv (64 -> 64) and a gated
inception block (five branches with receptive fields 1..9 voxels, each with ECA, per-channel softmax
gates over the branches keeping the top 3); then the "diffusion" transformer, coarse to fine: six
centre-attention layers (learned centres 256, 128, 128, 64, 32, 32; 4 heads; a learned sinusoidal
embedding of the layer index added first), two per scale, with the next finer scale's points joining
after each pair; the input and the three stage outputs are stacked over channels (4 x 64), fused by
a 1x1 conv to 512 and pooled by NetVLAD (64 clusters, 512-d, context gating). Trained with the
batch-hard triplet loss, margin 0.2 (``loss.kind: batch_hard_triplet``), Adam 2e-4, 200 epochs.

Differences from the authors' code:
- sparse convolutions are ours (``helios_lpr.model.sparse``), the k3 stride-2 conv is built from the
  same neighbour tables (output voxels = the stride-2 parents, kernel centred on them, as ME's);
- the authors zero-pad every scan to the longest of the batch before the transformer, the fusion
  conv and NetVLAD, so padding enters the attention's normalisation over points, the batch norms and
  the VLAD sums and a descriptor depends on the other scans of its batch; we work on the packed real
  points of each scan (batch-independent in eval mode), as for HeLiOS's SALAD (NETWORK.md bug 2).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from helios_lpr.model.baselines.logg3d import find_rows
from helios_lpr.model.baselines.netvlad import NetVLAD
from helios_lpr.model.quantize import quantize
from helios_lpr.model.sparse import (
    SparseBatchNorm,
    SparseConv,
    SparseECA,
    SparseReLU,
    SparseTensor,
    apply_kernel_map,
    coords_to_keys,
    cube_offsets,
    down_map,
)

QUANTIZATION_STEPS = (0.01, 0.12, 0.2)  # /100 units: 1 m, 12 m, 20 m
NUM_CENTERS = (256, 128, 128, 64, 32, 32)


class StridedConv3(nn.Module):
    """k3 stride-2 sparse conv (ME semantics): outputs on the stride-2 parents, centred there."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(27, in_channels, out_channels))
        nn.init.normal_(self.weight, 0.0, math.sqrt(2.0 / (27 * out_channels)))

    def forward(self, x: SparseTensor) -> SparseTensor:
        parents = down_map(x).parent_coords  # (Np, 4)
        offsets = cube_offsets(3).to(parents.device) * x.stride  # (27, 3)
        cells = parents[:, None, 1:] + offsets[None]  # (Np, 27, 3)
        batch = parents[:, None, :1].expand(-1, 27, 1)
        keys = coords_to_keys(torch.cat([batch, cells], dim=2).reshape(-1, 4)).view(-1, 27)
        # "auto": the grouped pairs where the table is sparse (~5 of 27 neighbours exist here);
        # the same sums as one dense GEMM over the zero-padded neighbour matrix, ~2-4x faster.
        feats = apply_kernel_map(x.feats, self.weight, find_rows(x, keys), "auto")
        return SparseTensor(parents, feats, 2 * x.stride, x.batch_size)


def conv_bn(c_in: int, c_out: int, kernel_size: int, relu: bool) -> list[nn.Module]:
    layers: list[nn.Module] = [SparseConv(c_in, c_out, kernel_size), SparseBatchNorm(c_out)]
    return layers + [SparseReLU()] if relu else layers


class GatedInceptionBlock(nn.Module):
    """Receptive fields 1, 3, 5, 7, 9 voxels, ECA each, softmax gates keeping the top ``keep``."""

    KERNELS = ((1,), (1, 3), (3, 3), (1, 5, 3), (1, 5, 5))

    def __init__(self, in_channels: int, out_channels: int, keep: int = 3) -> None:
        super().__init__()
        self.keep, self.out_channels = keep, out_channels
        self.branches = nn.ModuleList()
        for i, kernels in enumerate(self.KERNELS):
            if i == 0 and in_channels == out_channels:
                self.branches.append(nn.Sequential())  # identity, as the authors
                continue
            layers: list[nn.Module] = []
            c = in_channels
            for j, k in enumerate(kernels):
                layers += conv_bn(c, out_channels, k, relu=j < len(kernels) - 1)
                c = out_channels
            self.branches.append(nn.Sequential(*layers))
        self.ecas = nn.ModuleList(SparseECA(out_channels) for _ in self.KERNELS)
        self.transforms = nn.ModuleList(
            nn.Sequential(
                *conv_bn(out_channels, out_channels, 1, True),
                *conv_bn(out_channels, out_channels, 1, False),
            )
            for _ in self.KERNELS
        )
        self.gates = nn.Sequential(
            *conv_bn(out_channels, len(self.KERNELS) * out_channels, 1, False)
        )

    def forward(self, x: SparseTensor) -> SparseTensor:
        outs = [eca(branch(x)) for branch, eca in zip(self.branches, self.ecas, strict=True)]
        w = outs[0].replace_feats(
            sum(t(o).feats for t, o in zip(self.transforms, outs, strict=True))  # type: ignore[misc]
        )
        gates = self.gates(w).feats.view(len(w.feats), len(outs), -1)  # (N, 5, C)
        gates = F.softmax(gates, dim=1)
        if self.keep < len(outs):
            top = torch.topk(gates, self.keep, dim=1).indices
            gates = gates * torch.zeros_like(gates).scatter_(1, top, 1.0)
        feats = sum(gates[:, i] * o.feats for i, o in enumerate(outs))
        return x.replace_feats(feats)  # type: ignore[arg-type]


class ScaleEncoder(nn.Module):
    """One quantisation scale: k5 conv, k3 s2 conv, gated inception block."""

    def __init__(self, channels: int, out_channels: int) -> None:
        super().__init__()
        self.stem = nn.Sequential(*conv_bn(1, channels, 5, True))
        self.down = nn.Sequential(
            StridedConv3(channels, channels), SparseBatchNorm(channels), SparseReLU()
        )
        self.block = GatedInceptionBlock(channels, out_channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.block(self.down(self.stem(x)))


class LearnedSinusoidalEmbedding(nn.Module):
    """t -> (t, sin(2 pi w t), cos(2 pi w t)) with learned frequencies w (time_dim + 1 values)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.weights = nn.Parameter(torch.randn(dim // 2))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        freqs = t[:, None] * self.weights[None, :] * 2 * math.pi
        return torch.cat([t[:, None], freqs.sin(), freqs.cos()], dim=1)


class CenterAttention(nn.Module):
    """CrossLoc3D's centre attention: points attend to learned centres; the weights are normalised
    over the centres (softmax) and then over the scan's points; offset-style residual update."""

    def __init__(self, channels: int, num_centers: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        centers = torch.randn(channels, num_centers) * math.sqrt(2.0 / num_centers)
        self.centers = nn.Parameter(centers / (1e-6 + centers.norm(dim=0, keepdim=True)))
        self.q = nn.Linear(channels, channels, bias=False)
        self.v = nn.Linear(channels, channels)
        self.trans = nn.Linear(channels, channels)
        self.norm = nn.BatchNorm1d(channels)

    def forward(self, x: torch.Tensor, batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """(N, C) packed features of all scans, (N,) scan index -> (N, C)."""
        n, c = x.shape
        h, d = self.heads, c // self.heads
        q = self.q(x).view(n, h, d)
        keys = self.centers.view(h, d, -1)  # (H, d, M)
        values = self.v(self.centers.T).T.reshape(h, d, -1)  # (H, d, M)
        attn = F.softmax(torch.einsum("nhd,hdm->nhm", q, keys), dim=2)  # (N, H, M)
        per_scan = attn.new_zeros(batch_size, h, attn.shape[2]).index_add(0, batch, attn)
        attn = attn / (1e-9 + per_scan[batch])  # normalised over the scan's points
        out = torch.einsum("hdm,nhm->nhd", values, attn).reshape(n, c)
        return x + torch.relu(self.norm(self.trans(out - x)))


class DiffusionTransformer(nn.Module):
    """Coarse-to-fine centre attention with a per-layer time embedding (two layers per scale)."""

    def __init__(
        self, channels: int, num_centers: tuple[int, ...], heads: int, step_size: int, time_dim: int
    ) -> None:
        super().__init__()
        self.step_size = step_size
        self.layers = nn.ModuleList(CenterAttention(channels, m, heads) for m in num_centers)
        self.time_mlp = nn.Sequential(
            LearnedSinusoidalEmbedding(time_dim),
            nn.Linear(time_dim + 1, channels),
            nn.GELU(),
            nn.Linear(channels, channels),
        )

    def forward(
        self, scales: list[tuple[torch.Tensor, torch.Tensor]], batch_size: int
    ) -> torch.Tensor:
        """Coarse-to-fine (feats (N_s, C), batch (N_s,)) -> (sum N_s, 4 C), rows scale-major."""
        feats = [f for f, _ in scales]
        batches = [b for _, b in scales]
        outputs = [torch.cat(feats)]
        x, batch = feats[0], batches[0]
        for i in range(len(scales)):
            for j in range(self.step_size):
                t = torch.full((1,), float(i * self.step_size + j), device=x.device)
                x = self.layers[i * self.step_size + j](x + self.time_mlp(t), batch, batch_size)
            outputs.append(torch.cat([x] + feats[i + 1 :]))
            if i + 1 < len(scales):
                x, batch = torch.cat([x, feats[i + 1]]), torch.cat([batch, batches[i + 1]])
        return torch.cat(outputs, dim=1)


class CrossLoc3D(nn.Module):
    """``model(points: list[(N_i, 3|4)] /100 units) -> (B, output_dim)``."""

    def __init__(
        self,
        channels: int = 64,
        feature_dim: int = 512,
        clusters: int = 64,
        output_dim: int = 512,
        steps: tuple[float, ...] = QUANTIZATION_STEPS,
        num_centers: tuple[int, ...] = NUM_CENTERS,
        heads: int = 4,
        time_dim: int = 8,
    ) -> None:
        super().__init__()
        if len(num_centers) % len(steps):
            raise ValueError(
                "CrossLoc3D: num_centers must hold the same number of layers per scale"
            )
        self.steps = tuple(steps)
        self.descriptor_dim = output_dim
        self.encoders = nn.ModuleList(ScaleEncoder(channels, channels) for _ in steps)
        self.transformer = DiffusionTransformer(
            channels, tuple(num_centers), heads, len(num_centers) // len(steps), time_dim
        )
        self.fuse = nn.Sequential(
            nn.Linear(channels * (len(steps) + 1), feature_dim, bias=False),
            nn.BatchNorm1d(feature_dim),
            nn.ReLU(),
        )
        self.netvlad = NetVLAD(feature_dim, clusters, output_dim, gating=True)

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        if len(points) == 0:
            raise ValueError("CrossLoc3D needs at least one scan")
        device = next(self.parameters()).device
        scales = []
        for step, encoder in reversed(list(zip(self.steps, self.encoders, strict=True))):
            x = encoder(quantize(points, step, device))  # coarse first
            scales.append((x.feats, x.batch_index))
        feats = self.fuse(self.transformer(scales, len(points)))  # (sum N_s, feature_dim)
        batch = torch.cat([b for _, b in scales])
        order = torch.argsort(batch, stable=True)  # NetVLAD takes scan-grouped rows
        return self.netvlad(feats[order], batch[order], len(points))
