"""Our sparse convolutions and the converted backbone against MinkowskiEngine itself.

Optional: skipped unless MinkowskiEngine imports (built by scripts/build_minkowski_cpu.sh into its
own venv). Run: PYTHONPATH=src /tmp/me-venv/bin/python -m pytest tests/test_convert_minkowski.py -q
MinkowskiEngine kernels stay in their own offset order (x fastest); ours get them through
helios_lpr.model.convert, so every comparison also checks the kernel permutation.
"""

from __future__ import annotations

import collections
import collections.abc

import numpy as np
import pytest
import torch


def _import_minkowski():
    # MinkowskiEngine 0.5.4 still imports collections.Sequence etc. (removed in Python 3.10)
    for name in ("Sequence", "Iterable", "Mapping"):
        if not hasattr(collections, name):
            setattr(collections, name, getattr(collections.abc, name))
    return pytest.importorskip("MinkowskiEngine")


ME = _import_minkowski()

from _model_helpers import real_benchmark_scans  # noqa: E402
from helios_lpr.model.backbone import SparseAttention  # noqa: E402
from helios_lpr.model.convert import (  # noqa: E402
    authors_name,
    build_target,
    convert_state_dict,
    me_to_ours_kernel,
)
from helios_lpr.model.sparse import (  # noqa: E402
    SparseBatchNorm,
    SparseConv,
    SparseConvTranspose,
    SparseTensor,
    coords_to_keys,
)

TOLERANCE = 1e-5  # single layers
BACKBONE_TOLERANCE = 1e-4


def random_voxels(rng: np.random.Generator, n: int = 600, batch: int = 2, spread: int = 12):
    """(N, 4) int64 unique [batch, x, y, z] voxels, negative coordinates included."""
    rows = []
    for b in range(batch):
        xyz = np.unique(rng.integers(-spread, spread, size=(n, 3)), axis=0)
        rows.append(np.concatenate([np.full((len(xyz), 1), b), xyz], axis=1))
    return torch.from_numpy(np.concatenate(rows)).to(torch.int64)


def me_tensor(coords: torch.Tensor, feats: torch.Tensor):
    return ME.SparseTensor(feats, coordinates=coords.to(torch.int32))


def aligned(me_out, coords: torch.Tensor) -> torch.Tensor:
    """ME output features in the row order of ``coords`` (every coordinate must be present)."""
    me_keys = coords_to_keys(me_out.C.to(torch.int64))
    order = torch.argsort(me_keys)
    ours_keys = coords_to_keys(coords)
    pos = torch.searchsorted(me_keys[order], ours_keys)
    assert torch.equal(me_keys[order][pos], ours_keys), "coordinate sets differ"
    return me_out.F[order][pos]


def assert_close(ours: torch.Tensor, theirs: torch.Tensor, tolerance: float) -> float:
    err = float((ours - theirs).abs().max())
    scale = float(theirs.abs().max())
    assert err <= tolerance * max(1.0, scale), f"max |diff| {err:.3g} at scale {scale:.3g}"
    return err


@pytest.mark.parametrize("kernel_size", [3, 5])
def test_submanifold_conv_equals_minkowski(rng, kernel_size):
    coords = random_voxels(rng)
    feats = torch.from_numpy(rng.standard_normal((coords.shape[0], 4)).astype(np.float32))
    me_conv = ME.MinkowskiConvolution(4, 6, kernel_size=kernel_size, dimension=3)
    ours = SparseConv(4, 6, kernel_size)
    with torch.no_grad():
        ours.weight.copy_(me_to_ours_kernel(me_conv.kernel, kernel_size))
        expected = aligned(me_conv(me_tensor(coords, feats)), coords)
        got = ours(SparseTensor(coords, feats, 1, 2)).feats
    assert_close(got, expected, TOLERANCE)


def test_strided_and_transposed_conv_equal_minkowski(rng):
    coords = random_voxels(rng)
    feats = torch.from_numpy(rng.standard_normal((coords.shape[0], 4)).astype(np.float32))
    me_down = ME.MinkowskiConvolution(4, 5, kernel_size=2, stride=2, dimension=3)
    me_up = ME.MinkowskiConvolutionTranspose(5, 3, kernel_size=2, stride=2, dimension=3)
    down, up = SparseConv(4, 5, 2, 2), SparseConvTranspose(5, 3)
    with torch.no_grad():
        down.weight.copy_(me_to_ours_kernel(me_down.kernel, 2))
        up.weight.copy_(me_to_ours_kernel(me_up.kernel, 2))
        me_coarse = me_down(me_tensor(coords, feats))
        me_fine = me_up(me_coarse)
        fine = SparseTensor(coords, feats, 1, 2)
        coarse = down(fine)
        assert_close(coarse.feats, aligned(me_coarse, coarse.coords), TOLERANCE)
        assert_close(up(coarse, fine).feats, aligned(me_fine, coords), TOLERANCE)


