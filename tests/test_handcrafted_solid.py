"""R-SOLID: shape, yaw invariance, cropping, and the wrap-around fix vs the faithful mode."""

from __future__ import annotations

import numpy as np
import pytest

from _handcrafted_scenes import scene, yaw
from helios_lpr.handcrafted import METHODS, HandcraftedMethod, Solid


def _at_elevation(elevation_deg: float, n: int, range_m: float = 20.0) -> np.ndarray:
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    el = np.deg2rad(elevation_deg)
    return np.stack(
        [range_m * np.cos(el) * np.cos(az), range_m * np.cos(el) * np.sin(az),
         np.full(n, range_m * np.sin(el))], axis=1
    )


def test_descriptor_is_40d_float32_and_finite():
    d = Solid().describe(scene(0))
    assert d.shape == (40,) and d.dtype == np.float32
    assert np.all(np.isfinite(d)) and d.max() > 0


def test_intensity_column_is_ignored():
    pts = scene(1)
    with_intensity = np.column_stack([pts, np.random.default_rng(0).random(len(pts))])
    np.testing.assert_array_equal(Solid().describe(pts), Solid().describe(with_intensity))


def test_quarter_turn_yaw_leaves_descriptor_unchanged():
    pts = scene(2)
    np.testing.assert_allclose(Solid().describe(yaw(pts, 90.0)), Solid().describe(pts), rtol=1e-5)


def test_arbitrary_yaw_is_close_and_closer_than_another_place():
    solid = Solid()
    a, a_rot = solid.describe(scene(3)), solid.describe(yaw(scene(3), 37.0))
    b = solid.describe(scene(4))
    assert np.linalg.norm(a - a_rot) < 0.05 * np.linalg.norm(a)
    assert np.linalg.norm(a - a_rot) < 0.2 * np.linalg.norm(a - b)


def test_without_voxel_filter_any_yaw_is_invariant():
    solid = Solid(voxel_m=None)
    pts = scene(5)
    np.testing.assert_allclose(solid.describe(yaw(pts, 123.0)), solid.describe(pts), rtol=1e-6)


def test_points_outside_1_to_100_m_are_ignored():
    pts = scene(6)
    extra = np.array([[0.5, 0.2, 0.1], [0.0, 0.0, 0.0], [150.0, 0.0, 0.0], [0.0, -99.9, 20.0]])
    np.testing.assert_array_equal(Solid().describe(np.vstack([pts, extra])), Solid().describe(pts))


def test_fix_drops_points_below_the_elevation_bound():
    pts = scene(7)
    low = _at_elevation(-60.0, 300)
    fixed, faithful = Solid(), Solid(wrap_below_fov=True)
    # Fixed: the low points are dropped, so the descriptor equals that of the scan without them.
    np.testing.assert_array_equal(fixed.describe(np.vstack([pts, low])), fixed.describe(pts))
    # Faithful: they wrap into other bins and change the descriptor.
    with_low = np.vstack([pts, low])
    assert not np.allclose(faithful.describe(with_low), fixed.describe(with_low))


def test_faithful_wraps_negative_bins_into_the_top_of_the_table():
    low = _at_elevation(-39.0, 50)  # just under -38.6 deg: bin -1 wraps to bin 127
    counts = Solid(voxel_m=None, wrap_below_fov=True).ring_elevation_counts(low)
    assert counts[:, 127].sum() == 50
    assert Solid(voxel_m=None).ring_elevation_counts(low).sum() == 0


def test_modes_agree_when_no_point_is_below_the_bound():
    pts = scene(8)
    pts = pts[np.rad2deg(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))) > -38.0]
    np.testing.assert_array_equal(Solid().describe(pts), Solid(wrap_below_fov=True).describe(pts))


def test_points_above_the_upper_bound_are_clamped_into_the_top_bin():
    counts = Solid(voxel_m=None).ring_elevation_counts(_at_elevation(60.0, 10))
    assert counts[:, 127].sum() == 10


def test_ring_weights_follow_min_max_normalised_elevation_counts():
    # Two elevation bins (1 point and 3 points): weights (count - min) / (max - min).
    pts = np.vstack([_at_elevation(0.3, 1, 1.5), _at_elevation(10.0, 3, 3.5)])
    solid = Solid(voxel_m=None, min_range_m=0.5)
    counts = solid.ring_elevation_counts(pts)
    totals = counts.sum(axis=0)
    weights = (totals - totals.min()) / (totals.max() - totals.min())
    np.testing.assert_allclose(solid.describe(pts), counts @ weights, rtol=1e-6)


def test_empty_scan_gives_zeros_not_nan():
    d = Solid().describe(np.zeros((0, 3)))
    assert d.shape == (40,) and np.all(d == 0)


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="Solid"):
        Solid().describe(np.zeros((10, 2)))


def test_registry_exposes_fixed_and_faithful_variants():
    assert isinstance(METHODS["solid"], HandcraftedMethod)
    assert METHODS["solid"].wrap_below_fov is False
    assert METHODS["solid_faithful"].wrap_below_fov is True
