"""Pose readers (HeLiPR GT, MulRan, KITTI), stamp pairing, the restricted unpickler."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from helios_lpr.geometry import pose_from_xyzquat
from helios_lpr.io.pickles import UnsafePickleError, load_pickle, safe_load_pickle
from helios_lpr.io.poses import (
    load_helipr_gt,
    load_kitti_poses,
    load_mulran_poses,
    match_poses,
    nearest_poses,
)

T0 = 1691936557946849179


def test_helipr_gt_keeps_exact_stamps_and_scalar_last_quaternions(tmp_path):
    path = tmp_path / "Aeva_gt.txt"
    half = np.sqrt(0.5)
    path.write_text(f"{T0} 1.0 2.0 3.0 0 0 {half} {half}\n{T0 + 1} -1 -2 -3 0 0 0 1\n")
    stamps, poses = load_helipr_gt(path)
    assert stamps.tolist() == [T0, T0 + 1]
    np.testing.assert_allclose(poses[0][:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(poses[0][:3, 3], [1, 2, 3])
    expected = np.eye(4)
    expected[:3, 3] = [-1, -2, -3]
    np.testing.assert_allclose(poses[1], expected)


def test_mulran_and_kitti_read_row_major_3x4(tmp_path):
    rows = np.arange(12, dtype=float) + 1
    (tmp_path / "global_pose.csv").write_text(f"{T0},{','.join(map(str, rows))}\n")
    stamps, poses = load_mulran_poses(tmp_path / "global_pose.csv")
    assert stamps.tolist() == [T0] and poses[0][1].tolist() == [5, 6, 7, 8]
    assert poses[0][3].tolist() == [0, 0, 0, 1]
    (tmp_path / "00.txt").write_text(" ".join(map(str, rows)) + "\n" + " ".join(map(str, rows * 2)))
    kitti = load_kitti_poses(tmp_path / "00.txt")
    assert kitti.shape == (2, 4, 4) and kitti[1][2, 3] == 24


def test_pose_files_with_wrong_columns_name_the_file(tmp_path):
    path = tmp_path / "Ouster_gt.txt"
    path.write_text(f"{T0} 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match="Ouster_gt.txt: 7 columns, expected 8"):
        load_helipr_gt(path)
    path.write_text(f"{T0} 1 2 3 0 0 0 0\n")
    with pytest.raises(ValueError, match="Ouster_gt.txt: quaternions must be finite and non-zero"):
        load_helipr_gt(path)


def test_match_poses_is_exact_and_reports_scans_without_a_pose():
    stamps = np.array([T0 + 20, T0, T0 + 10])
    poses = pose_from_xyzquat(
        np.array([[2, 0, 0, 0, 0, 0, 1], [0, 0, 0, 0, 0, 0, 1], [1, 0, 0, 0, 0, 0, 1]])
    )
    got = match_poses(np.array([T0, T0 + 20]), stamps, poses)
    assert got[:, 0, 3].tolist() == [0, 2]
    with pytest.raises(ValueError, match=r"Aeva_gt.txt: no pose with the stamp of 1 scans"):
        match_poses(np.array([T0 + 5, T0]), stamps, poses, source="Aeva_gt.txt")


def test_nearest_poses_picks_the_closest_stamp_within_the_gap():
    stamps = np.array([0, 100, 200]) + T0
    poses = pose_from_xyzquat(np.array([[i, 0, 0, 0, 0, 0, 1] for i in range(3)], dtype=float))
    got = nearest_poses(
        np.array([T0 - 10, T0 + 49, T0 + 151, T0 + 260]), stamps, poses, max_gap_ns=60
    )
    assert got[:, 0, 3].tolist() == [0, 0, 2, 2]
    with pytest.raises(ValueError, match="from the nearest pose"):
        nearest_poses(np.array([T0 + 300]), stamps, poses, max_gap_ns=60)


def test_unpickler_reads_benchmark_style_test_sets(tmp_path):
    data = [
        {0: {"query": "Town01-Aeva/LiDAR/1.bin", "x": 1.5, "y": -2.0, 1: [3, 4]}},
        {5},
        (1, 2.0),
    ]
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        path = tmp_path / f"p{protocol}.pickle"
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        assert load_pickle(path) == data


def test_unpickler_refuses_code_and_takes_numpy_scalars_only_when_asked(tmp_path):
    evil = tmp_path / "evil.pickle"
    evil.write_bytes(pickle.dumps(os.system))
    with pytest.raises(UnsafePickleError, match="evil.pickle: refusing to load global"):
        load_pickle(evil)
    arrays = tmp_path / "array.pickle"
    arrays.write_bytes(pickle.dumps({"a": np.zeros(3)}))
    with pytest.raises(UnsafePickleError):
        safe_load_pickle(arrays)  # arrays are not scalars: refused even with numpy scalars allowed
    scalars = tmp_path / "scalars.pickle"
    scalars.write_bytes(pickle.dumps({"x": np.float64(2.5), "i": np.int64(-3)}, protocol=2))
    with pytest.raises(UnsafePickleError):
        load_pickle(scalars)
    loaded = safe_load_pickle(scalars)
    assert loaded == {"x": 2.5, "i": -3} and type(loaded["x"]) is float
    (tmp_path / "cut.pickle").write_bytes(pickle.dumps(list(range(100)))[:-5])
    with pytest.raises(ValueError, match="cut.pickle: not a readable pickle"):
        load_pickle(tmp_path / "cut.pickle")


def test_raw_helipr_sequence_pairs_scans_with_gt_by_stamp(tmp_path):
    from helios_lpr.io import load_raw_sequence, load_scan

    lidar = tmp_path / "LiDAR" / "Aeva"
    lidar.mkdir(parents=True)
    stamps = [T0 + 200, T0, T0 + 100]  # the last two are after the firmware change: 29-byte
    for stamp in stamps:
        size = 25 if stamp <= T0 else 29
        (lidar / f"{stamp}.bin").write_bytes(bytes(size * 2))
    gt = tmp_path / "LiDAR_GT"
    gt.mkdir()
    (gt / "Aeva_gt.txt").write_text("".join(f"{s} {s - T0} 0 0 0 0 0 1\n" for s in sorted(stamps)))
    seq = load_raw_sequence(tmp_path, "Aeva")
    assert seq.timestamps_ns.tolist() == sorted(stamps) and seq.fmt == "aeva"
    assert seq.poses[:, 0, 3].tolist() == [0, 100, 200]
    assert [len(load_scan(p, seq.fmt)) for p in seq.scan_paths] == [2, 2, 2]
    (gt / "Aeva_gt.txt").write_text(f"{T0} 0 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="Aeva_gt.txt: no pose with the stamp of 2 scans"):
        load_raw_sequence(tmp_path, "Aeva")
    (lidar / "frame.bin").write_bytes(b"")
    with pytest.raises(ValueError, match="not 19-digit ns stamps"):
        load_raw_sequence(tmp_path, "Aeva", with_poses=False)
