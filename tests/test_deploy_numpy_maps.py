"""The NumPy map builder (helios_lpr.deploy.numpy_maps) equals build_maps + maps_arrays, array by
array, in our arithmetic and the authors'."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from _model_helpers import lidar_like_scan, real_benchmark_scans
from helios_lpr.deploy.layout import input_names, maps_arrays
from helios_lpr.deploy.numpy_maps import build_arrays
from helios_lpr.model import build_model


def _assert_same_arrays(scan: torch.Tensor, authors_compat: bool) -> None:
    model = build_model("helios-s", authors_compat=authors_compat).eval()
    with torch.no_grad():
        expected = maps_arrays(model.build_maps([scan]))
    got = build_arrays(scan.numpy(), authors_compat)
    assert sorted(got) == sorted(input_names())
    for name in input_names():
        assert got[name].dtype == expected[name].dtype, name
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)


@pytest.mark.parametrize("authors_compat", [False, True])
def test_numpy_maps_equal_the_torch_builder_on_synthetic_scans(authors_compat):
    for seed in (1, 2):
        scan = lidar_like_scan(np.random.default_rng(seed), n=4000)
        scan[:3] = 0.0  # points at the origin: dropped, or kept under authors_compat
        _assert_same_arrays(scan, authors_compat)


@pytest.mark.parametrize("authors_compat", [False, True])
def test_numpy_maps_equal_the_torch_builder_on_the_real_samples(real_file, authors_compat):
    for scan in real_benchmark_scans(real_file):
        _assert_same_arrays(scan, authors_compat)
