"""LoGG3D-Net (Vidanapathirana et al., ICRA 2022) with a pure-PyTorch SPVCNN backbone.

As in the benchmark (``model_logg3d/``, PROTOCOL.md 5): the clouds are scaled back to metres,
voxelised at 0.1 m with features (x, y, z, intensity); SPVCNN (torchsparse's point-voxel U-Net,
channel ratio 0.64: 20-20-40-81-163 down, 163-81-61-61 up) gives 16-d point features; second-order
pooling takes the element-wise max of the per-point outer products (16 x 16), its matrix square root
by SVD in float64, then L2 normalisation -> 256-d.

Differences from the authors' code:
- sparse convolutions are ours (``helios_lpr.model.sparse``; same semantics as torchsparse's
  stride-1 and k2 s2 convolutions and transposed convolutions onto the cached finer voxels);
- a voxel's input feature is the mean of its points (torchsparse's ``sparse_quantize`` keeps one
  arbitrary point), which makes the model independent of the point order;
- the SVD's singular values are clamped at 1e-12 before the square root so that the gradient stays
  finite, and the descriptor is returned as float32 (the authors keep float64);
- training: the point-level local consistency loss needs point correspondences between query and
  positive from their poses, which our loss interface (embeddings + masks) does not carry, so only
  the scene-level quadruplet part (margins 0.5 / 0.3, not lazy) is available (``loss.kind:
  lazy_quadruplet``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from helios_lpr.model.backbone import ResidualBlock
from helios_lpr.model.sparse import (
    SparseBatchNorm,
    SparseConv,
    SparseConvTranspose,
    SparseReLU,
    SparseTensor,
    coords_to_keys,
    keys_to_coords,
)

SPVCNN_CHANNELS = (32, 32, 64, 128, 256, 256, 128, 96, 96)
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # (8, 3)


def voxelize_metric(
    points: list[torch.Tensor], voxel_m: float, use_intensity: bool, device: torch.device
) -> SparseTensor:
    """(B,) clouds in /100 units -> stride-1 voxels of ``voxel_m`` metres.

    Features: the mean (x, y, z [m], intensity) of the voxel's points. All-zero points (augmentation
    "removals") are dropped.
    """
    if len(points) == 0:
        raise ValueError("LoGG3D voxelisation needs at least one scan")
    keys, feats = [], []
    for b, cloud in enumerate(points):
        if cloud.ndim != 2 or cloud.shape[1] < 3:
            raise ValueError(f"scan {b}: expected an (N, 3|4) tensor, got {tuple(cloud.shape)}")
        cloud = cloud.to(device=device, dtype=torch.float32)
        cloud = cloud[(cloud[:, :3] != 0).any(dim=1)]
        if len(cloud) == 0:
            raise ValueError(f"scan {b}: no non-zero points to describe")
        xyz_m = cloud[:, :3] * 100.0
        intensity = cloud[:, 3:4] if use_intensity and cloud.shape[1] > 3 else xyz_m[:, :1] * 0
        voxel = torch.floor(xyz_m / voxel_m).to(torch.int64)  # (N, 3)
        batch = torch.full((len(voxel), 1), b, dtype=torch.int64, device=device)
        keys.append(coords_to_keys(torch.cat([batch, voxel], dim=1)))
        feats.append(torch.cat([xyz_m, intensity], dim=1))
    unique, inverse = torch.unique(torch.cat(keys), sorted=True, return_inverse=True)
    point_feats = torch.cat(feats)  # (sum N, 4)
    sums = point_feats.new_zeros(len(unique), 4).index_add(0, inverse, point_feats)
    counts = torch.bincount(inverse, minlength=len(unique)).to(point_feats.dtype)
    return SparseTensor(keys_to_coords(unique), sums / counts[:, None], 1, len(points))


def find_rows(x: SparseTensor, keys: torch.Tensor) -> torch.Tensor:
    """Row of x holding each key (any shape), or len(x.coords) where the voxel does not exist."""
    voxel_keys = coords_to_keys(x.coords)
    order = torch.argsort(voxel_keys)
    sorted_keys = voxel_keys[order]
    pos = torch.searchsorted(sorted_keys, keys).clamp_(max=len(sorted_keys) - 1)
    found = sorted_keys[pos] == keys
    return torch.where(found, order[pos], torch.full_like(pos, len(sorted_keys)))


def _cell_keys(x: SparseTensor, point_coords: torch.Tensor, corners: torch.Tensor) -> torch.Tensor:
    """Keys of the stride-s cells floor(p / s) s + corner s: (P, 4), (K, 3) -> (P, K)."""
    s = x.stride
    base = torch.div(point_coords[:, 1:], s, rounding_mode="floor") * s  # (P, 3)
    cells = base[:, None, :] + corners[None, :, :] * s  # (P, K, 3)
    batch = point_coords[:, None, :1].expand(-1, corners.shape[0], 1)
    return coords_to_keys(torch.cat([batch, cells], dim=2).reshape(-1, 4)).view(len(base), -1)


def voxel_to_point(x: SparseTensor, point_coords: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of x's features at the points (torchsparse ``voxel_to_point``):
    weights of missing corners are zeroed and the rest renormalised. (P, 4) -> (P, C)."""
    if x.stride == 1:
        rows = find_rows(x, coords_to_keys(point_coords))
        return x.feats[rows]
    corners = _CORNERS.to(point_coords.device)
    rows = find_rows(x, _cell_keys(x, point_coords, corners))  # (P, 8), N where absent
    s = x.stride
    frac = torch.remainder(point_coords[:, 1:], s).to(x.feats.dtype) / s  # (P, 3) in [0, 1)
    w = torch.where(corners[None].bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(dim=2)
    w = w * (rows < len(x.feats))
    w = w / (w.sum(dim=1, keepdim=True) + 1e-8)  # (P, 8)
    padded = torch.cat([x.feats, x.feats.new_zeros(1, x.feats.shape[1])])
    # sum_k w[p, k] padded[rows[p, k]] without the (P, 8, C) gather (7-15x faster on CPU).
    return F.embedding_bag(rows, padded, per_sample_weights=w.to(padded.dtype), mode="sum")


def point_to_voxel(
    x: SparseTensor, point_coords: torch.Tensor, feats: torch.Tensor
) -> SparseTensor:
    """Mean of the point features in each of x's voxels (torchsparse ``point_to_voxel``)."""
    zero = torch.zeros(1, 3, dtype=torch.int64, device=point_coords.device)
    rows = find_rows(x, _cell_keys(x, point_coords, zero))[:, 0]
    if bool((rows == len(x.coords)).any()):
        raise ValueError("point_to_voxel: a point has no voxel at this stride")
    sums = feats.new_zeros(len(x.coords), feats.shape[1]).index_add(0, rows, feats)
    counts = torch.bincount(rows, minlength=len(x.coords)).clamp_(min=1).to(feats.dtype)
    return x.replace_feats(sums / counts[:, None])


def conv_bn_relu(c_in: int, c_out: int, kernel_size: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        SparseConv(c_in, c_out, kernel_size, stride), SparseBatchNorm(c_out), SparseReLU()
    )


class UpStage(nn.Module):
    """k2 s2 transposed conv + BN + ReLU onto the skip voxels, concatenation, 2 residual blocks."""

    def __init__(self, c_in: int, c_skip: int, c_out: int) -> None:
        super().__init__()
        self.up = SparseConvTranspose(c_in, c_out)
        self.norm = SparseBatchNorm(c_out)
        self.blocks = nn.Sequential(
            ResidualBlock(c_out + c_skip, c_out), ResidualBlock(c_out, c_out)
        )

    def forward(self, x: SparseTensor, skip: SparseTensor) -> SparseTensor:
        y = torch.relu(self.norm(self.up(x, skip)).feats)
        return self.blocks(skip.replace_feats(torch.cat([y, skip.feats], dim=1)))


def point_mlp(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(c_in, c_out), nn.BatchNorm1d(c_out), nn.ReLU())


class SPVCNN(nn.Module):
    """Point-voxel U-Net: stride-1 voxels -> per-voxel "point" features (P, output_dim)."""

    def __init__(self, output_dim: int = 16, cr: float = 0.64, in_channels: int = 4) -> None:
        super().__init__()
        cs = [int(cr * c) for c in SPVCNN_CHANNELS]
        self.stem = nn.Sequential(
            conv_bn_relu(in_channels, cs[0], 3), conv_bn_relu(cs[0], cs[0], 3)
        )
        self.stages = nn.ModuleList(
            nn.Sequential(
                conv_bn_relu(cs[i], cs[i], 2, 2),
                ResidualBlock(cs[i], cs[i + 1]),
                ResidualBlock(cs[i + 1], cs[i + 1]),
            )
            for i in range(4)
        )
        skips = [cs[3], cs[2], cs[1], cs[0]]
        ins = [cs[4], cs[5], cs[6], cs[7]]
        self.ups = nn.ModuleList(UpStage(ins[i], skips[i], cs[5 + i]) for i in range(4))
        self.point_transforms = nn.ModuleList(
            [point_mlp(cs[0], cs[4]), point_mlp(cs[4], cs[6]), point_mlp(cs[6], cs[8])]
        )
        self.dropout = nn.Dropout(0.3)
        self.classifier = nn.Linear(cs[8], output_dim)

    def forward(self, x0: SparseTensor) -> torch.Tensor:
        x0 = self.stem(x0)
        points = x0.coords  # the "points" are the stride-1 voxels, as in LoGG3D's input
        z0 = x0.feats  # voxel_to_point / point_to_voxel at stride 1 are identities
        levels = [x0]
        for stage in self.stages:
            levels.append(stage(levels[-1]))
        x0, x1, x2, x3, x4 = levels
        z1 = voxel_to_point(x4, points) + self.point_transforms[0](z0)
        y = point_to_voxel(x4, points, z1)
        y = self.ups[1](self.ups[0](y.replace_feats(self.dropout(y.feats)), x3), x2)
        z2 = voxel_to_point(y, points) + self.point_transforms[1](z1)
        y = point_to_voxel(y, points, z2)
        y = self.ups[3](self.ups[2](y.replace_feats(self.dropout(y.feats)), x1), x0)
        z3 = voxel_to_point(y, points) + self.point_transforms[2](z2)
        return self.classifier(z3)


def second_order_pooling(
    feats: torch.Tensor, counts: list[int], eps: float = 1e-12
) -> torch.Tensor:
    """Per scan: max over points of f f^T, matrix square root (SVD, float64), flatten, L2-normalise.

    (P, d) scan-ordered features -> (B, d * d) float32.
    """
    pooled = []
    for part in feats.split(counts):
        outer = part[:, :, None] * part[:, None, :]  # (n, d, d)
        # amax, not max(dim=0): same values, ~8x faster on CPU (no argmax); ties split the grad.
        pooled.append(outer.amax(dim=0))
    m = torch.stack(pooled).double()  # (B, d, d)
    u, s, vh = torch.linalg.svd(m)
    root = u @ torch.diag_embed(s.clamp(min=eps).sqrt()) @ vh
    return F.normalize(root.reshape(len(counts), -1), dim=1).float()


class LoGG3DNet(nn.Module):
    """``model(points: list[(N_i, 3|4)] /100 units) -> (B, feature_dim ** 2)``."""

    def __init__(
        self,
        feature_dim: int = 16,
        cr: float = 0.64,
        voxel_m: float = 0.1,
        use_intensity: bool = True,
    ) -> None:
        super().__init__()
        self.voxel_m, self.use_intensity = voxel_m, use_intensity
        self.backbone = SPVCNN(output_dim=feature_dim, cr=cr)
        self.descriptor_dim = feature_dim * feature_dim

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        device = next(self.parameters()).device
        voxels = voxelize_metric(points, self.voxel_m, self.use_intensity, device)
        point_feats = self.backbone(voxels)  # (P, d), rows sorted by (batch, x, y, z)
        counts = torch.bincount(voxels.coords[:, 0], minlength=len(points)).tolist()
        return second_order_pooling(point_feats, counts)
