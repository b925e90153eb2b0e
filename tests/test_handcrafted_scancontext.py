"""Scan Context: binning, column-shift distance, and retrieval of yaw-rotated copies."""

from __future__ import annotations

import numpy as np
import pytest

from _handcrafted_scenes import scene, yaw
from helios_lpr.handcrafted import METHODS, HandcraftedMethod, ScanContext


def test_bins_hold_max_height_plus_lidar_height():
    sc = ScanContext()
    pts = np.array([[10.0, 0.1, 1.0], [10.5, 0.2, -0.5], [0.0, 30.0, 0.0], [200.0, 0.0, 5.0]])
    image = sc.describe(pts).reshape(20, 60)
    assert image[2, 0] == pytest.approx(3.0)  # max(1.0, -0.5) + 2
    assert image[7, 15] == pytest.approx(2.0)  # 30 m -> ring 7, azimuth 90 deg -> sector 15
    assert np.count_nonzero(image) == 2  # the 200 m point is out of range


def test_rotation_by_whole_sectors_is_a_column_shift():
    sc = ScanContext()
    pts = scene(0)
    a = sc.describe(pts).reshape(20, 60)
    b = sc.describe(yaw(pts, 5 * 6.0)).reshape(20, 60)  # exactly 5 sectors
    np.testing.assert_allclose(b, np.roll(a, 5, axis=1), atol=1e-5)


def test_distance_is_zero_to_itself_and_finds_the_shift():
    sc = ScanContext()
    a = sc.describe(scene(1))
    rolled = np.roll(a.reshape(20, 60), -7, axis=1).reshape(-1)
    dist, shift = sc.distance(a, np.stack([a, rolled]))
    assert dist[0] == pytest.approx(0.0, abs=1e-9) and shift[0] == 0
    assert dist[1] == pytest.approx(0.0, abs=1e-9) and shift[1] == 7


def test_distance_with_no_common_column_is_one():
    sc = ScanContext()
    a = np.zeros((20, 60))
    a[3, :30] = 1.0
    dist, _ = sc.distance(a.reshape(-1), np.zeros((1, 20 * 60)))
    assert dist[0] == pytest.approx(1.0)


def test_yaw_rotated_copies_retrieve_their_original():
    sc = ScanContext()
    rng = np.random.default_rng(0)
    places = [scene(s) for s in range(10)]
    db = np.stack([sc.describe(p) for p in places])
    angles = [37.0, 123.0, 250.0, 301.5, 88.0]
    queries = np.stack(
        [sc.describe(yaw(places[i] + rng.normal(0, 0.02, places[i].shape), ang))
         for i, ang in enumerate(angles)]
    )
    indices, distances = sc.search(db, queries, k=3)
    assert indices.shape == (5, 3) and distances.shape == (5, 3)
    np.testing.assert_array_equal(indices[:, 0], np.arange(5))
    assert np.all(np.diff(distances, axis=1) >= 0)


def test_search_caps_k_at_the_database_size_and_reranks_k_candidates():
    sc = ScanContext(num_candidates=2)
    db = np.stack([sc.describe(scene(s)) for s in range(4)])
    indices, _ = sc.search(db, db[:2], k=10)
    assert indices.shape == (2, 4)
    np.testing.assert_array_equal(indices[:, 0], [0, 1])
    assert all(sorted(row) == [0, 1, 2, 3] for row in indices.tolist())


def test_search_rejects_wrong_dimensions():
    sc = ScanContext()
    with pytest.raises(ValueError, match="ScanContext.search"):
        sc.search(np.zeros((3, 40)), np.zeros((1, 40)), k=1)


def test_registered_with_its_own_search():
    method = METHODS["scancontext"]
    assert isinstance(method, HandcraftedMethod) and callable(method.search)
