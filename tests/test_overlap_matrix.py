"""The overlap matrix of a location: global order, entries = the pairwise function, gate, shards,
errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from helios_lpr.io import load_location, load_scan
from helios_lpr.overlap import merge_shards, overlap, overlap_matrix, parse_shard
from helios_lpr.overlap.matrix import shard_rows, world_poses
from helios_lpr.overlap.synthetic import write_synthetic_place
from helios_lpr.types import Location


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    """2 sessions x 4 sensors x 4 positions 70 m apart: 32 scans of Town (plus a Bridge place)."""
    root = tmp_path_factory.mktemp("split")
    rng = np.random.default_rng(7)
    write_synthetic_place(root, "Town", 4, rng, sessions=2, spacing_m=70.0)
    write_synthetic_place(root, "Bridge", 2, rng, sensors=("Ouster",))
    return root


@pytest.fixture(scope="module")
def location(town):
    return load_location(town, "Town")


@pytest.fixture(scope="module")
def full(location):
    return overlap_matrix(location, workers=2, progress=False, chunk_rows=7)


def world_clouds(location: Location) -> list[np.ndarray]:
    poses = world_poses(location)
    paths = [p for s in location.sequences for p in s.scan_paths]
    return [
        load_scan(p, "benchmark")[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        for p, T in zip(paths, poses, strict=True)
    ]


def test_rows_follow_the_global_order(location, full):
    assert full.names == location.names == sorted(location.names)
    assert full.names[0] == "Town01-Aeva" and "Bridge01-Ouster" not in full.names
    assert full.counts == [4] * 8
    assert full.matrix.shape == (32, 32) and full.matrix.dtype == np.float32


def test_every_entry_equals_the_pairwise_function(location, full):
    clouds = world_clouds(location)
    dense = full.matrix.toarray()
    expected = np.eye(len(clouds), dtype=np.float32)
    for i, a in enumerate(clouds):
        for j in range(i + 1, len(clouds)):
            expected[i, j] = expected[j, i] = overlap(a, clouds[j])  # symmetric: tested below
    np.testing.assert_array_equal(dense, expected)
    # The scene has all three classes, so the comparison is not vacuous.
    assert (dense > 0.5).any() and ((dense > 0) & (dense <= 0.5)).any() and (dense == 0).any()


def test_matrix_is_symmetric_with_unit_diagonal(full):
    dense = full.matrix.toarray()
    np.testing.assert_array_equal(dense, dense.T)
    np.testing.assert_array_equal(np.diag(dense), np.ones(32, dtype=np.float32))
    assert np.all(full.matrix.data > 0)  # zeros are not stored


def test_pairs_beyond_the_gate_are_zero(location, full):
    gated = overlap_matrix(location, gate_m=60.0, workers=1, progress=False)
    xy = world_poses(location)[:, :2, 3]
    far = np.linalg.norm(xy[:, None] - xy[None], axis=2) > 60.0
    dense, ref = gated.matrix.toarray(), full.matrix.toarray()
    assert far.any() and (ref[far] > 0).any()
    assert np.all(dense[far] == 0)
    np.testing.assert_array_equal(dense[~far], ref[~far])


def test_threads_and_chunks_do_not_change_the_result(location, full):
    one = overlap_matrix(location, workers=1, progress=False, chunk_rows=1000)
    np.testing.assert_array_equal(one.matrix.toarray(), full.matrix.toarray())


def test_row_shards_merge_into_the_full_matrix(location, full):
    shards = [overlap_matrix(location, shard=(i, 3), workers=1, progress=False) for i in range(3)]
    for i, s in enumerate(shards):
        lo, hi = shard_rows(32, (i, 3))
        assert list(s.rows()) == list(range(lo, hi))
        rows = np.flatnonzero(np.diff(s.matrix.indptr))
        assert rows.min() == lo and rows.max() == hi - 1
    merged = merge_shards(shards[::-1])
    assert merged.shard == (0, 1)
    np.testing.assert_array_equal(merged.matrix.toarray(), full.matrix.toarray())
    with pytest.raises(ValueError, match="each of the shards"):
        merge_shards(shards[:2])
    with pytest.raises(ValueError, match="each of the shards"):
        merge_shards([shards[0], shards[0], shards[1]])


def test_shard_specs_are_checked():
    assert parse_shard("2/4") == (2, 4)
    for bad in ("4/4", "-1/2", "1", "a/b", "0/0"):
        with pytest.raises(ValueError, match="shard"):
            parse_shard(bad)


def test_missing_poses_name_the_folder(location):
    seqs = list(location.sequences)
    seqs[3] = dataclasses.replace(seqs[3], poses=None)
    with pytest.raises(ValueError, match="Town01-Velodyne.*no poses"):
        overlap_matrix(Location("Town", seqs), progress=False)


def test_pose_count_mismatch_names_the_folder(location):
    seqs = list(location.sequences)
    seqs[5] = dataclasses.replace(seqs[5], poses=seqs[5].poses[:-1])
    with pytest.raises(ValueError, match="Town02-Avia.*3 poses for 4 scans"):
        overlap_matrix(Location("Town", seqs), progress=False)


def test_folder_without_poses_csv_is_refused(town, tmp_path):
    import shutil

    for name in ("Bridge01-Ouster",):
        shutil.copytree(town / name, tmp_path / name)
    (tmp_path / "Bridge01-Ouster" / "poses.csv").unlink()
    with pytest.raises(ValueError, match="Bridge01-Ouster"):
        overlap_matrix(load_location(tmp_path, "Bridge"), progress=False)


def test_unreadable_scan_names_the_file(town, tmp_path):
    import shutil

    shutil.copytree(town / "Bridge01-Ouster", tmp_path / "Bridge01-Ouster")
    victim = sorted((tmp_path / "Bridge01-Ouster" / "LiDAR").glob("*.bin"))[0]
    victim.write_bytes(b"\0" * 100)
    with pytest.raises(ValueError, match=victim.name):
        overlap_matrix(load_location(tmp_path, "Bridge"), progress=False)


def lattice_location(clouds: list[np.ndarray]) -> tuple[Location, dict]:
    """In-memory scans (identity poses) behind fake paths, read through ``scan_loader``."""
    from pathlib import Path

    from helios_lpr.types import Sequence

    paths = [Path(f"/nowhere/Grid01-Ouster/LiDAR/{i}.bin") for i in range(len(clouds))]
    seq = Sequence(
        "Grid01-Ouster",
        Path("/nowhere/Grid01-Ouster"),
        paths,
        np.arange(len(clouds), dtype=np.int64),
        np.zeros((len(clouds), 2)),
        np.tile(np.eye(4), (len(clouds), 1, 1)),
    )
    return Location("Grid", [seq]), dict(zip(paths, clouds, strict=True))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_borderline_distances_are_decided_like_the_pairwise_function(seed):
    # Points 16 m apart (one per voxel, so centroids are the points) and partners displaced by
    # 5.8-6.2 m in random directions, plus exact 6 m steps: every pair straddles tau = 6 m, in all
    # cell alignments, so the grid pre-filter must agree with the KD-tree point by point.
    rng = np.random.default_rng(seed)
    a = 16.0 * rng.choice(20, size=(300, 3), replace=True) + rng.uniform(0.2, 3.8, size=(300, 3))
    a = np.unique(a, axis=0)
    direction = rng.normal(size=a.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    b = a + direction * rng.uniform(5.8, 6.2, size=(len(a), 1))
    c = a + np.eye(3)[rng.integers(0, 3, size=len(a))] * rng.choice([-6.0, 6.0], size=(len(a), 1))
    clouds = [a, b, c, b[: len(b) // 2]]
    location, store = lattice_location(clouds)
    om = overlap_matrix(location, workers=1, progress=False, scan_loader=store.__getitem__)
    dense = om.matrix.toarray()
    assert 0.2 < dense[0, 1] < 0.8  # the pair really straddles tau
    for i, x in enumerate(clouds):
        for j, y in enumerate(clouds):
            assert dense[i, j] == (1.0 if i == j else np.float32(overlap(x, y))), (i, j)


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), tau=st.sampled_from([6.0, 1.5, 0.75]))
def test_grid_prefilter_never_contradicts_the_true_distance(seed, tau):
    from scipy.spatial import cKDTree

    from helios_lpr.overlap.matrix import CELL_FRACTION, MAYBE, NO, SURE, _grid_verdict

    rng = np.random.default_rng(seed)
    dst = rng.uniform(-5 * tau, 5 * tau, size=(40, 3))
    query = dst[rng.integers(0, 40, size=8000)] + rng.normal(size=(8000, 3)) * tau
    cell = tau * CELL_FRACTION
    verdict = _grid_verdict(np.floor(dst / cell).astype(np.int32), np.floor(query / cell))
    nearest, _ = cKDTree(dst).query(query)
    assert np.all(nearest[verdict == SURE] < tau)
    assert np.all(nearest[verdict == NO] >= tau)
    # Most points are settled without the tree, both ways.
    assert (verdict == SURE).mean() > 0.02 and (verdict == NO).mean() > 0.02
    assert (verdict == MAYBE).mean() < 0.6
