"""Building blocks of the baselines against direct reference computations."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from helios_lpr.model.baselines.crossloc3d import StridedConv3
from helios_lpr.model.baselines.logg3d import point_to_voxel, second_order_pooling, voxel_to_point
from helios_lpr.model.baselines.netvlad import NetVLAD
from helios_lpr.model.sparse import SparseTensor


def _dense_netvlad(m: NetVLAD, x: torch.Tensor) -> torch.Tensor:
    """The PointNetVLAD reference on a (B, N, D) tensor, written out step by step."""
    b, n, d = x.shape
    act = torch.matmul(x, m.cluster_weights)  # (B, N, K)
    act = m.assignment_bn(act.view(-1, m.clusters)).view(b, n, m.clusters)
    act = F.softmax(act, dim=-1)
    a = act.sum(-2, keepdim=True) * m.centres  # (B, D, K)
    vlad = torch.matmul(act.transpose(2, 1), x).transpose(2, 1) - a  # (B, D, K)
    vlad = F.normalize(F.normalize(vlad, dim=1).reshape(b, -1), dim=1)
    out = m.output_bn(vlad @ m.projection)
    return out * torch.sigmoid(m.gating.bn(out @ m.gating.weight))


def test_packed_netvlad_equals_the_dense_reference_for_equal_sizes():
    torch.manual_seed(0)
    m = NetVLAD(feature_dim=16, clusters=4, output_dim=8).train()
    x = torch.randn(3, 50, 16)
    batch = torch.arange(3).repeat_interleave(50)
    packed = m(x.reshape(-1, 16), batch, 3)
    torch.testing.assert_close(packed, _dense_netvlad(m, x), rtol=1e-4, atol=1e-5)


def _tensor(coords: list[list[int]], feats: torch.Tensor, stride: int) -> SparseTensor:
    return SparseTensor(torch.tensor(coords, dtype=torch.int64), feats, stride, 1)


def test_voxel_to_point_is_trilinear_over_existing_corners():
    # Stride-2 voxels at x = 0 and x = 2 (y = z = 0); a point at x = 1 sits halfway between them.
    coarse = _tensor([[0, 0, 0, 0], [0, 2, 0, 0]], torch.tensor([[1.0], [3.0]]), 2)
    points = torch.tensor([[0, 1, 0, 0], [0, 0, 1, 1], [0, 2, 0, 0]])
    out = voxel_to_point(coarse, points)
    # (1, 0, 0): halfway -> 2; (0, 1, 1): only the x = 0 corner exists -> 1; (2, 0, 0): exact -> 3
    torch.testing.assert_close(out[:, 0], torch.tensor([2.0, 1.0, 3.0]), atol=1e-6, rtol=0)


def test_point_to_voxel_averages_the_points_of_each_voxel():
    coarse = _tensor([[0, 0, 0, 0], [0, 2, 0, 0]], torch.zeros(2, 1), 2)
    points = torch.tensor([[0, 0, 0, 0], [0, 1, 1, 1], [0, 3, 0, 1]])
    out = point_to_voxel(coarse, points, torch.tensor([[1.0], [3.0], [7.0]]))
    torch.testing.assert_close(out.feats[:, 0], torch.tensor([2.0, 7.0]))


def test_strided_k3_conv_equals_dense_conv3d_at_the_occupied_parents():
    torch.manual_seed(0)
    size = 6
    occupied = torch.rand(size, size, size) < 0.3
    dense = torch.randn(1, 2, size, size, size) * occupied
    coords = torch.nonzero(occupied)  # (N, 3)
    x = SparseTensor(
        torch.cat([torch.zeros(len(coords), 1, dtype=torch.int64), coords], dim=1),
        dense[0, :, coords[:, 0], coords[:, 1], coords[:, 2]].T.contiguous(), 1, 1,
    )
    conv = StridedConv3(2, 3)
    y = conv(x)
    weight = conv.weight.view(3, 3, 3, 2, 3).permute(4, 3, 0, 1, 2)  # (C_out, C_in, 3, 3, 3)
    ref = F.conv3d(dense, weight, stride=2, padding=1)[0]  # output i <-> input centre 2 i
    c = y.coords[:, 1:] // 2
    torch.testing.assert_close(y.feats, ref[:, c[:, 0], c[:, 1], c[:, 2]].T, rtol=1e-4, atol=1e-5)
    assert y.stride == 2 and bool((y.coords[:, 1:] % 2 == 0).all())


def test_second_order_pooling_is_the_normalised_square_root_of_the_max_outer_product():
    torch.manual_seed(0)
    feats = torch.randn(40, 4)
    out = second_order_pooling(feats, [15, 25])
    assert out.shape == (2, 16)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2))
    pooled = (feats[:15, :, None] * feats[:15, None, :]).max(dim=0).values.double()
    u, s, vh = torch.linalg.svd(pooled)
    root = (u @ torch.diag(s.sqrt()) @ vh).flatten()
    torch.testing.assert_close(out[0].double(), root / root.norm(), rtol=1e-5, atol=1e-6)
