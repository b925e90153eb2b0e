"""The overlap matrix of a location: global order, entries = the pairwise function, gate, shards,
errors."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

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
