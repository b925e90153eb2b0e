"""Optional spconv (traveller59/spconv 2.x) path for SparseConv on CUDA; same results as the torch
path.

Used when ``SparseConv.algorithm == "spconv"`` (``set_conv_algorithm(model, "spconv")``). spconv is
imported lazily and only here; CPU installs never need it (``pip install helios-lpr[gpu]`` adds it).

Conventions mapped onto spconv's: indices are int32 [batch, x, y, z] shifted to be non-negative by a
multiple of 2 x stride (so k2 s2 parents stay aligned at floor(c / 2s) x 2s) and divided by the
stride; spconv 2.x keeps weights as (C_out, k, k, k, C_in) and correlates like dense ``conv3d``, so
our (K, C_in, C_out) weight with x-major offsets is a reshape + permute. Output rows of strided
convs come back in spconv's order and are matched to our sorted parent coordinates by key.
"""

from __future__ import annotations

import importlib.util

import torch

from helios_lpr.model.sparse import SparseTensor, _lookup, coords_to_keys, down_map


def available() -> bool:
    """True when CUDA and the spconv package are both present (nothing is imported)."""
    return torch.cuda.is_available() and importlib.util.find_spec("spconv") is not None


def _spconv():
    if not available():
        raise RuntimeError("the spconv backend needs a CUDA device and `pip install spconv-cu120`")
    import spconv.pytorch as spconv

    return spconv


def _spconv_weight(weight: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """(k^3, C_in, C_out), offsets x-major -> spconv's (C_out, k, k, k, C_in)."""
    k, c_in, c_out = kernel_size, weight.shape[1], weight.shape[2]
    return weight.reshape(k, k, k, c_in, c_out).permute(4, 0, 1, 2, 3).contiguous()


def _indices(x: SparseTensor) -> tuple[torch.Tensor, list[int], torch.Tensor]:
    """spconv int32 indices, spatial shape and the xyz shift (a multiple of 2 x stride)."""
    xyz = x.coords[:, 1:]
    period = 2 * x.stride
    shift = torch.div(xyz.min(dim=0).values, period, rounding_mode="floor") * period  # (3,)
    grid = (xyz - shift) // x.stride  # (N, 3) non-negative
    shape = [int(v) + 2 for v in grid.max(dim=0).values]  # room for the k2 s2 parents
    indices = torch.cat([x.coords[:, :1], grid], dim=1).to(torch.int32).contiguous()
    return indices, shape, shift


def conv_forward(conv, x: SparseTensor) -> SparseTensor:
    """SparseConv.forward through spconv (submanifold k odd, or k2 s2), gradients included."""
    spconv = _spconv()
    if x.feats.device.type != "cuda":
        raise RuntimeError(f"the spconv backend runs on CUDA tensors, got {x.feats.device}")
    if conv.kernel_size == 1:
        return x.replace_feats(x.feats @ conv.weight[0])
    indices, shape, shift = _indices(x)
    tensor = spconv.SparseConvTensor(x.feats.contiguous(), indices, shape, x.batch_size)
    weight = _spconv_weight(conv.weight, conv.kernel_size)
    if conv.stride == 1:
        layer = spconv.SubMConv3d(
            conv.in_channels, conv.out_channels, conv.kernel_size, bias=False, indice_key=None
        ).to(x.feats.device)
        result = _functional(layer, tensor, weight)
        return x.replace_feats(result.features)
    layer = spconv.SparseConv3d(conv.in_channels, conv.out_channels, 2, stride=2, bias=False).to(
        x.feats.device
    )
    result = _functional(layer, tensor, weight)
    parents = down_map(x).parent_coords  # our sorted parents
    out_xyz = result.indices[:, 1:].to(torch.int64) * (2 * x.stride) + shift  # (Np, 3)
    out_coords = torch.cat([result.indices[:, :1].to(torch.int64), out_xyz], dim=1)
    target = SparseTensor(out_coords, result.features, 2 * x.stride, x.batch_size)
    rows = _lookup(target, coords_to_keys(parents))  # spconv row of each of our parents
    return SparseTensor(parents, result.features[rows], 2 * x.stride, x.batch_size)


def _functional(layer, tensor, weight: torch.Tensor):
    """Run a spconv layer with our weight (in the autograd graph) instead of its own."""
    own = layer.weight
    del layer.weight
    layer.weight = weight  # a plain tensor attribute: gradients flow back to SparseConv.weight
    try:
        return layer(tensor)
    finally:
        del layer.weight
        layer.weight = own
