"""MinkFPN backbone: shapes, strides, gradients, invariances (any attention module)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from _model_helpers import lidar_like_scan
from helios_lpr.model.backbone import MinkFPN
from helios_lpr.model.helios_net import HeliosNet
from helios_lpr.model.quantize import quantize
from helios_lpr.model.sparse import SparseTensor, segment_mean, set_conv_algorithm


class ScaledIdentityAttention(nn.Module):
    """Stand-in for the window attention: a learnable per-channel scale (gradients are checked)."""

    def __init__(self, channels: int, level: int) -> None:
        super().__init__()
        self.level = level
        self.scale = nn.Parameter(torch.ones(channels))

    def forward(self, x: SparseTensor) -> torch.Tensor:
        return x.feats * self.scale


class MeanHead(nn.Module):
    """Stand-in aggregator: per-scan mean, linear map, L2 normalisation."""

    def __init__(self, channels: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(channels, dim)

    def forward(self, feats: torch.Tensor, batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        return nn.functional.normalize(self.proj(segment_mean(feats, batch, batch_size)), dim=1)


def _net(block: str = "sphereformer", attention: str = "local+expansion") -> HeliosNet:
    torch.manual_seed(0)
    factory = ScaledIdentityAttention if block == "sphereformer" and attention != "none" else None
    backbone = MinkFPN(block=block, attention=attention, attention_factory=factory)
    return HeliosNet(backbone, MeanHead(256, 16), descriptor_dim=16)


@pytest.fixture(scope="module")
def scans() -> list[torch.Tensor]:
    rng = np.random.default_rng(1)
    return [
        lidar_like_scan(rng, 2500),
        lidar_like_scan(rng, 1500, radius_m=30.0),
        lidar_like_scan(rng, 800),
    ]


def test_backbone_levels_strides_and_channels(scans):
    backbone = _net().backbone.eval()
    x = quantize(scans[:2])
    out = backbone(x)
    assert out.stride == 4 and out.feats.shape[1] == 256
    expected = torch.unique(torch.div(x.coords[:, 1:], 4, rounding_mode="floor") * 4 + 0, dim=0)
    assert (
        out.coords.shape[0]
        == torch.unique(
            torch.cat([x.coords[:, :1], torch.div(x.coords[:, 1:], 4, rounding_mode="floor")], 1),
            dim=0,
        ).shape[0]
    )
    assert expected.shape[0] <= out.coords.shape[0]
    assert bool((out.coords[:, 1:] % 4 == 0).all())
    assert bool(torch.isfinite(out.feats).all())


def test_attention_sits_in_four_blocks_and_two_laterals():
    net = _net()
    attentions = [m for m in net.modules() if isinstance(m, ScaledIdentityAttention)]
    assert [(a.scale.numel(), a.level) for a in attentions] == [
        (64, 0),
        (128, 1),
        (64, 2),
        (32, 3),
        (256, 2),
        (256, 1),
    ]


def test_parameter_count_of_the_backbone_matches_network_md():
    # NETWORK.md 4: backbone about 3.64 M parameters (conv weights, BN; attention adds its own).
    net = MinkFPN(block="sphereformer", attention="none")
    n = sum(p.numel() for p in net.parameters())
    assert 2.5e6 < n < 3.7e6


@pytest.mark.parametrize(
    "block,attention",
    [
        ("sphereformer", "local+expansion"),
        pytest.param("sphereformer", "none", marks=pytest.mark.slow),
        ("eca", "none"),
    ],
)
def test_every_parameter_receives_a_gradient(scans, block, attention):
    net = _net(block, attention).train()
    out = net(scans[:2])
    assert out.shape == (2, 16) and bool(torch.isfinite(out).all())
    (out * torch.randn_like(out)).sum().backward()
    missing = [
        n for n, p in net.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)
    ]
    assert not missing


def test_descriptor_invariant_to_point_order(scans):
    net = _net().eval()
    perm = torch.from_numpy(np.random.default_rng(3).permutation(scans[0].shape[0]))
    with torch.no_grad():
        a, b = net([scans[0]]), net([scans[0][perm]])
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


@pytest.mark.parametrize("block", [pytest.param("sphereformer", marks=pytest.mark.slow), "eca"])
def test_descriptor_same_alone_and_in_a_batch(scans, block):
    net = _net(block, "local+expansion" if block == "sphereformer" else "none").eval()
    with torch.no_grad():
        batch = net(scans)
        alone = torch.cat([net([s]) for s in scans])
    torch.testing.assert_close(batch, alone, rtol=1e-5, atol=1e-5)


def test_naive_and_gemm_algorithms_give_the_same_network_output(scans):
    net = _net().eval()
    with torch.no_grad():
        fast = net(scans[1:2])
        set_conv_algorithm(net, "naive")
        slow = net(scans[1:2])
    torch.testing.assert_close(fast, slow, rtol=1e-5, atol=1e-5)


def test_eca_block_rejects_window_attention():
    with pytest.raises(ValueError, match="no window attention"):
        MinkFPN(block="eca", attention="local")
    with pytest.raises(ValueError, match="unknown attention mode"):
        MinkFPN(attention="global")


def test_attention_residual_adds_the_attention_output_where_the_default_replaces_it():
    from helios_lpr.model.backbone import SparseAttention

    coords = torch.tensor([[0, 0, 0, 0], [0, 2, 0, 0]])
    x = SparseTensor(coords, torch.tensor([[1.0, 2.0], [3.0, 4.0]]), 2, 1)
    attention = ScaledIdentityAttention(2, 0)
    with torch.no_grad():
        attention.scale.fill_(3.0)
    assert torch.equal(SparseAttention(attention).forward(x).feats, 3 * x.feats)
    assert torch.equal(SparseAttention(attention, residual=True).forward(x).feats, 4 * x.feats)
    fpn = MinkFPN(attention_factory=ScaledIdentityAttention, attention_residual=True)
    wrappers = [m for m in fpn.modules() if isinstance(m, SparseAttention)]
    assert len(wrappers) == 6 and all(m.residual for m in wrappers)  # 4 blocks + 2 laterals
