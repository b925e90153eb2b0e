"""bf16 autocast: the sparse convs stay dtype-consistent (forward and backward), HeLiOS trains and
describes under CPU autocast, and the amp setting resolves as documented (model/precision.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from _model_helpers import lidar_like_scan
from helios_lpr.model import build_model, precision
from helios_lpr.model.sparse import apply_kernel_map


def _bf16():
    return torch.autocast("cpu", dtype=torch.bfloat16)


@pytest.fixture(scope="module")
def scans() -> list[torch.Tensor]:
    rng = np.random.default_rng(3)
    return [lidar_like_scan(rng, 900), lidar_like_scan(rng, 600, radius_m=30.0)]


def _cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.cosine_similarity(a.float().flatten(), b.float().flatten(), dim=0)


@pytest.mark.parametrize("algorithm", ["gemm", "grouped", "naive"])
def test_kernel_map_under_autocast_takes_bf16_features_with_fp32_weights(algorithm):
    gen = torch.Generator().manual_seed(0)
    feats32 = torch.randn(50, 8, generator=gen)
    weight = torch.randn(27, 8, 6, generator=gen, requires_grad=True)
    nbr = torch.randint(0, 51, (40, 27), generator=gen)  # 50 = the empty-neighbour row
    reference = apply_kernel_map(feats32, weight, nbr, algorithm)
    feats = feats32.to(torch.bfloat16).requires_grad_(True)
    with _bf16():
        out = apply_kernel_map(feats, weight, nbr, algorithm)  # crashed with torch.mm(out=) before
    assert out.dtype == torch.bfloat16
    assert float(_cosine(out.detach(), reference.detach())) > 0.999
    out.float().square().sum().backward()
    assert feats.grad.dtype == torch.bfloat16 and weight.grad.dtype == torch.float32
    assert bool(torch.isfinite(weight.grad).all()) and bool(torch.isfinite(feats.grad).all())


@pytest.mark.parametrize("name", ["helios-s", "helios"])
def test_network_trains_under_cpu_bf16_autocast_with_finite_gradients(scans, name):
    torch.manual_seed(0)
    model = build_model(name).train()
    weights = torch.randn(2, model.descriptor_dim, generator=torch.Generator().manual_seed(1))
    with _bf16():
        out = model(scans)
    assert bool(torch.isfinite(out).all())
    (out.float() * weights).sum().backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None]
    assert not missing
    assert all(bool(torch.isfinite(p.grad).all()) for p in model.parameters())
    assert all(p.grad.dtype == torch.float32 for p in model.parameters())


@pytest.mark.parametrize("name", ["helios-s", "helios"])
def test_bf16_descriptors_stay_close_to_fp32(scans, name):
    torch.manual_seed(0)
    model = build_model(name).eval()
    with torch.no_grad():
        reference = model(scans)
        with _bf16():
            out = model(scans).float()
    cosines = torch.nn.functional.cosine_similarity(out, reference, dim=1)  # (B,)
    assert float(cosines.min()) > 0.99, cosines


def test_amp_auto_follows_the_cpu_bf16_check(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: False)
    assert not precision.amp_enabled("auto", "cpu")
    monkeypatch.setattr(precision, "cpu_has_native_bf16", lambda: True)
    assert precision.amp_enabled("auto", "cpu")
    assert precision.amp_enabled("on", "cpu") and precision.amp_enabled(True, "cpu")
    assert not precision.amp_enabled("off", "cpu") and not precision.amp_enabled(False, "cpu")
    with pytest.raises(ValueError, match="amp must be one of"):
        precision.amp_enabled("bf16", "cpu")


def test_cpu_bf16_check_reads_the_amx_flag_and_not_avx512_bf16_alone(tmp_path):
    with_amx = tmp_path / "cpuinfo_amx"
    with_amx.write_text("processor\t: 0\nflags\t\t: fpu avx512f avx512_bf16 amx_bf16 amx_tile\n")
    dot_products_only = tmp_path / "cpuinfo_avx512_bf16"  # measured no faster than fp32
    dot_products_only.write_text("processor\t: 0\nflags\t\t: fpu avx512f avx512_bf16\n")
    without = tmp_path / "cpuinfo_plain"
    without.write_text("processor\t: 0\nflags\t\t: fpu avx512f avx512bw\n")
    assert precision._cpuinfo_flags(with_amx) & set(precision._BF16_CPU_FLAGS)
    assert "avx512_bf16" in precision._cpuinfo_flags(dot_products_only)
    assert not precision._cpuinfo_flags(dot_products_only) & set(precision._BF16_CPU_FLAGS)
    assert not precision._cpuinfo_flags(without) & set(precision._BF16_CPU_FLAGS)
    assert precision._cpuinfo_flags(tmp_path / "missing") == set()


def test_describe_with_amp_on_matches_fp32_descriptors(scans):
    from helios_lpr import describe

    torch.manual_seed(0)
    model = build_model("helios-s")
    clouds_m = [s.numpy() * 100.0 for s in scans]
    off = describe(model, clouds_m, preprocess=False, amp="off")
    on = describe(model, clouds_m, preprocess=False, amp="on")
    assert on.dtype == np.float32 and on.shape == off.shape
    cosines = (on * off).sum(axis=1) / np.linalg.norm(on, axis=1) / np.linalg.norm(off, axis=1)
    assert float(cosines.min()) > 0.99


def test_train_amp_setting_reads_old_booleans_and_quoted_on():
    from helios_lpr.config import HeliosConfig, apply_overrides

    assert HeliosConfig().train.amp == "auto"
    assert HeliosConfig.model_validate({"train": {"amp": True}}).train.amp == "auto"  # old files
    assert apply_overrides(HeliosConfig(), ["train.amp=off"]).train.amp == "off"
    assert apply_overrides(HeliosConfig(), ['train.amp="on"']).train.amp == "on"
    with pytest.raises(ValueError):
        HeliosConfig.model_validate({"train": {"amp": "bf16"}})
