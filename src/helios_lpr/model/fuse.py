"""An inference copy of a HeLiOS network with its linear neighbours multiplied together.

``fuse_for_inference(model)`` returns a copy in eval mode that computes the same function with
fewer products (descriptors equal to about 1e-7, not bitwise: the products are associated
differently). Three folds, each exact in real arithmetic:

1. **BatchNorm into the conv before it.** In eval a BN is a per-channel affine map, so
   conv -> BN is a conv with weights W s and bias beta - mu s, s = gamma / sqrt(var + eps).
2. **A lateral's 1x1 conv into its attention's qkv projection.** The lateral conv (C_l -> 256)
   feeds only the attention's qkv (256 -> 3 x 256; the attention output replaces the features),
   so qkv(x W_l) = x (W_l A^T) + b: a (C_l -> 768) projection. HeLiOS's laterals start from 64
   channels: 4x fewer products there.
3. **The top 1x1 conv into the first transposed conv.** ``top`` (32 -> 256 at stride 16) feeds
   only ``up[0]`` (256 -> 256 per offset), so the two are one transposed conv with weights
   W_top W_up[k] (32 -> 256).

Folds that do not apply are left out: scan norm (its statistics are each scan's own), a lateral
without attention or with the residual attention option (the conv's output is needed itself).
The RPE tables are stored axis-major (same values), so the flat form every forward takes is a
view. The copy is for inference only: its parameters do not require gradients, and training it would
train another parametrisation (no BN). Maps are those of the original (``build_maps`` looks at
the convs' kernels and the windows, which the folds keep).
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from helios_lpr.model.attention import RelativePositionTables
from helios_lpr.model.backbone import MinkFPN, ResidualBlock, SparseAttention
from helios_lpr.model.sparse import SparseBatchNorm, SparseConv, SparseConvTranspose


def fuse_for_inference(model: nn.Module) -> nn.Module:
    """An eval-mode copy of a HeliosNet (``model.backbone`` a MinkFPN) with BN, lateral and top
    convs folded into their neighbours; ``model`` itself is not changed."""
    backbone = getattr(model, "backbone", None)
    if not isinstance(backbone, MinkFPN):
        raise ValueError(
            f"fuse_for_inference: expected a HeLiOS network with a MinkFPN backbone, got "
            f"{type(model).__name__}"
        )
    fused = copy.deepcopy(model).eval()
    with torch.no_grad():
        _fold_batch_norms(fused.backbone)
        _fold_laterals(fused.backbone)
        _fold_top(fused.backbone)
        _store_rpe_tables_axis_major(fused)
    for parameter in fused.parameters():
        parameter.requires_grad_(False)
    return fused


def _folded(conv: SparseConv, norm: nn.Module) -> bool:
    """Fold an eval BatchNorm into ``conv`` (in place) -> whether it was one to fold."""
    if (
        type(norm) is not SparseBatchNorm
        or not (norm.affine and norm.track_running_stats)
        or conv.bias is not None
    ):
        return False
    scale = norm.weight.double() / torch.sqrt(norm.running_var.double() + norm.eps)  # (C_out,)
    shift = norm.bias.double() - norm.running_mean.double() * scale
    conv.weight.copy_((conv.weight.double() * scale).to(conv.weight.dtype))  # (K, C_in, C_out)
    conv.bias = nn.Parameter(shift.to(conv.weight.dtype))
    return True


def _fold_sequence(modules: nn.Sequential) -> None:
    """conv, BN pairs of an nn.Sequential: the BN becomes an Identity."""
    for i in range(len(modules) - 1):
        conv, norm = modules[i], modules[i + 1]
        if isinstance(conv, SparseConv) and _folded(conv, norm):
            modules[i + 1] = nn.Identity()


def _fold_batch_norms(backbone: MinkFPN) -> None:
    _fold_sequence(backbone.stem)
    for down in backbone.down:
        _fold_sequence(down)
    for stage in backbone.blocks:
        for block in stage:
            if not isinstance(block, ResidualBlock):
                continue
            if _folded(block.conv1, block.norm1):
                block.norm1 = nn.Identity()
            if _folded(block.conv2, block.norm2):
                block.norm2 = nn.Identity()
            if block.shortcut is not None:
                _fold_sequence(block.shortcut)


def _fold_laterals(backbone: MinkFPN) -> None:
    for i, lateral in enumerate(backbone.laterals):
        if len(lateral) != 2:
            continue
        conv, wrapper = lateral[0], lateral[1]
        attention = getattr(wrapper, "attention", None)
        if (
            not isinstance(conv, SparseConv)
            or conv.kernel_size != 1
            or conv.bias is not None
            or not isinstance(wrapper, SparseAttention)
            or wrapper.residual
            or not isinstance(getattr(attention, "qkv", None), nn.Linear)
        ):
            continue
        w_lateral = conv.weight[0].double()  # (C_l, C)
        qkv = attention.qkv  # weight (3C, C)
        projection = nn.Linear(w_lateral.shape[0], qkv.out_features).to(qkv.weight)  # its device
        projection.weight.copy_((qkv.weight.double() @ w_lateral.t()).to(qkv.weight.dtype))
        projection.bias.copy_(qkv.bias)
        attention.qkv = projection
        backbone.laterals[i] = nn.Sequential(wrapper)


def _store_rpe_tables_axis_major(model: nn.Module) -> None:
    """Each (L, 3, h, d) RPE table with (3, L, h, d) storage, the same values: its flat (3 L, h, d)
    form (``RelativePositionTables.flat``, taken on every forward) is then a view, not a copy."""
    for tables in model.modules():
        if not isinstance(tables, RelativePositionTables):
            continue
        for name in ("query", "key", "value"):
            table = getattr(tables, name)
            if table is not None:
                axis_major = table.detach().transpose(0, 1).contiguous().transpose(0, 1)
                setattr(tables, name, nn.Parameter(axis_major, requires_grad=False))


def _fold_top(backbone: MinkFPN) -> None:
    top, up = backbone.top, backbone.up[0]
    if not isinstance(top, SparseConv) or top.kernel_size != 1 or top.bias is not None:
        return
    if type(up) is not SparseConvTranspose:
        return
    w_top = top.weight[0].double()  # (C_top, C)
    merged = SparseConvTranspose(w_top.shape[0], up.out_channels).to(up.weight)  # its device
    merged.algorithm = up.algorithm
    merged.weight.copy_(torch.einsum("ic,kco->kio", w_top, up.weight.double()).to(up.weight.dtype))
    backbone.top = nn.Identity()
    backbone.up[0] = merged


def fused_if_helios(model: nn.Module) -> nn.Module:
    """``fuse_for_inference(model)`` for a HeLiOS network, any other model unchanged (the
    describers of the CLI and the place database run what this gives)."""
    if isinstance(getattr(model, "backbone", None), MinkFPN) and hasattr(model, "build_maps"):
        return fuse_for_inference(model)
    return model
