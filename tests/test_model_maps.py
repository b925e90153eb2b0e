"""build_maps / describe_maps: the data-dependent work apart from the feature computation, and
the default network's descriptors unchanged against those of the code before this split."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from _model_helpers import lidar_like_scan
from helios_lpr.model import build_model, sparse, windows

GOLDEN = Path(__file__).parent / "data" / "default_descriptors_da79599.npz"


def _scans(seeds=(1, 2), n: int = 3000) -> list[torch.Tensor]:
    return [lidar_like_scan(np.random.default_rng(s), n=n) for s in seeds]


def _model(name: str, seed: int = 11, **overrides):
    torch.manual_seed(seed)
    return build_model(name, **overrides).eval()


def _cache_layout(cache: dict, prefix: str = "") -> set[str]:
    """Every key of a level cache and of its coarser levels' caches."""
    keys = set()
    for key, value in cache.items():
        keys.add(prefix + key)
        if isinstance(value, dict):
            keys |= _cache_layout(value, f"{prefix}{key}/")
    return keys


@pytest.mark.parametrize(
    ("name", "overrides"),
    [("helios-s", {}), ("helios", {}), ("helios-s", {"authors_compat": True}),
     ("helios-s", {"attention": "none"}), ("helios-s", {"attention": "full-radius"})],
)
def test_descriptors_from_maps_equal_the_forward(name, overrides):
    model, scans = _model(name, **overrides), _scans()
    with torch.no_grad():
        expected = model(scans)
        got = model.describe_maps(model.build_maps(scans))
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_describe_maps_builds_no_map(monkeypatch):
    model, scans = _model("helios"), _scans()
    maps = model.build_maps(scans)
    before = _cache_layout(maps.voxels.cache)

    def refuse(*args, **kwargs):
        raise AssertionError("a map was built inside describe_maps")

    for module, name in ((sparse, "_dense_grid_neighbours"), (sparse, "up_map"),
                         (sparse, "_pairs"), (sparse, "coords_to_keys"),
                         (windows, "group_windows"), (windows, "_pair_tokens")):
        monkeypatch.setattr(module, name, refuse)
    with torch.no_grad():
        model.describe_maps(maps)
    assert _cache_layout(maps.voxels.cache) == before


def test_one_maps_serves_other_weights_of_the_same_preset():
    first, second, scans = _model("helios-s", seed=1), _model("helios-s", seed=2), _scans()
    maps = first.build_maps(scans)
    with torch.no_grad():
        torch.testing.assert_close(second.describe_maps(maps), second(scans), rtol=0, atol=0)
        torch.testing.assert_close(first.describe_maps(maps), first(scans), rtol=0, atol=0)


@pytest.mark.parametrize("name", ["helios-s", "helios"])
def test_default_descriptors_are_unchanged_from_before_the_maps_split(name):
    # tests/data/default_descriptors_da79599.npz: the same models and scans run by the code of
    # commit da79599 (torch seed 11, lidar_like_scan seeds 1 and 2, 3000 points)
    expected = torch.from_numpy(np.load(GOLDEN)[name.replace("-", "_")])
    model = _model(name)
    with torch.no_grad():
        for got in (model(_scans()), model.describe_maps(model.build_maps(_scans()))):
            cosine = torch.nn.functional.cosine_similarity(got, expected)
            assert float(cosine.min()) >= 1 - 1e-6, cosine


@pytest.mark.parametrize(
    ("name", "overrides"), [("helios", {}), ("helios-s", {"authors_compat": True})]
)
def test_describe_maps_makes_no_tensor_to_python_conversion(monkeypatch, name, overrides):
    model, scans = _model(name, **overrides), _scans()
    maps = model.build_maps(scans)

    def refuse(*args, **kwargs):
        raise AssertionError("a tensor was converted to a Python value inside describe_maps")

    for method in ("item", "tolist", "__int__", "__bool__", "__float__", "__index__"):
        monkeypatch.setattr(torch.Tensor, method, refuse)
    monkeypatch.setattr(torch, "equal", refuse)
    with torch.no_grad():
        got = model.describe_maps(maps)
    monkeypatch.undo()
    with torch.no_grad():
        torch.testing.assert_close(got, model(scans), rtol=0, atol=0)
