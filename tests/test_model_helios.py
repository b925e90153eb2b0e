"""HeLiOS end to end (window attention + SALAD): presets, ablations, gradients, invariances, real
scans."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from _model_helpers import lidar_like_scan
from helios_lpr.model import build_model
from helios_lpr.model.attention import LocalSphericalAttention

# (name, overrides, dimension): both presets, the paper's (m, l, e) ablation corners, the attention
# ablation (none / full-radius / local without expansion / local + expansion = the default). The
# presets run in the default suite, the other variants under -m slow.
VARIANTS = [
    ("helios", {}, 8448),
    ("helios-s", {}, 256),
    pytest.param("helios", {"m": 32, "l": 64, "e": 256}, 2304, marks=pytest.mark.slow),
    pytest.param("helios", {"m": 16, "l": 32, "e": 0}, 512, marks=pytest.mark.slow),
    pytest.param("helios-s", {"attention": "none"}, 256, marks=pytest.mark.slow),
    pytest.param("helios-s", {"attention": "full-radius"}, 256, marks=pytest.mark.slow),
    pytest.param("helios-s", {"attention": "local"}, 256, marks=pytest.mark.slow),
]


def _variant_id(name: str, overrides: dict) -> str:
    return name + "".join(f"-{k}={v}" for k, v in overrides.items())


IDS = [_variant_id(*(v.values if hasattr(v, "values") else v)[:2]) for v in VARIANTS]


@pytest.fixture(scope="module")
def scans() -> list[torch.Tensor]:
    rng = np.random.default_rng(5)
    return [lidar_like_scan(rng, 1500), lidar_like_scan(rng, 700, radius_m=25.0)]


def _model(name: str, overrides: dict) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(name, **overrides)


@pytest.mark.parametrize(("name", "overrides", "dim"), VARIANTS, ids=IDS)
def test_shape_unit_norm_and_gradient_reaches_every_parameter(scans, name, overrides, dim):
    model = _model(name, overrides).train()
    assert model.descriptor_dim == dim
    out = model(scans)
    assert out.shape == (2, dim) and out.dtype == torch.float32
    assert bool(torch.isfinite(out).all())
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2))
    (out * torch.randn(out.shape, generator=torch.Generator().manual_seed(1))).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.parameters())
    # Only the query/key RPE tables may get an exactly zero gradient: they act through the softmax,
    # which is constant where every window of a module holds one voxel (cubic branches at stride >=
    # 4, NETWORK.md bug 5; coarse spherical windows of small scans). At stride 2 they must learn.
    zero = {n for n, p in model.named_parameters() if not bool(p.grad.abs().sum() > 0)}
    assert all(n.endswith(("rpe.query", "rpe.key")) for n in zero), sorted(zero)
    assert not any(n.startswith("backbone.blocks.0.") for n in zero), sorted(zero)


def test_token_branch_exists_only_with_e_positive():
    small, large = _model("helios-s", {}), _model("helios", {})
    assert not any("gem" in n or "token" in n for n, _ in small.named_parameters())
    assert any("gem" in n for n, _ in large.named_parameters())
    assert any("token" in n for n, _ in large.named_parameters())


def test_parameter_counts_match_network_md():
    # NETWORK.md 4: HeLiOS about 4.26 M; HeLiOS-S 4.18 M including the unused token MLP (0.26 M),
    # which we do not build.
    n_helios = sum(p.numel() for p in _model("helios", {}).parameters())
    n_small = sum(p.numel() for p in _model("helios-s", {}).parameters())
    assert abs(n_helios - 4.26e6) < 0.02e6
    assert abs(n_small - (4.18e6 - 0.26e6)) < 0.03e6


def test_attention_modules_follow_the_ablation_mode():
    def modes(model):
        return [
            (m.level, m.mode) for m in model.modules() if isinstance(m, LocalSphericalAttention)
        ]

    assert modes(_model("helios-s", {})) == [
        (0, "local_expand"),
        (1, "local_expand"),
        (2, "local_expand"),
        (3, "local_expand"),
        (2, "local_expand"),
        (1, "local_expand"),
    ]
    assert {m for _, m in modes(_model("helios-s", {"attention": "full-radius"}))} == {
        "full_radius"
    }
    assert modes(_model("helios-s", {"attention": "none"})) == []


@pytest.mark.parametrize("name", ["helios", "helios-s"])
def test_descriptor_invariant_to_point_order_and_batch_composition(scans, name):
    model = _model(name, {}).eval()
    rng = np.random.default_rng(2)
    shuffled = [s[torch.from_numpy(rng.permutation(len(s)))] for s in scans]
    with torch.no_grad():
        batch = model(scans)
        alone = torch.cat([model([s]) for s in scans])
        reordered = model(shuffled[::-1]).flip(0)
    torch.testing.assert_close(batch, alone, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(reordered, batch, rtol=1e-5, atol=1e-5)


def test_tiny_scan_with_fewer_voxels_than_clusters_is_finite(scans):
    model = _model("helios", {}).eval()
    tiny = torch.tensor([[0.05, 0.0, 0.0], [0.0, 0.1, -0.01], [-0.2, 0.3, 0.02]])
    with torch.no_grad():
        out = model([tiny, scans[1]])
    assert bool(torch.isfinite(out).all())


@pytest.mark.parametrize(
    ("relative", "fmt"),
    [
        ("helipr_avia/000000.bin", "avia"),
        pytest.param("helipr_aeva/000000.bin", "aeva", marks=pytest.mark.slow),
        pytest.param("kitti/hdl64_000000.bin", "kitti", marks=pytest.mark.slow),
    ],
)
def test_real_scans_give_finite_deterministic_descriptors(real_file, relative, fmt):
    from helios_lpr import describe
    from helios_lpr.io import load_scan

    scan = load_scan(real_file(relative), fmt)
    model = _model("helios-s", {})
    first = describe(model, [scan], rng=np.random.default_rng(0))
    again = describe(model, [scan], rng=np.random.default_rng(0))
    assert first.shape == (1, 256) and first.dtype == np.float32
    assert np.isfinite(first).all()
    np.testing.assert_array_equal(first, again)
