"""Window keys, spherical coordinates, RPE indices, window plans (NETWORK.md 3.2-3.5, 10, 11.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from helios_lpr.model.windows import (
    CubicWindows,
    SphericalWindows,
    cached_plan,
    group_windows,
    linear_window_key,
    radial_rpe_index,
    rpe_quant,
    spherical_coords,
    window_indices,
)


def test_spherical_coords_follow_the_formulas(rng):
    xyz = torch.from_numpy(rng.integers(-100, 101, size=(500, 3)))
    sph = spherical_coords(xyz).numpy()
    x, y, z = xyz.double().numpy().T
    theta = np.degrees(np.arctan2(y, x)) + 180.0
    np.testing.assert_allclose(sph[:, 0], np.where(theta >= 360.0, 0.0, theta), atol=1e-9)
    np.testing.assert_allclose(sph[:, 1], np.degrees(np.arctan2(np.hypot(x, y), z)), atol=1e-9)
    np.testing.assert_allclose(sph[:, 2], np.sqrt(x * x + y * y + z * z), atol=1e-9)
    assert (sph[:, 0] >= 0).all() and (sph[:, 0] < 360).all()


def test_theta_seam_point_lands_in_bin_zero():
    """y = 0, x < 0 gives atan2 = +180 deg, theta = 360 before the wrap (NETWORK.md bug 4)."""
    xyz = torch.tensor([[-5, 0, 0], [-50, -1, 0], [-50, 1, 0], [5, 0, 0], [0, 0, 7]])
    sph = spherical_coords(xyz)
    assert sph[0, 0] == 0.0
    assert sph[1, 0] == pytest.approx(math.degrees(math.atan2(1, 50)))  # just past the seam
    assert sph[2, 0] == pytest.approx(360.0 - math.degrees(math.atan2(1, 50)))  # just before it
    assert sph[3, 0] == 180.0 and sph[4, 1] == 0.0  # +x is theta 180; +z is beta 0
    windows = window_indices(sph, (1.8, 1.8, 10.0))
    assert windows[0, 0] == 0 and windows[2, 0] == 199  # 360 / 1.8 = 200 theta windows: 0 .. 199
    assert rpe_quant(sph[:1, :2], (1.8, 1.8))[0, 0] == 0


@pytest.mark.parametrize(("dr", "row"), [(1.0, 34), (10.0, 41), (-1.0, 13), (-10.0, 6), (0.0, 24)])
def test_radial_rpe_rows_match_the_documented_checks(dr, row):
    assert int(radial_rpe_index(torch.tensor([dr], dtype=torch.float64))) == row


def _radial_row_by_search(dr: float, a: float = 0.0125) -> int:
    x, n = abs(dr) / a, 1
    while not (2**n - 2 <= x < 2 ** (n + 1) - 2):
        n += 1
    k = 2 * n - 2 + int(x >= 3 * 2 ** (n - 1) - 2)
    return min(max(24 + k if dr >= 0 else 23 - k, 0), 47)


def test_radial_rpe_rows_equal_the_octave_definition(rng):
    dr = np.concatenate(
        [rng.uniform(-250, 250, 2000), rng.uniform(-0.1, 0.1, 500), [0.0125, 0.025, -0.0375]]
    )
    rows = radial_rpe_index(torch.from_numpy(dr)).tolist()
    assert rows == [_radial_row_by_search(float(d)) for d in dr]
    assert min(rows) >= 0 and max(rows) <= 47


def test_rpe_bins_are_clamped_when_rounding_reaches_24():
    """(p mod w) / (w / 24) can round to exactly 24 (NETWORK.md bug 12); the bin must stay 23."""
    p = torch.tensor([[-1e-17], [0.0], [3.99], [4.0]], dtype=torch.float64)
    assert torch.remainder(p[0], 4.0).item() == 4.0  # the rounding case exists
    assert rpe_quant(p, (4.0,)).squeeze(1).tolist() == [23, 0, 23, 0]


def test_cubic_windows_are_anchored_at_zero_not_at_the_batch_minimum():
    coords = torch.tensor([[0, -3, 5, 0], [0, -1, 6, 1], [0, 1, 7, 3], [1, 2, 2, 2], [1, 6, 2, 2]])
    plan = CubicWindows(4.0).plan(coords, "pow2")
    windows = window_indices(coords[:, 1:], (4.0,) * 3).tolist()
    assert windows[0] == [-1, 1, 0] and windows[1] == [-1, 1, 0] and windows[2] == [0, 1, 0]
    assert plan.size_histogram() == {1: 3, 2: 1}


def test_plan_buckets_cover_every_token_once_with_power_of_two_capacity(rng):
    key = torch.from_numpy(rng.integers(0, 60, 700))
    coords = torch.zeros(700, 4, dtype=torch.int64)
    plan = group_windows(key, coords, "pow2")
    seen = torch.cat([b.tokens[b.valid] for b in plan.buckets])
    assert sorted(seen.tolist()) == list(range(700))
    for bucket in plan.buckets:
        capacity = bucket.tokens.shape[1]
        filled = bucket.valid.sum(1)
        assert (
            capacity & (capacity - 1) == 0
            and (filled > capacity // 2).all()
            and (filled <= capacity).all()
        )
        window_keys = key[bucket.tokens]  # padded slots repeat a token of the same window
        assert (window_keys == window_keys[:, :1]).all()
        assert bucket.valid[:, 0].all()  # every window has a real key
    assert torch.equal(plan.tokens[plan.gather_back], torch.arange(700))
    glob = group_windows(key, coords, "global")
    assert len(glob.buckets) == 1 and glob.buckets[0].tokens.shape[1] == int(
        plan.window_sizes.max()
    )


def _partition(plan, first: int = 0) -> set[frozenset[int]]:
    """Windows of a plan as sets of token rows >= first (shifted to start at 0)."""
    groups = set()
    for bucket in plan.buckets:
        for tokens, valid in zip(bucket.tokens, bucket.valid, strict=True):
            members = [t - first for t in tokens[valid].tolist() if t >= first]
            if members:
                groups.add(frozenset(members))
    return groups


def test_spherical_windows_of_a_scan_do_not_depend_on_other_scans(rng):
    """Fixed origin (bug 3): scan a is cut the same alone or after a scan b with other extents."""
    a = torch.from_numpy(rng.integers(-15, 15, size=(300, 3)) * 2)
    b = torch.from_numpy(rng.integers(-90, -20, size=(300, 3)) * 2)
    zeros, ones = torch.zeros(300, 1, dtype=torch.int64), torch.ones(300, 1, dtype=torch.int64)
    windows = SphericalWindows(6.075, 6.075, 10.0)
    alone = windows.plan(torch.cat([zeros, a], 1), "pow2")
    batched = windows.plan(torch.cat([torch.cat([zeros, b], 1), torch.cat([ones, a], 1)]), "pow2")
    assert _partition(batched, first=300) == _partition(alone)
    assert max(len(g) for g in _partition(alone)) > 1


def test_full_radius_windows_ignore_r():
    coords = torch.tensor([[0, 10, 0, 0], [0, 50, 0, 0], [0, 95, 0, 0], [0, 10, 5, 0]])
    plan = SphericalWindows(1.8, 1.8, math.inf).plan(coords, "pow2")
    assert plan.size_histogram() == {1: 1, 3: 1}
    assert SphericalWindows(1.8, 1.8, 10.0).plan(coords, "pow2").size_histogram() == {1: 4}


def test_rpe_rows_of_the_plan_are_query_minus_key():
    coords = torch.tensor([[0, 20, 0, 0], [0, 22, 0, 0], [0, 20, 0, 2]])
    cache: dict = {}
    plan = cached_plan(cache, coords, CubicWindows(4.0), rpe=True)
    bucket = plan.buckets[-1]  # the three tokens share the window [4, 0, 0]: capacity 4
    assert bucket.tokens.shape == (1, 4) and bucket.valid.sum() == 3
    rows = plan.rpe_rows[bucket.rpe[0, :3, :3]]  # (i, j, axis) flat rows a * 47 + r_a
    per_axis = rows - torch.arange(3) * 47
    # quant: x 20 -> 0, 22 -> 12 (bin width 4 / 24); query 1 minus key 0 on x: 12 + 23 = 35
    assert per_axis[1, 0].tolist() == [35, 23, 23] and per_axis[0, 1].tolist() == [11, 23, 23]
    assert per_axis[2, 0].tolist() == [23, 23, 35]
    assert int(per_axis.max()) <= 46 and int(per_axis.min()) >= 0


def test_linear_key_refuses_coordinates_it_cannot_pack():
    batch = torch.tensor([0, 1])
    huge = torch.tensor([[0, 0, 0], [2**30, 2**30, 2**30]])
    with pytest.raises(ValueError, match="int64 key"):
        linear_window_key(batch, huge)


def _token_rows(plan) -> dict[int, list[list[int]]]:
    """{token row: its (S, 3) flat RPE rows a L + r} of a plan whose windows hold one token."""
    return {
        int(t): plan.rpe_rows[rows.reshape(-1, 3)].tolist()
        for bucket in plan.buckets
        for t, rows in zip(bucket.tokens[:, 0], bucket.rpe, strict=True)
    }


@pytest.mark.parametrize("authors_compat", [False, True])
@pytest.mark.parametrize("stride", [4, 8])
def test_cubic_windows_no_wider_than_the_stride_hold_one_voxel_without_a_sort(
    rng, stride, authors_compat
):
    xyz = np.unique(rng.integers(-40, 40, size=(600, 3)) * stride, axis=0)
    coords = torch.from_numpy(np.concatenate([np.zeros((len(xyz), 1), np.int64), xyz], axis=1))
    fast = CubicWindows(4.0, authors_compat=authors_compat, voxel_stride=stride)
    general = CubicWindows(4.0, authors_compat=authors_compat)  # sorts the keys
    plans = [cached_plan({}, coords, w, "pow2", rpe=True) for w in (fast, general)]
    assert all(p.singletons for p in plans) and plans[1].size_histogram() == {1: len(xyz)}
    assert torch.equal(plans[0].gather_back, torch.arange(len(xyz)))
    assert _token_rows(plans[0]) == _token_rows(plans[1])  # rows 23, 47 + 23, 94 + 23
    wider = CubicWindows(4.0 * stride, voxel_stride=stride).plan(coords, "pow2")
    assert not wider.singletons  # 4 stride-wide windows hold several voxels
