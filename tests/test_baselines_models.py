"""timm-style checks for every learned baseline (shapes, gradients, invariances)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from _handcrafted_scenes import scene
from helios_lpr.model import build_model, list_models

BASELINES = ["minkloc3dv2", "pointnetvlad", "logg3d", "casspr", "crossloc3d"]
AVAILABLE = [name for name in BASELINES if name in list_models()]
# Narrow versions of the same architectures keep the default suite fast on 2 shared cores; the
# full-size models run in the slow test at the end.
SMALL: dict[str, dict] = {
    "minkloc3dv2": {"planes": (16, 32, 16, 8), "feature_size": 32},
    "pointnetvlad": {"feature_dim": 64, "clusters": 8, "output_dim": 32},
    "logg3d": {"cr": 0.25, "feature_dim": 8},
    "casspr": {"planes": (16, 32, 32), "feature_size": 32},
    "crossloc3d": {"channels": 16, "feature_dim": 32, "clusters": 8, "output_dim": 32},
}


def _scans(n_scans: int, n_points: int = 1024, seed: int = 0) -> list[torch.Tensor]:
    """Toy scans in benchmark units (metres / 100) with an intensity column."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_scans):
        xyz = scene(seed * 100 + i, n_points=n_points) / 100.0
        intensity = rng.random((len(xyz), 1))
        out.append(torch.from_numpy(np.hstack([xyz, intensity]).astype(np.float32)))
    return out


@pytest.fixture(scope="module", params=AVAILABLE)
def model(request):
    torch.manual_seed(0)
    return request.param, build_model(request.param, **SMALL[request.param])


def test_all_baselines_are_registered():
    assert AVAILABLE == BASELINES


def test_output_shape_and_finite(model):
    name, net = model
    net.train()
    out = net(_scans(2, n_points=400))
    assert out.shape == (2, net.descriptor_dim), name
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


def _backward(net, scans: list[torch.Tensor], weights: torch.Tensor) -> list[str]:
    """One backward pass; names of the parameters without a non-zero gradient."""
    net.zero_grad()
    (net(scans) * weights).sum().backward()
    return [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]


def test_every_parameter_gets_a_gradient(model):
    name, net = model
    torch.manual_seed(1)
    net.train()
    scans = _scans(2, n_points=400, seed=1)
    weights = torch.randn(2, net.descriptor_dim)
    missing = _backward(net, scans, weights)
    if missing:
        # Zero-initialised layers (PointNet's T-Net heads) block the gradient of the layers before
        # them only at initialisation: after one SGD step every parameter must receive one.
        torch.optim.SGD(net.parameters(), lr=1e-2).step()
        missing = _backward(net, scans, weights)
    assert not missing, f"{name}: no gradient for {missing}"
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


def test_eval_descriptor_ignores_batch_mates_point_order_and_sizes(model):
    # One scan described inside a batch with a scan of another size, and alone with its points
    # shuffled: batch independence (eval mode), point-order invariance and mixed sizes in one go.
    name, net = model
    net.eval()
    other, scan = _scans(1, n_points=300, seed=2)[0], _scans(1, n_points=500, seed=3)[0]
    perm = torch.randperm(len(scan), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        together = net([other, scan])
        alone = net([scan[perm]])
    assert together.shape == (2, net.descriptor_dim)
    torch.testing.assert_close(together[1:], alone, rtol=1e-4, atol=1e-4, msg=name)
    assert not torch.allclose(together[0], together[1]), f"{name}: different scans, same descriptor"


def test_empty_batch_is_rejected(model):
    _, net = model
    with pytest.raises(ValueError):
        net([])


@pytest.mark.slow
@pytest.mark.parametrize("name", AVAILABLE)
def test_full_size_model_on_a_full_scan(name):
    torch.manual_seed(0)
    net = build_model(name).eval()
    scans = _scans(2, n_points=8192, seed=6)
    with torch.no_grad():
        together = net(scans)
        alone = torch.cat([net([s]) for s in scans])
    assert together.shape == (2, net.descriptor_dim) and torch.isfinite(together).all()
    torch.testing.assert_close(together, alone, rtol=1e-4, atol=1e-4, msg=name)
