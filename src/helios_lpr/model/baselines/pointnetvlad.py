"""PointNetVLAD (Uy and Lee, CVPR 2018) as trained by the HeLiPR benchmark (PROTOCOL.md 5).

PointNet with an input transform (3x3) and a feature transform (64x64), both T-Nets without batch
norm and with a zero-initialised last layer (identity at the start); shared per-point MLPs 64-64 |
64-128-1024 with batch norm (the last one without ReLU), then NetVLAD with 64 clusters, a 256-d
projection and context gating; the descriptor is not normalised. Input: xyz in benchmark (/100)
units, 8192 points.

Per-point layers run on the packed points of the whole batch (batch norm statistics over all points,
as the reference's BatchNorm2d over B x N), and max-pooling is per scan, so scans may have different
sizes; with equal sizes the computation equals the reference's (B, 1, N, 3) tensor path.

Training recipe (not part of the model; see ``helios_lpr.losses.quadruplet``): lazy quadruplet loss,
margins 0.5 / 0.2, 2 positives and 18 negatives per query, Adam. **Learning-rate quirk**: the
reference asks for 5e-6 decayed by 0.9 every 5 epochs but clips it from below at 1e-5, and the value
is only read when the optimiser is built, so the effective rate is a constant 1e-5 for all 50
epochs.
"""

from __future__ import annotations

import torch
from torch import nn

from helios_lpr.model.baselines.netvlad import NetVLAD

EFFECTIVE_LEARNING_RATE = 1e-5  # max(5e-6 * 0.9 ** (epoch // 5), 1e-5), fixed at optimiser creation


def shared_mlp(channels: list[int], batch_norm: bool, last_relu: bool = True) -> nn.Sequential:
    """Per-point MLP (the reference's 1x1 Conv2d stack) on packed (N, C) features."""
    layers: list[nn.Module] = []
    for i, (c_in, c_out) in enumerate(zip(channels[:-1], channels[1:], strict=True)):
        layers.append(nn.Linear(c_in, c_out))
        if batch_norm:
            layers.append(nn.BatchNorm1d(c_out))
        if last_relu or i < len(channels) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def segment_max(x: torch.Tensor, counts: list[int]) -> torch.Tensor:
    """Per-scan max over points of scan-ordered packed rows: (N, C) -> (B, C); empty scans get 0.

    ``amax`` rather than ``max(dim=0)``: the same values, an order of magnitude faster on CPU (no
    argmax); at exact ties the gradient is split among the tied rows instead of going to one.
    """
    empty = x.new_zeros(x.shape[1])
    return torch.stack([part.amax(dim=0) if len(part) else empty for part in x.split(counts)])


# Rows of x per chunk of the fused linear + max: (C, rows) fp32 products of at most ~16 MB.
_LINEAR_MAX_CHUNK_ELEMENTS = 1 << 22


