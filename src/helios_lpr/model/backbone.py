"""MinkLoc3Dv2's feature pyramid (MinkFPN) with HeLiOS's attention blocks (NETWORK.md 2, 12).

Bottom-up: stem conv k5 -> 64 at stride 1, then per level a k2 s2 conv + BN + ReLU and one residual
block; planes (64, 128, 64, 32) at strides 2, 4, 8, 16. Top-down: 1x1 conv of the last level to 256,
then per top-down level a k2 s2 transposed conv onto the existing finer voxels plus a 1x1 lateral
conv of that level's block output. Output: 256 channels at stride 4.

Block kinds:
- ``"sphereformer"`` (HeLiOS): conv3-BN-ReLU-conv3-BN, then the local spherical attention whose
  output *replaces* the features, + shortcut, ReLU; the laterals go through attention as well (6
  places). ``attention_residual=True`` adds the attention output to its input instead (an option,
  not the paper's network).
- ``"eca"`` (MinkLoc3Dv2): the same block with ECA channel attention in place of the window
  attention, and plain laterals.

``attention`` selects the window attention (the paper's ablation): ``"none"`` (blocks without
attention), ``"full-radius"``, ``"local"`` (no expansion across strides) or ``"local+expansion"``
(HeLiOS).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

from torch import nn

from helios_lpr.model.sparse import (
    SparseBatchNorm,
    SparseConv,
    SparseConvTranspose,
    SparseECA,
    SparseReLU,
    SparseTensor,
)

BLOCKS = ("sphereformer", "eca")
ATTENTION_MODES = ("none", "full-radius", "local", "local+expansion")
# Our ablation names -> LocalSphericalAttention's ``mode``; its own spellings are accepted as
# aliases.
_MODULE_MODES = {"full-radius": "full_radius", "local": "local", "local+expansion": "local_expand"}
_ALIASES = {"full_radius": "full-radius", "local_expand": "local+expansion"}


def canonical_attention_mode(mode: str) -> str:
    """One of ATTENTION_MODES (also the attention module's "full_radius", "local_expand")."""
    mode = _ALIASES.get(mode, mode)
    if mode not in ATTENTION_MODES:
        raise ValueError(f"unknown attention mode {mode!r}; choose one of {ATTENTION_MODES}")
    return mode


# (channels, level) -> module mapping a SparseTensor to (N, C) features. Level = log2(stride) - 1.
AttentionFactory = Callable[[int, int], nn.Module]


def window_attention_factory(mode: str, **kwargs: Any) -> AttentionFactory | None:
    """Factory for HeLiOS's local spherical attention in one ablation mode (None for "none")."""
    mode = canonical_attention_mode(mode)
    if mode == "none":
        return None

    def make(channels: int, level: int) -> nn.Module:
        from helios_lpr.model.attention import LocalSphericalAttention

        return LocalSphericalAttention(channels, level, mode=_MODULE_MODES[mode], **kwargs)

    return make


def level_of_stride(stride: int) -> int:
    """Attention level index of a tensor stride: 2 -> 0, 4 -> 1, 8 -> 2, 16 -> 3."""
    return int(round(math.log2(stride))) - 1


class SparseAttention(nn.Module):
    """Wraps an (N, C)-returning attention module so it maps SparseTensor -> SparseTensor.

    residual=False: the attention output replaces the features (the authors' code);
    residual=True: it is added to them, x + attention(x) (a transformer-style option).
    """

    def __init__(self, attention: nn.Module, residual: bool = False) -> None:
        super().__init__()
        self.attention = attention
        self.residual = residual

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.attention(x)
        return x.replace_feats(x.feats + out if self.residual else out)


class ResidualBlock(nn.Module):
    """conv3-BN-ReLU-conv3-BN, optional mixer (ECA or attention), + shortcut, ReLU."""

    def __init__(self, in_channels: int, planes: int, mixer: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = SparseConv(in_channels, planes, 3)
        self.norm1 = SparseBatchNorm(planes)
        self.conv2 = SparseConv(planes, planes, 3)
        self.norm2 = SparseBatchNorm(planes)
        self.mixer = mixer
        self.shortcut: nn.Module | None = None
        if in_channels != planes:  # 1x1 conv + BN, as ME's BasicBlock downsample
            self.shortcut = nn.Sequential(
                SparseConv(in_channels, planes, 1), SparseBatchNorm(planes)
            )
        self.relu = SparseReLU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        if self.mixer is not None:
            out = self.mixer(out)
        residual = x if self.shortcut is None else self.shortcut(x)
        return self.relu(out.replace_feats(out.feats + residual.feats))


class MinkFPN(nn.Module):
    """Sparse feature pyramid: stride-1 voxels, ``in_channels`` -> ``out_channels`` at stride 4."""

    def __init__(
        self,
        in_channels: int = 1,
        out_channels: int = 256,
        planes: Sequence[int] = (64, 128, 64, 32),
        layers: Sequence[int] = (1, 1, 1, 1),
        num_top_down: int = 2,
        conv0_kernel_size: int = 5,
        block: str = "sphereformer",
        attention: str = "local+expansion",
        attention_factory: AttentionFactory | None = None,
        attention_kwargs: dict[str, Any] | None = None,
        attention_residual: bool = False,
    ) -> None:
        super().__init__()
        if block not in BLOCKS:
            raise ValueError(f"unknown block {block!r}; choose one of {BLOCKS}")
        if len(planes) != len(layers) or not 0 < num_top_down < len(planes):
            raise ValueError(
                f"planes {tuple(planes)} and layers {tuple(layers)} need equal lengths and "
                f"0 < num_top_down ({num_top_down}) < {len(planes)}"
            )
        attention = canonical_attention_mode(attention)
        if block == "eca" and attention != "none":
            raise ValueError(
                "block 'eca' (MinkLoc3Dv2) has no window attention: use attention='none'"
            )
        if attention_factory is None and block == "sphereformer":
            attention_factory = window_attention_factory(attention, **(attention_kwargs or {}))
        self.block, self.attention_mode = block, attention
        self.attention_residual = attention_residual
        self.planes, self.num_top_down = tuple(planes), num_top_down
        self.out_channels = out_channels

        width = planes[0]
        self.stem = nn.Sequential(
            SparseConv(in_channels, width, conv0_kernel_size), SparseBatchNorm(width), SparseReLU()
        )
        self.down = nn.ModuleList()
        self.blocks = nn.ModuleList()
        for level, (plane, count) in enumerate(zip(planes, layers, strict=True)):
            self.down.append(
                nn.Sequential(SparseConv(width, width, 2, 2), SparseBatchNorm(width), SparseReLU())
            )
            stage = []
            for _ in range(count):
                stage.append(
                    ResidualBlock(
                        width,
                        plane,
                        self._mixer(block, plane, level, attention_factory, attention_residual),
                    )
                )
                width = plane
            self.blocks.append(nn.Sequential(*stage))

        self.top = SparseConv(planes[-1], out_channels, 1)
        self.up = nn.ModuleList()
        self.laterals = nn.ModuleList()
        for i in range(num_top_down):
            source = len(planes) - 2 - i  # the bottom-up level the i-th top-down level lands on
            self.up.append(SparseConvTranspose(out_channels, out_channels))
            lateral: list[nn.Module] = [SparseConv(planes[source], out_channels, 1)]
            if attention_factory is not None:
                attention_module = attention_factory(out_channels, source)
                lateral.append(SparseAttention(attention_module, attention_residual))
            self.laterals.append(nn.Sequential(*lateral))

    @staticmethod
    def _mixer(
        block: str, channels: int, level: int, factory: AttentionFactory | None, residual: bool
    ) -> nn.Module | None:
        if block == "eca":
            return SparseECA(channels)
        return None if factory is None else SparseAttention(factory(channels, level), residual)

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.stride != 1:
            raise ValueError(f"MinkFPN expects stride-1 voxels, got stride {x.stride}")
        x = self.stem(x)
        levels: list[SparseTensor] = []
        for down, block in zip(self.down, self.blocks, strict=True):
            x = block(down(x))
            levels.append(x)
        x = self.top(x)
        for i, (up, lateral) in enumerate(zip(self.up, self.laterals, strict=True)):
            finer = levels[len(levels) - 2 - i]
            x = up(x, finer)
            side = lateral(finer)
            x = x.replace_feats(x.feats + side.feats)
        return x
