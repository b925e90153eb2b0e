"""Benchmark preprocessing: crop, toolbox voxel-size search, padding, normalisation, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.geometry import count_voxels, voxel_centroids
from helios_lpr.io.preprocess import (
    crop_livox_fov,
    crop_range,
    downsample_to_size,
    normalize_intensity,
    to_benchmark,
    voxel_size_for,
)


def _cloud(rng: np.random.Generator, n: int, extent_m: float = 60.0) -> np.ndarray:
    xyz = rng.uniform(-extent_m, extent_m, size=(n, 3))
    xyz[:, 2] *= 0.1
    return np.concatenate([xyz, rng.uniform(0, 255, size=(n, 1))], axis=1)  # (N, 4)


def _scan_like(rng: np.random.Generator, n: int, max_range_m: float = 150.0) -> np.ndarray:
    """A LiDAR-like cloud: dense near the sensor, sparse far away, a few metres of height."""
    r = np.exp(rng.uniform(np.log(2.0), np.log(max_range_m), n))
    az, el = rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.3, 0.1, n)
    xyz = np.stack(
        [r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], axis=1
    )
    return np.concatenate([xyz, rng.uniform(0, 255, size=(n, 1))], axis=1)  # (N, 4)


def _reference_search(xyz: np.ndarray, target: int) -> float | None:
    """PROTOCOL.md 1.2 step 5 written plainly (float accumulation, np.unique counts)."""

    def count(v: float) -> int:
        if v < 0.01:
            return len(xyz)
        return len(np.unique(np.floor(xyz / v).astype(np.int64), axis=0))

    v = 1.001
    n = count(v)
    while n < target and v > 0:
        v -= 0.002
        n = count(v)
    while n > target:
        v += 0.002
        n = count(v)
    return None if v < 0.01 else v


def test_crop_keeps_points_up_to_the_range_inclusive():
    points = np.array([[100.0, 0, 0, 1], [0, 99.9, 0, 2], [60, 80, 0.1, 3], [0, 0, -100.5, 4]])
    kept = crop_range(points, 100.0)
    assert kept[:, 3].tolist() == [1, 2]


def test_livox_fov_crop_follows_the_toolbox_limits():
    deg = np.radians

    def at(az, el):
        return [
            np.cos(deg(el)) * np.cos(deg(az)),
            np.cos(deg(el)) * np.sin(deg(az)),
            np.sin(deg(el)),
            0,
        ]

    points = 10 * np.array(
        [
            at(0, 0),
            at(35.1, 0),
            at(-35.3, 0),
            at(0, -24.9),
            at(0, -25.1),
            at(10, 38.5),
            at(10, 38.7),
            at(180, 0),
        ]
    )
    kept = crop_livox_fov(points)
    np.testing.assert_allclose(kept, points[[0, 1, 3, 5]])


def test_normalize_intensity_follows_the_toolbox_formula():
    values = np.array([10.0, 133.0, 256.0, 300.0])
    out = normalize_intensity(values)
    np.testing.assert_allclose(out, [0.0, 123 / 246, 1.0, 1.0])
    assert normalize_intensity(np.array([0.25, 0.5, 1.0]), full_scale=1.0).tolist() == [0, 1 / 3, 1]
    assert normalize_intensity(np.array([300.0, 400.0])).tolist() == [1.0, 1.0]


@pytest.mark.parametrize("n, voxel_m", [(4000, 1.2), (2000, 0.8), (3000, 1.001)])
def test_voxel_search_matches_the_plain_reference(n, voxel_m, rng):
    xyz = _cloud(rng, n, extent_m=15.0)[:, :3]
    target = count_voxels(xyz, voxel_m)  # a target the search reaches in ~100 steps either way
    ours = voxel_size_for(xyz, target)
    ref = _reference_search(xyz, target)
    assert ours is not None and ref is not None
    assert ours == pytest.approx(ref, abs=1e-9)
    assert count_voxels(xyz, ours) <= target  # the upward loop ends at <= target


def test_voxel_search_refines_below_one_metre_for_sparse_clouds(rng):
    xyz = _cloud(rng, 2500, extent_m=6.0)[:, :3]  # 12 m box: far fewer than 2048 voxels at 1 m
    voxel = voxel_size_for(xyz, 2048)
    assert voxel is not None and voxel < 0.5
    assert voxel == pytest.approx(_reference_search(xyz, 2048), abs=1e-9)


def test_voxel_search_ends_unfiltered_when_too_few_points(rng):
    assert voxel_size_for(_cloud(rng, 8191)[:, :3], 8192) is None


def test_voxel_centroids_average_each_column_per_floor_voxel():
    points = np.array(
        [[0.1, 0.1, 0.1, 10], [0.9, 0.9, 0.9, 20], [1.1, 0.1, 0.1, 30], [-0.1, 0, 0, 5]]
    )
    centroids = voxel_centroids(points, 1.0)
    # floor indices: (0,0,0) x2, (1,0,0), (-1,0,0); output in voxel-key order
    np.testing.assert_allclose(
        centroids, [[-0.1, 0, 0, 5], [0.5, 0.5, 0.5, 15], [1.1, 0.1, 0.1, 30]]
    )


def test_downsample_gives_exactly_the_target_with_padding_from_originals(rng):
    points = _cloud(rng, 5000)
    out = downsample_to_size(points, np.random.default_rng(1), 8192)
    assert out.shape == (8192, 4)
    original = {tuple(row) for row in points}
    assert all(tuple(row) in original for row in out)  # unfiltered (< 8192 points) + originals


def test_downsample_output_is_sorted_and_reproducible(rng):
    points = _scan_like(rng, 8000)
    a = downsample_to_size(points, np.random.default_rng(7), 2048)
    b = downsample_to_size(points, np.random.default_rng(7), 2048)
    assert a.shape == (2048, 4)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.diff(a[:, 0]) >= 0)


def test_to_benchmark_scales_and_normalises(rng):
    points = _scan_like(rng, 6000)
    out = to_benchmark(points, np.random.default_rng(3), n_points=2048)
    assert out.shape == (2048, 4) and out.dtype == np.float32
    assert np.linalg.norm(out[:, :3], axis=1).max() <= 1.0 + 1e-6  # cropped at 100 m, /100
    assert out[:, 3].min() == 0.0 and out[:, 3].max() <= 1.0
    again = to_benchmark(points, np.random.default_rng(3), n_points=2048)
    np.testing.assert_array_equal(out, again)


def test_to_benchmark_pads_a_short_cloud_and_accepts_xyz_only(rng):
    points = _cloud(rng, 100)[:, :3]
    out = to_benchmark(points, rng)
    assert out.shape == (8192, 4)
    assert len(np.unique(out[:, :3], axis=0)) == 100
    assert np.all(out[:, 3] == 0)


def test_to_benchmark_rejects_empty_after_crop_and_non_finite(rng):
    with pytest.raises(ValueError, match="scan7.bin: no point within 100"):
        to_benchmark(np.array([[500.0, 0, 0, 1]]), rng, source="scan7.bin")
    bad = _cloud(rng, 10)
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="1 of 10 points have NaN"):
        to_benchmark(bad, rng)
    with pytest.raises(ValueError, match="shape"):
        to_benchmark(np.zeros((10, 5)), rng)


def test_bisect_search_agrees_with_the_linear_walk(rng):
    for n in (3000, 12000):
        xyz = crop_range(_scan_like(rng, n))[:, :3]
        for voxel_m in (0.6, 1.4):  # crossings below and above the 1.001 m start
            target = count_voxels(xyz, voxel_m)
            assert voxel_size_for(xyz, target, "bisect") == voxel_size_for(xyz, target, "linear")
    with pytest.raises(ValueError, match="search must be"):
        voxel_size_for(xyz, 8192, "fast")


def test_model_input_with_the_bisect_search_equals_the_walk_on_a_real_raw_scan(real_file):
    from helios_lpr.io import load_scan
    from helios_lpr.io.model_input import to_model_input

    scan_m = load_scan(real_file("helipr_avia/000000.bin"), "avia")  # 12k raw points
    walk = to_model_input(scan_m, np.random.default_rng(0))
    bisect = to_model_input(scan_m, np.random.default_rng(0), voxel_search="bisect")
    assert walk.shape == (8192, 3)
    np.testing.assert_array_equal(bisect, walk)
    with pytest.raises(ValueError, match="search must be 'linear' or 'bisect'"):
        to_model_input(scan_m, np.random.default_rng(0), voxel_search="fast")
