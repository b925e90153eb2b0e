"""The optional spconv backend gives the torch path's results (CUDA + spconv only)."""

from __future__ import annotations

import pytest
import torch

from helios_lpr.model.sparse import (
    SparseConv,
    SparseTensor,
    coords_to_keys,
    keys_to_coords,
    set_conv_algorithm,
)
from helios_lpr.model.spconv_backend import available

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not available(), reason="needs a CUDA device and the spconv package"),
]


def _sparse(n: int, channels: int, stride: int, device: str) -> SparseTensor:
    gen = torch.Generator().manual_seed(n + stride)
    xyz = torch.randint(-20, 20, (n, 3), generator=gen) * stride
    batch = torch.randint(0, 2, (n, 1), generator=gen)
    keys = torch.unique(coords_to_keys(torch.cat([batch, xyz], 1)))
    coords = keys_to_coords(keys)
    feats = torch.randn(coords.shape[0], channels, generator=gen)
    return SparseTensor(coords.to(device), feats.to(device), stride, 2)


@pytest.mark.parametrize(
    ("kernel", "stride", "tensor_stride"), [(3, 1, 1), (5, 1, 1), (3, 1, 4), (2, 2, 1), (2, 2, 2)]
)
def test_spconv_matches_torch_forward_and_backward(kernel, stride, tensor_stride):
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    x = _sparse(3000, 16, tensor_stride, "cuda")
    conv = SparseConv(16, 24, kernel, stride).cuda()
    results = []
    for algorithm in ("auto", "spconv"):
        set_conv_algorithm(conv, algorithm)
        conv.zero_grad()
        feats = x.feats.clone().requires_grad_(True)
        out = conv(SparseTensor(x.coords, feats, x.stride, x.batch_size))
        out.feats.square().sum().backward()
        results.append((out.coords, out.feats.detach(), feats.grad, conv.weight.grad.clone()))
    (c0, f0, g0, w0), (c1, f1, g1, w1) = results
    assert torch.equal(c0, c1)
    torch.testing.assert_close(f1, f0, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(g1, g0, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(w1, w0, rtol=1e-3, atol=1e-3)