class _LinearSegmentMax(torch.autograd.Function):
    """Per-scan max over rows of ``x W^T + b`` without materialising the (N, C) products.

    Forward evaluates the products in chunks of rows (as (C, rows), so the max runs over the
    contiguous dimension) and keeps, per scan and channel, the value and the row that attains it.
    Backward routes each gradient entry to that row only (as ``torch.max(dim=0)``), which costs a
    (B, C, C_in) gather instead of the two dense (N, C) x (C, C_in) products of the unfused layers.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, counts: list[int]):
        c = weight.shape[0]
        step = max(1, _LINEAR_MAX_CHUNK_ELEMENTS // max(1, c))
        out = x.new_zeros(len(counts), c)  # empty scans: 0, no gradient
        arg = torch.zeros(len(counts), c, dtype=torch.int64, device=x.device)
        start = 0
        for b, n in enumerate(counts):
            best = best_row = None
            for r0 in range(start, start + n, step):
                rows = x[r0 : min(r0 + step, start + n)]
                if bias is None:
                    z = weight @ rows.t()  # (C, rows)
                else:
                    z = torch.addmm(bias[:, None], weight, rows.t())
                value, row = z.max(dim=1)
                row = row + r0
                if best is None:
                    best, best_row = value, row
                else:  # the earlier row wins ties; NaN propagates as in torch.max
                    better = (value > best) | value.isnan()
                    best = torch.where(better, value, best)
                    best_row = torch.where(better, row, best_row)
            if best is not None:
                out[b], arg[b] = best, best_row
            start += n
        ctx.save_for_backward(x, weight, arg)
        ctx.nonempty = [n > 0 for n in counts]
        ctx.has_bias = bias is not None
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        x, weight, arg = ctx.saved_tensors
        nonempty = torch.tensor(ctx.nonempty, dtype=grad_out.dtype, device=grad_out.device)
        g = grad_out * nonempty[:, None]  # (B, C); empty scans have no row to receive it
        b, c = g.shape
        index = arg.reshape(-1)
        grad_x = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            contrib = (g[:, :, None] * weight[None].to(g.dtype)).reshape(b * c, -1)  # (B C, C_in)
            grad_x = torch.zeros_like(x).index_add_(0, index, contrib.to(x.dtype))
        if ctx.needs_input_grad[1]:
            rows = x.index_select(0, index).view(b, c, -1).to(g.dtype)  # (B, C, C_in)
            grad_weight = torch.einsum("bc,bci->ci", g, rows).to(weight.dtype)
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_bias = g.sum(dim=0).to(weight.dtype)
        return grad_x, grad_weight, grad_bias, None


def linear_segment_max(x: torch.Tensor, linear: nn.Linear, counts: list[int]) -> torch.Tensor:
    """``segment_max(linear(x), counts)`` (values equal; gradient as ``torch.max(dim=0)``'s, i.e.
    to one row at exact ties), without the (N, C) intermediate: (N, C_in) -> (B, C)."""
    return _LinearSegmentMax.apply(x, linear.weight, linear.bias, list(counts))


class TNet(nn.Module):
    """T-Net: per-point MLP k-64-128-1024, max-pool, FC 512-256-k*k, + identity (no batch norm)."""

    def __init__(self, k: int) -> None:
        super().__init__()
        self.k = k
        self.point_mlp = shared_mlp([k, 64, 128, 1024], batch_norm=False)
        self.head = shared_mlp([1024, 512, 256], batch_norm=False)
        self.out = nn.Linear(256, k * k)
        nn.init.zeros_(self.out.weight)  # starts as the identity transform, as the reference
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, counts: list[int]) -> torch.Tensor:
        # segment_max(point_mlp(x)) computed as relu(max(last linear)) (relu is monotone, so the
        # values are equal) by the fused linear + max: no (N, 1024) products, cheap backward.
        *hidden, last, relu = self.point_mlp
        for layer in hidden:
            x = layer(x)
        pooled = relu(linear_segment_max(x, last, counts))  # (B, 1024)
        delta = self.out(self.head(pooled)).view(len(counts), self.k, self.k)
        return delta + torch.eye(self.k, dtype=x.dtype, device=x.device)


class PointNetVLAD(nn.Module):
    """``model(points: list[(N_i, 3|4)] /100 units) -> (B, 256)``."""

    def __init__(
        self,
        output_dim: int = 256,
        clusters: int = 64,
        feature_dim: int = 1024,
        feature_transform: bool = True,
        gating: bool = True,
    ) -> None:
        super().__init__()
        self.descriptor_dim = output_dim
        self.input_transform = TNet(3)
        self.mlp1 = shared_mlp([3, 64, 64], batch_norm=True)
        self.feature_transform = TNet(64) if feature_transform else None
        self.mlp2 = shared_mlp([64, 64, 128, feature_dim], batch_norm=True, last_relu=False)
        self.netvlad = NetVLAD(feature_dim, clusters, output_dim, gating=gating)

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        xyz, batch = pack_points(points, "PointNetVLAD")
        batch_size = len(points)
        counts = [len(p) for p in points]
        xyz = apply_per_scan(xyz, self.input_transform(xyz, counts), counts)
        x = self.mlp1(xyz)  # (N, 64)
        if self.feature_transform is not None:
            x = apply_per_scan(x, self.feature_transform(x, counts), counts)
        return self.netvlad(self.mlp2(x), batch, batch_size)


def apply_per_scan(x: torch.Tensor, transforms: torch.Tensor, counts: list[int]) -> torch.Tensor:
    """Row vectors times each scan's matrix: (N, k) packed in scan order, (B, k, k) -> (N, k)."""
    return torch.cat([part @ t for part, t in zip(x.split(counts), transforms, strict=True)])


def pack_points(points: list[torch.Tensor], where: str) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) list of (N_i, >=3) clouds -> packed xyz (sum N_i, 3) float32, batch index (sum N_i,)."""
    if len(points) == 0:
        raise ValueError(f"{where}: needs at least one scan")
    for b, cloud in enumerate(points):
        if cloud.ndim != 2 or cloud.shape[1] < 3 or cloud.shape[0] == 0:
            raise ValueError(
                f"{where}: scan {b} must be a non-empty (N, 3|4) tensor, got {tuple(cloud.shape)}"
            )
    xyz = torch.cat([p[:, :3].float() for p in points])
    counts = torch.tensor([len(p) for p in points], device=xyz.device)
    batch = torch.repeat_interleave(torch.arange(len(points), device=xyz.device), counts)
    return xyz, batch
