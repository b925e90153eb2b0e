"""The data-dependent half of a HeLiOS forward: voxels, kernel maps, down/up maps, window plans.

``build_maps(model, points)`` quantises the clouds and builds, level by level, every neighbour
table, down map, up map, offset-sorted pair list and attention window plan (with its RPE rows)
that ``model``'s backbone will look up; ``describe_maps(model, maps)`` then runs only the
feature computation. ``model(points)`` gives the same descriptors (it builds the same maps lazily,
inside the forward). Maps depend on the model's configuration (kernel sizes, windows,
``authors_compat``), not on its weights: one Maps serves any weights of the same preset, and the
same clouds described twice (training's multistage passes, ``KernelMapStore``) need them once.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from helios_lpr.model.backbone import MinkFPN, ResidualBlock, SparseAttention
from helios_lpr.model.quantize import quantize
from helios_lpr.model.segment import Segments, segments_of
from helios_lpr.model.sparse import (
    SparseConv,
    SparseConvTranspose,
    SparseTensor,
    cached_up_map,
    down_map,
    submanifold_map,
)


@dataclass
class Maps:
    """Stride-1 voxels of a batch of clouds whose cache holds every map the backbone uses.

    voxels: (N, 4) coords and the (N, 1) constant input feature; ``voxels.cache`` nests the
    coarser levels' caches (``parent_cache``). segments: how the output level's voxels pad per scan
    (SALAD, GeM), so ``describe_maps`` makes no tensor-to-Python conversion.
    """

    voxels: SparseTensor
    segments: Segments | None = None  # the output level's per-scan padding (the aggregator's)

    @property
    def batch_size(self) -> int:
        return self.voxels.batch_size


def _conv(conv: nn.Module, x: SparseTensor) -> SparseTensor:
    """Build ``conv``'s maps on x's voxels -> the voxels it outputs (features left as x's)."""
    if not isinstance(conv, SparseConv) or conv.kernel_size == 1 or conv.algorithm == "spconv":
        return x
    if conv.stride == 1:
        name = f"subm{conv.kernel_size}"
        conv._pairs(x, name, submanifold_map(x, conv.kernel_size))
        return x
    dmap = down_map(x)
    conv._pairs(x, "down", dmap.nbr)
    parent_cache = x.cache.setdefault("parent_cache", {})
    coords = dmap.parent_coords
    no_feats = x.feats.new_empty((coords.shape[0], 0))  # maps need coordinates only
    return SparseTensor(coords, no_feats, 2 * x.stride, x.batch_size, parent_cache)


def _mixer(mixer: nn.Module | None, x: SparseTensor) -> None:
    if isinstance(mixer, SparseAttention) and hasattr(mixer.attention, "plans"):
        mixer.attention.plans(x)


def _sequence(modules: nn.Module, x: SparseTensor) -> SparseTensor:
    """Maps of an nn.Sequential of convs, BN, ReLU, residual blocks and attention wrappers."""
    for module in modules:
        if isinstance(module, ResidualBlock):
            _conv(module.conv1, x)
            _conv(module.conv2, x)
            _mixer(module.mixer, x)
        elif isinstance(module, SparseAttention):
            _mixer(module, x)
        else:
            x = _conv(module, x)
    return x


def build_backbone_maps(backbone: MinkFPN, voxels: SparseTensor) -> SparseTensor:
    """Fill ``voxels.cache`` (and its coarser levels) with every map ``backbone`` uses -> the
    output level's voxels (features empty)."""
    x = _sequence(backbone.stem, voxels)
    levels = []
    for down, block in zip(backbone.down, backbone.blocks, strict=True):
        x = _sequence(block, _sequence(down, x))
        levels.append(x)
    for i, (up, lateral) in enumerate(zip(backbone.up, backbone.laterals, strict=True)):
        finer = levels[len(levels) - 2 - i]
        if isinstance(up, SparseConvTranspose):
            cached_up_map(x, finer, up.algorithm in ("auto", "grouped"))
        _sequence(lateral, finer)
        x = finer
    return x


def build_maps(model: nn.Module, points: list[torch.Tensor]) -> Maps:
    """(B,) clouds in /100 units -> Maps for ``model`` (a HeliosNet): all data-dependent work."""
    device = next(model.parameters()).device
    voxels = quantize(
        points, model.quantization_step, device=device, keep_zero_points=model.keep_zero_points
    )
    out = build_backbone_maps(model.backbone, voxels)
    return Maps(voxels, segments_of(out.coords[:, 0], out.batch_size))


def describe_maps(model: nn.Module, maps: Maps) -> torch.Tensor:
    """(B, descriptor_dim) descriptors of the clouds ``maps`` was built from (the backbone finds
    every map in the cache; only features are computed)."""
    features = model.backbone(maps.voxels)  # (N4, 256) at stride 4
    return model.aggregator(
        features.feats, features.batch_index, features.batch_size, segments=maps.segments
    )