def test_batchnorm_equals_minkowski(rng):
    coords = random_voxels(rng)
    feats = torch.from_numpy(rng.standard_normal((coords.shape[0], 8)).astype(np.float32))
    me_bn, ours = ME.MinkowskiBatchNorm(8), SparseBatchNorm(8)
    with torch.no_grad():
        for name in ("weight", "bias", "running_mean", "running_var"):
            value = torch.from_numpy(rng.uniform(0.5, 1.5, 8).astype(np.float32))
            getattr(me_bn.bn, name).copy_(value)
            getattr(ours, name).copy_(value)
    for train in (True, False):  # batch statistics, then running statistics
        me_bn.train(train)
        ours.train(train)
        with torch.no_grad():
            expected = aligned(me_bn(me_tensor(coords, feats)), coords)
            got = ours(SparseTensor(coords, feats, 1, 2)).feats
        assert_close(got, expected, TOLERANCE)


# ------------------------------------------------------------------------------------------------
# The whole backbone: the authors' MinkowskiEngine tensors (their layout, their kernel order) run
# through MinkowskiEngine convolutions/BN/ReLU in MinkFPN's wiring, with our attention modules in
# the six attention places (the authors' sptr op is CUDA-only), against our converted backbone.


class MinkowskiBackbone:
    """MinkFPN on MinkowskiEngine, weights taken from the authors' state dict by name."""

    def __init__(self, ours_backbone, state: dict[str, torch.Tensor]) -> None:
        self.ours, self.state = ours_backbone, state

    def _kernel(self, name: str) -> torch.Tensor:
        return self.state[authors_name(f"backbone.{name}.weight")]

    def conv(self, module, name: str, x):
        if isinstance(module, SparseConvTranspose):
            me = ME.MinkowskiConvolutionTranspose(
                module.in_channels, module.out_channels, kernel_size=2, stride=2, dimension=3
            )
        else:
            me = ME.MinkowskiConvolution(
                module.in_channels,
                module.out_channels,
                kernel_size=module.kernel_size,
                stride=module.stride,
                dimension=3,
            )
        me.kernel.data.copy_(self._kernel(name).reshape(me.kernel.shape))
        return me(x)

    def bn(self, name: str, x):
        prefix = authors_name(f"backbone.{name}.weight")[: -len("weight")]
        me = ME.MinkowskiBatchNorm(x.F.shape[1])
        for p in ("weight", "bias", "running_mean", "running_var"):
            getattr(me.bn, p).data.copy_(self.state[prefix + p])
        return me.eval()(x)

    @staticmethod
    def relu(x):
        return ME.MinkowskiReLU()(x)

    @staticmethod
    def attention(module: SparseAttention, x, batch_size: int):
        ours = SparseTensor(x.C.to(torch.int64), x.F, x.tensor_stride[0], batch_size)
        feats = module(ours).feats
        return ME.SparseTensor(
            feats, coordinate_map_key=x.coordinate_map_key, coordinate_manager=x.coordinate_manager
        )

    def forward(self, x, batch_size: int):
        bb = self.ours
        x = self.relu(self.bn("stem.1", self.conv(bb.stem[0], "stem.0", x)))
        levels = []
        for i, (down, stage) in enumerate(zip(bb.down, bb.blocks, strict=True)):
            x = self.relu(self.bn(f"down.{i}.1", self.conv(down[0], f"down.{i}.0", x)))
            for j, block in enumerate(stage):
                p = f"blocks.{i}.{j}"
                out = self.relu(self.bn(f"{p}.norm1", self.conv(block.conv1, f"{p}.conv1", x)))
                out = self.bn(f"{p}.norm2", self.conv(block.conv2, f"{p}.conv2", out))
                out = self.attention(block.mixer, out, batch_size)
                residual = x
                if block.shortcut is not None:
                    residual = self.bn(
                        f"{p}.shortcut.1", self.conv(block.shortcut[0], f"{p}.shortcut.0", x)
                    )
                x = self.relu(out + residual)
            levels.append(x)
        x = self.conv(bb.top, "top", x)
        for i, (up, lateral) in enumerate(zip(bb.up, bb.laterals, strict=True)):
            finer = levels[len(levels) - 2 - i]
            x = self.conv(up, f"up.{i}", x)
            side = self.conv(lateral[0], f"laterals.{i}.0", finer)
            x = x + self.attention(lateral[1], side, batch_size)
        return x


@pytest.mark.parametrize("authors_compat", [True, False])
def test_converted_backbone_equals_minkowski_on_real_scans(real_file, authors_compat):
    import test_model_convert as layout
    from helios_lpr.model.quantize import quantize

    state = layout.authors_state("helios-s", seed=5)
    model, _ = build_target("helios-s", authors_compat=authors_compat)
    convert_state_dict(state, model)
    model.eval()
    scans = real_benchmark_scans(real_file)
    voxels = quantize(scans, keep_zero_points=authors_compat)
    with torch.no_grad():
        ours = model.backbone(voxels)
        me_in = me_tensor(voxels.coords, voxels.feats)
        theirs = MinkowskiBackbone(model.backbone, state).forward(me_in, len(scans))
    err = assert_close(ours.feats, aligned(theirs, ours.coords), BACKBONE_TOLERANCE)
    print(f"backbone: {ours.coords.shape[0]} stride-4 voxels, max |diff| {err:.3g}")
