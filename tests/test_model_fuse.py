"""fuse_for_inference: BN, lateral and top convs folded into their neighbours give the same
descriptors (to float rounding) with fewer products, and leave the original model alone."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from _model_helpers import lidar_like_scan, real_benchmark_scans, trained_looking_model
from helios_lpr.model import build_model
from helios_lpr.model.backbone import SparseAttention
from helios_lpr.model.fuse import fuse_for_inference, fused_if_helios
from helios_lpr.model.sparse import SparseBatchNorm, SparseConv, SparseConvTranspose


def _scans(seeds=(3, 4), n: int = 2500) -> list[torch.Tensor]:
    return [lidar_like_scan(np.random.default_rng(s), n=n) for s in seeds]


def _assert_same_descriptors(got: torch.Tensor, expected: torch.Tensor) -> None:
    cosine = torch.nn.functional.cosine_similarity(got, expected)
    assert float(cosine.min()) >= 1 - 1e-6
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    ("name", "overrides"),
    [("helios-s", {}), ("helios", {}), ("helios-s", {"authors_compat": True}),
     ("helios-s", {"attention": "none"}), ("helios-s", {"attention_residual": True}),
     ("helios-s", {"norm": "scan"}), ("minkloc3dv2", {})],
)  # fmt: skip
def test_fused_network_gives_the_descriptors_of_the_original(name, overrides):
    model, scans = trained_looking_model(name, **overrides), _scans()
    fused = fuse_for_inference(model)
    with torch.no_grad():
        _assert_same_descriptors(fused(scans), model(scans))


def test_fusion_folds_every_batch_norm_lateral_conv_and_the_top_conv():
    model = trained_looking_model("helios-s")
    fused = fuse_for_inference(model)
    assert not any(isinstance(m, SparseBatchNorm) for m in fused.modules())
    assert isinstance(fused.backbone.top, torch.nn.Identity)
    first_up = fused.backbone.up[0]
    assert isinstance(first_up, SparseConvTranspose) and first_up.in_channels == 32
    for lateral, source_planes in zip(fused.backbone.laterals, (64, 128), strict=True):
        assert len(lateral) == 1 and isinstance(lateral[0], SparseAttention)
        assert lateral[0].attention.qkv.in_features == source_planes
    convs = [m for m in fused.modules() if isinstance(m, SparseConv)]
    norms = sum(isinstance(m, SparseBatchNorm) for m in model.modules())
    assert norms == 16 and sum(m.bias is not None for m in convs) == norms
    assert not any(p.requires_grad for p in fused.parameters())
    assert not fused.training


def test_fusion_leaves_the_original_model_unchanged():
    model = trained_looking_model("helios-s")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    structure = repr(model)
    fuse_for_inference(model)
    after = model.state_dict()
    assert before.keys() == after.keys()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert repr(model) == structure


def test_fused_network_runs_on_the_maps_of_the_original():
    model, scans = trained_looking_model("helios-s"), _scans()
    fused = fuse_for_inference(model)
    with torch.no_grad():
        expected = fused(scans)
        got = fused.describe_maps(model.build_maps(scans))
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_fused_shipped_weights_describe_real_scans_as_before(real_file):
    scans = real_benchmark_scans(real_file)
    model = build_model("helios-s", weights="simhelipr").eval()
    fused = fuse_for_inference(model)
    with torch.no_grad():
        _assert_same_descriptors(fused(scans), model(scans))
        _assert_same_descriptors(fused(scans[:1]), model(scans[:1]))


def test_fused_if_helios_leaves_other_models_alone():
    torch.manual_seed(0)
    other = build_model("pointnetvlad")
    assert fused_if_helios(other) is other
    helios = trained_looking_model("helios-s")
    assert fused_if_helios(helios) is not helios


def test_fusing_a_model_without_a_sparse_pyramid_names_the_problem():
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="MinkFPN backbone, got PointNetVLAD"):
        fuse_for_inference(build_model("pointnetvlad"))


def test_fused_modules_follow_the_original_parameters_dtype_and_device():
    model = trained_looking_model("helios-s").to(torch.float64)  # the device follows the same way
    fused = fuse_for_inference(model)
    assert {p.dtype for p in fused.parameters()} == {torch.float64}
    assert {p.device for p in fused.parameters()} == {next(model.parameters()).device}
