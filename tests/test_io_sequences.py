"""Benchmark layout: write_sequence/load_sequence round trip, listing, keyframes, bad folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helios_lpr.geometry import pose_from_xyzquat
from helios_lpr.io import (
    list_places,
    list_sequences,
    load_location,
    load_scan,
    load_sequence,
    select_keyframes,
    write_scan,
    write_sequence,
)

T0 = 1691936557946849179  # 19 digits: beyond float64's exact integers


def _scans(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    scans = [rng.uniform(-1, 1, size=(8192, 4)).astype(np.float32) for _ in range(n)]
    for scan in scans:
        scan[:, 3] = np.abs(scan[:, 3])  # intensity in [0, 1]
    return scans


def _poses(rng: np.random.Generator, n: int) -> np.ndarray:
    quat = rng.normal(size=(n, 4))
    return pose_from_xyzquat(np.concatenate([rng.uniform(-50, 50, (n, 3)), quat], axis=1))


def _write(root: Path, name: str, rng, n: int = 3, poses: bool = True) -> Path:
    stamps = T0 + np.arange(n, dtype=np.int64) * 100_000_001
    return write_sequence(
        root / name,
        stamps,
        _scans(rng, n),
        rng.uniform(-9, 9, (n, 2)),
        _poses(rng, n) if poses else None,
    )


def test_round_trip_keeps_exact_stamps_positions_poses_and_points(tmp_path, rng):
    stamps = T0 + np.array([0, 7, 100_000_003], dtype=np.int64)
    scans = _scans(rng, 3)
    positions = rng.uniform(-500, 500, (3, 3))
    poses = _poses(rng, 3)
    folder = write_sequence(tmp_path / "Town01-Aeva", stamps, scans, positions, poses)
    seq = load_sequence(folder)
    assert seq.name == "Town01-Aeva" and len(seq) == 3
    assert seq.timestamps_ns.dtype == np.int64 and seq.timestamps_ns.tolist() == stamps.tolist()
    assert [p.name for p in seq.scan_paths] == [f"{t}.bin" for t in stamps]
    np.testing.assert_allclose(seq.positions_m, positions[:, :2], atol=1e-6)
    np.testing.assert_allclose(seq.poses, poses, atol=1e-6)
    loaded = load_scan(seq.scan_paths[1], "benchmark")
    np.testing.assert_allclose(loaded[:, :3], scans[1][:, :3] * 100, rtol=1e-6)
    np.testing.assert_array_equal(loaded[:, 3], scans[1][:, 3])
    assert (folder / "trajectory.csv").read_text().splitlines()[0] == "timestamp,x,y"


def test_northing_easting_header_is_accepted(tmp_path, rng):
    folder = _write(tmp_path, "Bridge04-Velodyne", rng, poses=False)
    lines = (folder / "trajectory.csv").read_text().splitlines()
    (folder / "trajectory.csv").write_text("\n".join(["timestamp,northing,easting"] + lines[1:]))
    seq = load_sequence(folder)
    assert seq.poses is None
    np.testing.assert_allclose(seq.positions_m[:, 0], [float(r.split(",")[1]) for r in lines[1:]])


def test_listing_sorts_names_and_matches_the_place_exactly(tmp_path, rng):
    for name in [
        "Town02-Aeva",
        "Town01-Velodyne",
        "Town01-Aeva",
        "Townhall01-Avia",
        "Roundabout01-Ouster",
    ]:
        _write(tmp_path, name, rng, n=2)
    (tmp_path / "overlap_Town.npz").write_bytes(b"")
    (tmp_path / "notes").mkdir()
    names = [s.name for s in list_sequences(tmp_path, "Town")]
    assert names == ["Town01-Aeva", "Town01-Velodyne", "Town02-Aeva"]
    assert list_places(tmp_path) == ["Roundabout", "Town", "Townhall"]
    location = load_location(tmp_path, "Town")
    assert location.offsets.tolist() == [0, 2, 4, 6]
    assert location.slice_of("Town02-Aeva") == slice(4, 6)
    with pytest.raises(ValueError, match="no <Bridge>"):
        load_location(tmp_path, "Bridge")


def test_keyframes_every_five_metres_of_travel():
    x = np.array([0.0, 2.0, 4.9, 5.0, 5.1, 9.0, 10.2, 10.3, 30.0])
    positions = np.stack([x, np.zeros_like(x)], axis=1)
    assert select_keyframes(positions, 5.0).tolist() == [0, 4, 6, 8]  # strictly farther than 5 m
    assert select_keyframes(np.zeros((0, 3))).tolist() == []


def test_missing_and_extra_scan_files_are_reported(tmp_path, rng):
    folder = _write(tmp_path, "Town01-Ouster", rng)
    first = sorted((folder / "LiDAR").iterdir())[0]
    first.unlink()
    with pytest.raises(ValueError, match=r"Town01-Ouster: timestamps do not match.*1 rows"):
        load_sequence(folder)
    write_scan(first, _scans(rng, 1)[0])
    write_scan(folder / "LiDAR" / f"{T0 - 5}.bin", _scans(rng, 1)[0])
    with pytest.raises(ValueError, match="1 LiDAR/\\*.bin files are not in trajectory.csv"):
        load_sequence(folder)
    assert len(load_sequence(folder, check_files=False)) == 3


@pytest.mark.parametrize(
    "text, message",
    [
        ("timestamp,a,b\n1,2,3\n", "no column x or northing"),
        ("time,x,y\n1,2,3\n", "no column timestamp"),
        ("timestamp,x,y\n1.5e18,2,3\n", "is not an integer"),
        ("timestamp,x,y\n2,0,0\n1,0,0\n", "out-of-order timestamp 1"),
        ("timestamp,x,y\n1,0,0\n1,0,0\n", "duplicate timestamp"),
        ("timestamp,x,y\n1,nan,0\n", "non-finite x"),
        ("timestamp,x,y\n1,0\n", "line 2: 2 values, expected 3"),
        ("", "empty file"),
    ],
)
def test_bad_trajectory_csv_names_the_file_and_problem(tmp_path, text, message):
    folder = tmp_path / "Town01-Avia"
    folder.mkdir()
    (folder / "trajectory.csv").write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        load_sequence(folder, check_files=False)
    assert "trajectory.csv" in str(info.value)


def test_poses_csv_with_other_timestamps_is_rejected(tmp_path, rng):
    folder = _write(tmp_path, "Town01-Aeva", rng)
    rows = (folder / "poses.csv").read_text().splitlines()
    (folder / "poses.csv").write_text("\n".join(rows[:-1]) + "\n")
    with pytest.raises(ValueError, match="poses.csv: timestamps differ"):
        load_sequence(folder)


def test_writer_checks_everything_before_writing(tmp_path, rng):
    good = _scans(rng, 2)
    stamps = np.array([T0, T0 + 1])
    cases = [
        (stamps, [good[0], good[1][:100]], np.zeros((2, 2)), "must be \\(8192, 4\\)"),
        (stamps[::-1].copy(), good, np.zeros((2, 2)), "strictly increasing"),
        (stamps, good[:1], np.zeros((2, 2)), "1 scans for 2 timestamps"),
        (stamps, good, np.zeros((3, 2)), "positions must be"),
        (stamps.astype(float), good, np.zeros((2, 2)), "integer array"),
    ]
    nan_scan = good[0].copy()
    nan_scan[5, 2] = np.inf
    cases.append((stamps, [nan_scan, good[1]], np.zeros((2, 2)), "NaN/inf"))
    loud = good[1].copy()
    loud[0, 3] = 1.5
    cases.append((stamps, [good[0], loud], np.zeros((2, 2)), "intensity outside \\[0, 1\\]"))
    for stamps_, scans, positions, message in cases:
        with pytest.raises(ValueError, match=message):
            write_sequence(tmp_path / "Town01-Aeva", stamps_, scans, positions)
    assert not (tmp_path / "Town01-Aeva").exists()
    with pytest.raises(ValueError, match="not of the form"):
        write_sequence(tmp_path / "town", stamps, good, np.zeros((2, 2)))
