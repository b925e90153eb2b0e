"""Eq. 3 on hand-made clouds with known values, and its invariants (self = 1, symmetry, cap, strict
tau)."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.overlap import overlap, voxelise
from helios_lpr.overlap.synthetic import FOVS, cast_scan, make_city, sensor_pose


def pts(*xyz: tuple[float, float, float]) -> np.ndarray:
    return np.asarray(xyz, dtype=np.float64)


def to_world(scan: np.ndarray, pose: np.ndarray) -> np.ndarray:
    return scan[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


@pytest.fixture(scope="module")
def street():
    rng = np.random.default_rng(3)
    return make_city(rng, 300.0), rng


def test_a_cloud_overlaps_itself_fully(street):
    city, rng = street
    pose = sensor_pose(40.0, 0.0, 0.0)
    scan = to_world(cast_scan(city, pose, FOVS["Ouster"], rng), pose)
    assert overlap(scan, scan) == 1.0
    assert overlap(scan[:10], scan[:10]) == 1.0


def test_overlap_is_symmetric(street):
    city, rng = street
    clouds = []
    for x, sensor in [(30.0, "Ouster"), (45.0, "Aeva"), (60.0, "Avia"), (90.0, "Velodyne")]:
        pose = sensor_pose(x, 1.0, 0.3)
        clouds.append(to_world(cast_scan(city, pose, FOVS[sensor], rng), pose))
    for a in clouds:
        for b in clouds:
            assert overlap(a, b) == overlap(b, a)
            assert 0.0 <= overlap(a, b) <= 1.0


def test_disjoint_clouds_have_zero_overlap():
    a = pts((2, 2, 2), (6, 2, 2), (10, 2, 2))
    assert overlap(a, a + [0.0, 50.0, 0.0]) == 0.0


def test_half_of_the_voxels_shared_gives_one_half():
    # 4 voxel centroids each; two coincide, two are > 6 m from everything: 2 * 2 / (4 + 4).
    a = pts((2, 2, 2), (6, 2, 2), (102, 2, 2), (106, 2, 2))
    b = pts((2, 2, 2), (6, 2, 2), (202, 2, 2), (206, 2, 2))
    assert overlap(a, b) == pytest.approx(0.5)


def test_the_larger_direction_wins():
    # A: 5 voxels, 2 within tau of B's single voxel -> m(A->B) = 2, m(B->A) = 1, N1 + N2 = 6.
    a = pts((2, 2, 2), (6, 2, 2), (50, 2, 2), (70, 2, 2), (90, 2, 2))
    b = pts((4.5, 2.5, 2))
    assert overlap(a, b) == pytest.approx(max(2 * 2 / 6, 2 * 1 / 6))


def test_overlap_is_capped_at_one():
    # m(A->B) = 2 while N1 + N2 = 3: 4 / 3 is capped.
    assert overlap(pts((2, 2, 2), (6, 2, 2)), pts((4.5, 2.5, 2))) == 1.0


def test_match_needs_a_neighbour_strictly_closer_than_tau():
    a = pts((2, 2, 2))
    assert overlap(a, pts((8, 2, 2))) == 0.0  # exactly tau = 6 m: no match
    assert overlap(a, pts((7.99, 2, 2))) == 1.0
    assert overlap(a, pts((7.99, 2, 2)), tau_m=5.0) == 0.0
    assert overlap(a, pts((9, 2, 2)), voxel_m=5.0) == 1.0  # tau = 7.5 m


def test_points_of_one_voxel_count_once():
    rng = np.random.default_rng(0)
    dense = rng.uniform(0.1, 3.9, size=(500, 3))  # all in voxel (0, 0, 0)
    assert len(voxelise(dense)) == 1
    far = pts((2, 2, 2), (102, 2, 2), (202, 2, 2))
    # One shared voxel each way; N1 + N2 = 1 + 3 despite 500 raw points.
    assert overlap(dense, far) == pytest.approx(2 * 1 / 4)


def test_empty_cloud_overlaps_nothing():
    assert overlap(np.zeros((0, 3)), pts((1, 1, 1))) == 0.0
    assert overlap(np.zeros((0, 3)), np.zeros((0, 3))) == 0.0


def test_intensity_column_is_ignored():
    a = np.hstack([pts((2, 2, 2), (6, 2, 2)), [[0.1], [0.9]]])
    assert overlap(a, a[:, :3]) == 1.0


@pytest.mark.parametrize(
    "bad, match",
    [(np.zeros((4, 2)), "shape"), (np.full((3, 3), np.nan), "NaN")],
)
def test_bad_clouds_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        overlap(bad, pts((1, 1, 1)))


def test_bad_voxel_or_tau_raise():
    with pytest.raises(ValueError, match="voxel"):
        overlap(pts((1, 1, 1)), pts((1, 1, 1)), voxel_m=0.0)
    with pytest.raises(ValueError, match="tau"):
        overlap(pts((1, 1, 1)), pts((1, 1, 1)), tau_m=-1.0)


def test_narrow_fov_turned_around_does_not_overlap(street):
    city, rng = street
    ahead = sensor_pose(150.0, 0.0, 0.0)
    behind = sensor_pose(150.0, 0.0, np.pi)
    a = to_world(cast_scan(city, ahead, FOVS["Avia"], rng), ahead)
    b = to_world(cast_scan(city, behind, FOVS["Avia"], rng), behind)
    again = to_world(cast_scan(city, ahead, FOVS["Avia"], rng), ahead)
    assert overlap(a, b) < 0.05
    assert overlap(a, again) > 0.8  # the same view re-scanned overlaps strongly
