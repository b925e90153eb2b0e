"""Building blocks of the baselines against direct reference computations."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from helios_lpr.model.baselines import pointnetvlad
from helios_lpr.model.baselines.crossloc3d import StridedConv3
from helios_lpr.model.baselines.logg3d import (
    _CORNERS,
    _cell_keys,
    find_rows,
    point_to_voxel,
    second_order_pooling,
    voxel_to_point,
)
from helios_lpr.model.baselines.netvlad import NetVLAD
from helios_lpr.model.baselines.pointnetvlad import TNet, linear_segment_max, segment_max
from helios_lpr.model.sparse import SparseTensor, coords_to_keys, keys_to_coords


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


@pytest.mark.parametrize("c_in", [2, 8])  # 2: one dense GEMM; 8: the grouped pairs ("auto")
def test_strided_k3_conv_equals_dense_conv3d_at_the_occupied_parents(c_in):
    torch.manual_seed(0)
    size = 6
    occupied = torch.rand(size, size, size) < 0.3
    dense = torch.randn(1, c_in, size, size, size) * occupied
    coords = torch.nonzero(occupied)  # (N, 3)
    x = SparseTensor(
        torch.cat([torch.zeros(len(coords), 1, dtype=torch.int64), coords], dim=1),
        dense[0, :, coords[:, 0], coords[:, 1], coords[:, 2]].T.contiguous(), 1, 1,
    )
    conv = StridedConv3(c_in, 3)
    y = conv(x)
    weight = conv.weight.view(3, 3, 3, c_in, 3).permute(4, 3, 0, 1, 2)  # (C_out, C_in, 3, 3, 3)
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


# ------------------------------------------------------------------------------------------------
# Fast formulations against the slower ones they replaced (same values and gradients).


def _voxel_to_point_gathered(x: SparseTensor, point_coords: torch.Tensor) -> torch.Tensor:
    """The former voxel_to_point: gather the (P, 8, C) corner features, weight, sum."""
    corners = _CORNERS.to(point_coords.device)
    rows = find_rows(x, _cell_keys(x, point_coords, corners))
    s = x.stride
    frac = torch.remainder(point_coords[:, 1:], s).to(x.feats.dtype) / s
    w = torch.where(corners[None].bool(), frac[:, None, :], 1.0 - frac[:, None, :]).prod(dim=2)
    w = w * (rows < len(x.feats))
    w = w / (w.sum(dim=1, keepdim=True) + 1e-8)
    padded = torch.cat([x.feats, x.feats.new_zeros(1, x.feats.shape[1])])
    return (padded[rows] * w[..., None]).sum(dim=1)


def test_voxel_to_point_equals_the_gathered_weighted_sum():
    torch.manual_seed(0)
    points = torch.cat([torch.randint(0, 2, (300, 1)), torch.randint(-20, 20, (300, 3))], dim=1)
    stride = 4
    parent = torch.cat([points[:, :1], torch.div(points[:, 1:], stride, rounding_mode="floor")], 1)
    keys = torch.unique(coords_to_keys(parent * torch.tensor([1, stride, stride, stride])))
    coarse = keys_to_coords(keys)[torch.rand(len(keys)) < 0.7]  # some corners missing
    feats = torch.randn(len(coarse), 5, requires_grad=True)
    x = SparseTensor(coarse, feats, stride, 2)
    grad = torch.randn(len(points), 5)
    fast = voxel_to_point(x, points)
    (g_fast,) = torch.autograd.grad((fast * grad).sum(), feats)
    slow = _voxel_to_point_gathered(x, points)
    (g_slow,) = torch.autograd.grad((slow * grad).sum(), feats)
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(g_fast, g_slow, rtol=1e-5, atol=1e-6)


def test_second_order_pooling_gradient_equals_the_max_formulation():
    torch.manual_seed(0)
    feats = torch.randn(40, 4, requires_grad=True)
    weights = torch.randn(2, 16)
    (fast,) = torch.autograd.grad((second_order_pooling(feats, [15, 25]) * weights).sum(), feats)
    pooled = torch.stack(
        [(p[:, :, None] * p[:, None, :]).max(dim=0).values for p in feats.split([15, 25])]
    ).double()  # the former max(dim=0) pooling
    u, s, vh = torch.linalg.svd(pooled)
    root = F.normalize((u @ torch.diag_embed(s.clamp(min=1e-12).sqrt()) @ vh).reshape(2, -1), dim=1)
    (slow,) = torch.autograd.grad((root.float() * weights).sum(), feats)
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-6)


def _max_per_scan(x: torch.Tensor, counts: list[int]) -> torch.Tensor:
    """The former segment_max: max(dim=0).values per scan, 0 for an empty scan."""
    empty = x.new_zeros(x.shape[1])
    return torch.stack([p.max(dim=0).values if len(p) else empty for p in x.split(counts)])


def test_segment_max_equals_max_per_scan():
    x = torch.randn(30, 6)
    torch.testing.assert_close(segment_max(x, [10, 0, 20]), _max_per_scan(x, [10, 0, 20]))


@pytest.mark.parametrize("duplicates", [False, True])
def test_linear_segment_max_equals_linear_then_max(monkeypatch, duplicates):
    # Small chunks: several per scan, so the merge across chunks is exercised; an empty scan.
    monkeypatch.setattr(pointnetvlad, "_LINEAR_MAX_CHUNK_ELEMENTS", 7 * 16)
    torch.manual_seed(0)
    counts = [23, 0, 40, 9]
    x = torch.randn(sum(counts), 5)
    if duplicates:  # exact ties: whole duplicated points, as zero-padding rows would give
        x[30:40] = x[25:35].clone()
    x.requires_grad_(True)
    linear = torch.nn.Linear(5, 16)
    weights = torch.randn(len(counts), 16)
    fast = linear_segment_max(x, linear, counts)
    fast_grads = torch.autograd.grad((fast * weights).sum(), [x, linear.weight, linear.bias])
    slow = _max_per_scan(linear(x), counts)
    slow_grads = torch.autograd.grad((slow * weights).sum(), [x, linear.weight, linear.bias])
    torch.testing.assert_close(fast, slow)
    # At ties the row receiving the gradient may differ, the parameter gradients may not.
    first = 1 if duplicates else 0
    for a, b in zip(fast_grads[first:], slow_grads[first:], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    if duplicates:
        torch.testing.assert_close(fast_grads[0].sum(0), slow_grads[0].sum(0), rtol=1e-5, atol=1e-5)


def test_tnet_equals_the_unfused_point_mlp_and_max():
    torch.manual_seed(0)
    tnet = TNet(3)
    torch.nn.init.normal_(tnet.out.weight, std=0.1)  # not the identity: gradients reach the MLP
    x = torch.randn(70, 3)
    counts = [30, 40]

    def unfused() -> torch.Tensor:  # the former TNet.forward
        pooled = _max_per_scan(tnet.point_mlp(x), counts)
        delta = tnet.out(tnet.head(pooled)).view(2, 3, 3)
        return delta + torch.eye(3)

    weights = torch.randn(2, 3, 3)
    params = list(tnet.parameters())
    fast = tnet(x, counts)
    fast_grads = torch.autograd.grad((fast * weights).sum(), params)
    slow = unfused()
    slow_grads = torch.autograd.grad((slow * weights).sum(), params)
    torch.testing.assert_close(fast, slow)
    for a, b in zip(fast_grads, slow_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
