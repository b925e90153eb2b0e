"""`helios prepare`: undistortion, the raw layouts, resumable and refusing half-written output."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from helios_lpr.geometry import invert_pose, pose_to_xyzquat
from helios_lpr.io import load_sequence, write_records
from helios_lpr.io.records import RECORD_DTYPES
from helios_lpr.preparation import (
    MARKER,
    PrepareOptions,
    Trajectory,
    discover,
    prepare,
    undistort,
)
from helios_lpr.preparation import pipeline as prepare_module

BASE_NS = 1_690_000_000_000_000_000
FRAME_NS = 100_000_000


def _drive(n: int, speed_m_s: float = 10.0, yaw_rate: float = 0.3) -> Trajectory:
    """Sensor poses every 10 ms: forward at `speed_m_s` while turning at `yaw_rate` rad/s."""
    t_s = np.arange(n) * 0.01
    yaw = yaw_rate * t_s
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 0], poses[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    poses[:, 1, 0], poses[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    poses[:, 0, 3] = speed_m_s * t_s
    poses[:, 1, 3] = 0.2 * np.sin(t_s)
    poses[:, 2, 3] = 1.8
    return Trajectory(BASE_NS + np.arange(n, dtype=np.int64) * 10_000_000, poses, "drive")


def test_undistort_moves_each_point_into_the_frame_of_the_stamp():
    rng = np.random.default_rng(0)
    trajectory = _drive(300)
    world = rng.uniform(-40, 40, (2000, 3))  # (N, 3) static points
    times_s = rng.uniform(0.0, 0.1, 2000)
    stamp = BASE_NS + 50 * 10_000_000
    at_fire = trajectory.interpolate(stamp + np.round(times_s * 1e9).astype(np.int64))
    inv = invert_pose(at_fire)  # (N, 4, 4) world -> sensor at each firing time
    distorted = np.einsum("nij,nj->ni", inv[:, :3, :3], world) + inv[:, :3, 3]
    truth_pose = invert_pose(trajectory.interpolate(np.array([stamp]))[0])
    truth = world @ truth_pose[:3, :3].T + truth_pose[:3, 3]
    before = np.linalg.norm(distorted - truth, axis=1)
    after = np.linalg.norm(undistort(distorted, times_s, stamp, trajectory) - truth, axis=1)
    assert before.max() > 0.5  # up to 1 m of travel in one sweep
    assert after.max() < 1e-6


def test_trajectory_interpolation_hits_the_knots_and_clamps_outside():
    trajectory = _drive(20)
    np.testing.assert_allclose(
        trajectory.interpolate(trajectory.stamps_ns), trajectory.poses, atol=1e-12
    )
    outside = trajectory.interpolate(np.array([BASE_NS - 10**9, BASE_NS + 10**12]))
    np.testing.assert_allclose(outside, trajectory.poses[[0, -1]], atol=1e-12)
    mid = trajectory.interpolate(np.array([BASE_NS + 5_000_000]))[0]
    np.testing.assert_allclose(mid[:3, 3], trajectory.poses[:2, :3, 3].mean(axis=0), atol=1e-12)


def test_trajectory_refuses_unsorted_stamps_naming_the_file():
    poses = np.tile(np.eye(4), (3, 1, 1))
    with pytest.raises(ValueError, match="gt.txt.*increase"):
        Trajectory(np.array([3, 2, 5]), poses, "gt.txt")


# --------------------------------------------------------------------------- synthetic raw trees
def _avia_records(rng: np.random.Generator, n: int = 3000) -> np.ndarray:
    rec = np.zeros(n, RECORD_DTYPES["avia"])
    rec["x"] = rng.uniform(5, 60, n)
    rec["y"] = rng.uniform(-20, 20, n)
    rec["z"] = rng.uniform(-2, 8, n)
    rec["reflectivity"] = rng.integers(0, 255, n)
    rec["tag"] = 0x10
    rec["line"] = rng.integers(0, 6, n)
    rec["offset_time"] = rng.integers(0, FRAME_NS, n)
    return rec


def _write_helipr(root: Path, sequence: str, frames: int, rng: np.random.Generator) -> None:
    """Avia frames every 100 ms, 3 m apart, and a LiDAR_GT file at 10 Hz."""
    stamps = BASE_NS + np.arange(frames, dtype=np.int64) * FRAME_NS
    for stamp in stamps:
        write_records(
            root / sequence / "LiDAR" / "Avia" / f"{stamp}.bin", _avia_records(rng), "avia"
        )
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 0, 3] = 3.0 * np.arange(frames)
    rows = pose_to_xyzquat(poses)
    gt = root / sequence / "LiDAR_GT" / "Avia_gt.txt"
    gt.parent.mkdir(parents=True, exist_ok=True)
    gt.write_text(
        "".join(
            f"{t} " + " ".join(f"{v:.9f}" for v in r) + "\n"
            for t, r in zip(stamps, rows, strict=True)
        )
    )


@pytest.fixture
def raw_tree(tmp_path):
    rng = np.random.default_rng(3)
    for sequence in ("Town01", "Town02"):
        _write_helipr(tmp_path / "raw", sequence, 6, rng)
    return tmp_path / "raw"


def test_prepare_writes_keyframed_benchmark_folders_with_poses(raw_tree, tmp_path):
    reports = prepare(raw_tree, tmp_path / "out", progress=False)
    assert [r.folder for r in reports] == ["Town01-Avia", "Town02-Avia"]
    sequence = load_sequence(tmp_path / "out" / "Town01-Avia")
    assert len(sequence.timestamps_ns) == 3  # 3 m steps, > 5 m: frames 0, 2, 4
    np.testing.assert_allclose(sequence.positions_m[:, 0], [0.0, 6.0, 12.0])
    assert sequence.poses is not None and sequence.poses.shape == (3, 4, 4)
    scan = np.fromfile(sequence.scan_paths[0], "<f4").reshape(-1, 4)
    assert scan.shape == (8192, 4) and np.abs(scan[:, :3]).max() <= 1.0
    azimuth = np.degrees(np.arctan2(scan[:, 1], scan[:, 0]))
    assert np.abs(azimuth).max() <= 35.2 + 1e-3  # the Livox FOV crop
    record = json.loads((tmp_path / "out" / "Town01-Avia" / MARKER).read_text())
    assert record["report"]["keyframes"] == 3 and record["options"]["keyframe_m"] == 5.0


def test_prepare_is_deterministic_for_a_seed(raw_tree, tmp_path):
    prepare(raw_tree, tmp_path / "a", progress=False)
    prepare(raw_tree, tmp_path / "b", progress=False, workers=2)
    for path in sorted((tmp_path / "a" / "Town02-Avia" / "LiDAR").glob("*.bin")):
        assert (
            path.read_bytes() == (tmp_path / "b" / "Town02-Avia" / "LiDAR" / path.name).read_bytes()
        )


def test_prepare_resumes_after_a_failure_and_skips_finished_folders(
    raw_tree, tmp_path, monkeypatch
):
    out = tmp_path / "out"
    real_points = prepare_module.prepare_points

    def failing(points, times_s, source, *args):
        if source.folder_name == "Town02-Avia":
            raise RuntimeError("killed")
        return real_points(points, times_s, source, *args)

    monkeypatch.setattr(prepare_module, "prepare_points", failing)
    with pytest.raises(RuntimeError, match="killed"):
        prepare(raw_tree, out, progress=False)
    assert (out / "Town01-Avia" / MARKER).is_file()
    assert not (out / "Town02-Avia").exists()  # nothing half-written under the final name
    assert not any((out / ".partial").iterdir())
    first = (out / "Town01-Avia" / "trajectory.csv").stat().st_mtime_ns

    monkeypatch.setattr(prepare_module, "prepare_points", real_points)
    reports = prepare(raw_tree, out, progress=False)
    assert [r.skipped for r in reports] == [True, False]
    assert (out / "Town01-Avia" / "trajectory.csv").stat().st_mtime_ns == first
    assert len(load_sequence(out / "Town02-Avia").timestamps_ns) == 3


def test_prepare_refuses_a_folder_it_did_not_finish(raw_tree, tmp_path):
    out = tmp_path / "out"
    (out / "Town02-Avia" / "LiDAR").mkdir(parents=True)  # half-written, no prepare.json
    with pytest.raises(ValueError, match="Town02-Avia.*no prepare.json"):
        prepare(raw_tree, out, progress=False)
    assert not (out / "Town01-Avia").exists()  # refused before any work


def test_prepare_refuses_a_folder_prepared_with_other_options(raw_tree, tmp_path):
    prepare(raw_tree, tmp_path / "out", progress=False)
    with pytest.raises(ValueError, match="prepared with"):
        prepare(raw_tree, tmp_path / "out", options=PrepareOptions(keyframe_m=3.0), progress=False)


def test_prepare_names_a_missing_ground_truth_file(raw_tree, tmp_path):
    (raw_tree / "Town01" / "LiDAR_GT" / "Avia_gt.txt").unlink()
    with pytest.raises(ValueError, match="Town01/LiDAR_GT/Avia_gt.txt: missing"):
        prepare(raw_tree, tmp_path / "out", progress=False)


def test_prepare_cli_writes_and_rejects_bad_input_with_exit_2(raw_tree, tmp_path):
    from helios_lpr.cli import app

    ok = CliRunner().invoke(
        app, ["prepare", str(raw_tree), "--out", str(tmp_path / "o"), "--no-progress"]
    )
    assert ok.exit_code == 0, ok.output
    assert "Town01-Avia: 3 keyframes of 6 scans, undistorted, written" in ok.output
    bad = CliRunner().invoke(
        app, ["prepare", str(tmp_path / "nothing"), "--out", str(tmp_path / "o2")]
    )
    assert bad.exit_code == 2 and "not a directory" in bad.output


# ------------------------------------------------------------------------------- MulRan, NCLT
def test_mulran_layout_maps_to_os1_folders_with_sensor_poses(tmp_path):
    rng = np.random.default_rng(1)
    seq = tmp_path / "KAIST01"
    stamps = BASE_NS + np.arange(4, dtype=np.int64) * FRAME_NS
    for stamp in stamps:
        rec = np.zeros(2000, RECORD_DTYPES["mulran"])
        for axis in "xyz":
            rec[axis] = rng.uniform(-30, 30, 2000)
        write_records(seq / "sensor_data" / "Ouster" / f"{stamp}.bin", rec, "mulran")
    pose_stamps = BASE_NS - 50_000_000 + np.arange(10, dtype=np.int64) * 50_000_000
    rows = [
        f"{t}," + ",".join(["1", "0", "0", f"{0.3 * i}", "0", "1", "0", "0", "0", "0", "1", "0"])
        for i, t in enumerate(pose_stamps)
    ]
    (seq / "global_pose.csv").write_text("\n".join(rows) + "\n")
    (source,) = discover(tmp_path, "mulran")
    assert source.folder_name == "KAIST01-OS1" and not source.timed
    pose = source.trajectory.interpolate(stamps[:1])[0]
    assert pose[0, 0] == pytest.approx(-1.0, abs=1e-3)  # mounted backwards (yaw 179.67 deg)
    assert pose[0, 3] == pytest.approx(0.3 + 1.7042, abs=1e-6)
    (report,) = prepare(
        tmp_path, tmp_path / "out", "mulran", PrepareOptions(keyframe_m=0.0), progress=False
    )
    assert report.keyframes == 4 and not report.undistorted


def test_nclt_layout_numbers_dates_and_drops_nan_ground_truth_rows(tmp_path):
    rng = np.random.default_rng(2)
    for date in ("2012-01-08", "2012-01-15"):
        folder = tmp_path / date / "velodyne_sync"
        utimes = 1_326_000_000_000_000 + np.arange(3) * 100_000
        for utime in utimes:
            rec = np.zeros(1500, RECORD_DTYPES["nclt"])
            for axis in "xyz":
                rec[axis] = rng.integers(16000, 24000, 1500)  # -20 .. +20 m
            write_records(folder / f"{utime}.bin", rec, "nclt")
        lines = [f"{u},{0.5 * i},0,0,0,0,0" for i, u in enumerate(utimes)]
        lines.insert(1, f"{utimes[0] + 50_000},nan,nan,nan,nan,nan,nan")
        (tmp_path / f"groundtruth_{date}.csv").write_text("\n".join(lines) + "\n")
    sources = discover(tmp_path, "nclt")
    assert [s.folder_name for s in sources] == ["NCLT01-HDL32", "NCLT02-HDL32"]
    assert sources[0].sequence == "2012-01-08" and len(sources[0].trajectory.stamps_ns) == 3
    assert sources[0].timestamps_ns[0] == 1_326_000_000_000_000_000  # us -> ns
    pose = sources[0].trajectory.interpolate(sources[0].timestamps_ns[:1])[0]
    assert np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3)) and np.linalg.det(pose[:3, :3]) > 0


@pytest.mark.slow
def test_simulate_raw_then_prepare_gives_the_direct_folders_back(tmp_path):
    from helios_lpr.io import list_sequences
    from helios_lpr.simulation import simulate
    from helios_lpr.simulation.presets import DatasetSpec, PlaceSpec

    spec = DatasetSpec(
        "mini", (PlaceSpec("test", "Town", "town", 1, 15.0, 110.0),), sensors=("Avia", "Velodyne")
    )
    root = simulate(spec, tmp_path / "sim", progress=False, write_raw=True)
    reports = prepare(root / "raw", tmp_path / "prep", progress=False)
    assert [r.folder for r in reports] == ["Town01-Avia", "Town01-Velodyne"]
    assert all(r.undistorted and r.outside_ground_truth == 0 for r in reports)
    direct = {s.name: s for s in list_sequences(root / "test")}
    for prepared in list_sequences(tmp_path / "prep"):
        reference = direct[prepared.name]
        assert abs(len(prepared.timestamps_ns) - len(reference.timestamps_ns)) <= 1
        gap = np.linalg.norm(prepared.positions_m[0] - reference.positions_m[0])
        assert gap < 1.0  # the same drive, keyframed the same way (within a frame of travel)


# ------------------------------------------------------------------- what a review found
def _rewrite_ground_truth(gt: Path, shift_x_m: float) -> None:
    rows = [line.split() for line in gt.read_text().splitlines()]
    moved = [f"{r[0]} {float(r[1]) + shift_x_m:.9f} {' '.join(r[2:])}\n" for r in rows]
    gt.write_text("".join(moved))


@pytest.mark.parametrize("change", ["poses moved", "scans deleted", "another drive"])
def test_a_source_changed_since_it_was_prepared_is_refused_not_skipped(raw_tree, tmp_path, change):
    out = tmp_path / "out"
    prepare(raw_tree, out, progress=False)
    before = (out / "Town01-Avia" / "LiDAR").iterdir()
    before = {p.name: p.read_bytes() for p in before}
    if change == "poses moved":
        _rewrite_ground_truth(raw_tree / "Town01" / "LiDAR_GT" / "Avia_gt.txt", 10.0)
    elif change == "scans deleted":
        for path in sorted((raw_tree / "Town01" / "LiDAR" / "Avia").glob("*.bin"))[1:3]:
            path.unlink()
    else:
        import shutil

        shutil.rmtree(raw_tree / "Town01")
        shutil.copytree(raw_tree / "Town02", raw_tree / "Town01")
        for path in (raw_tree / "Town01" / "LiDAR" / "Avia").glob("*.bin"):  # other recordings
            write_records(path, _avia_records(np.random.default_rng(9)), "avia")
    with pytest.raises(ValueError, match="Town01-Avia/prepare.json: prepared from .*changed"):
        prepare(raw_tree, out, progress=False)
    after = {p.name: p.read_bytes() for p in (out / "Town01-Avia" / "LiDAR").iterdir()}
    assert after == before


def _write_nclt_date(root: Path, date: str, rng: np.random.Generator) -> None:
    utimes = 1_326_000_000_000_000 + np.arange(3) * 100_000
    for utime in utimes:
        rec = np.zeros(1500, RECORD_DTYPES["nclt"])
        for axis in "xyz":
            rec[axis] = rng.integers(16000, 24000, 1500)
        write_records(root / date / "velodyne_sync" / f"{utime}.bin", rec, "nclt")
    lines = [f"{u},{0.5 * i},0,0,0,0,0" for i, u in enumerate(utimes)]
    (root / date / f"groundtruth_{date}.csv").write_text("\n".join(lines) + "\n")


def test_nclt_dates_prepared_one_at_a_time_keep_their_numbers(tmp_path):
    rng = np.random.default_rng(11)
    for date in ("2012-01-08", "2012-01-15", "2012-02-02"):
        _write_nclt_date(tmp_path / "raw", date, rng)
    out = tmp_path / "out"
    options = PrepareOptions(keyframe_m=0.0)
    # the middle date first, then the last, then the earliest is added
    for date in ("2012-01-15", "2012-02-02", "2012-01-08"):
        reports = prepare(tmp_path / "raw" / date, out, "nclt", options, progress=False)
        assert [r.skipped for r in reports] == [False]
    dates = {
        folder.name: json.loads((folder / MARKER).read_text())["sequence"]
        for folder in sorted(out.glob("NCLT*"))
    }
    assert dates == {
        "NCLT01-HDL32": "2012-01-15", "NCLT02-HDL32": "2012-02-02", "NCLT03-HDL32": "2012-01-08"
    }  # fmt: skip
    again = prepare(tmp_path / "raw", out, "nclt", options, progress=False)
    assert [r.skipped for r in again] == [True, True, True]  # all three, none twice


def _write_velodyne_drive(root: Path, time_of, rng: np.random.Generator) -> None:
    stamps = BASE_NS + np.arange(3, dtype=np.int64) * FRAME_NS
    for stamp in stamps:
        rec = np.zeros(2000, RECORD_DTYPES["velodyne"])
        for axis in "xyz":
            rec[axis] = rng.uniform(-30, 30, 2000)
        rec["time"] = time_of(rng.uniform(0.0, 0.1, 2000), stamp)
        write_records(root / "Town01" / "LiDAR" / "Velodyne" / f"{stamp}.bin", rec, "velodyne")
    poses = np.tile(np.eye(4), (len(stamps), 1, 1))
    poses[:, 0, 3] = 10.0 * np.arange(len(stamps))
    gt = root / "Town01" / "LiDAR_GT" / "Velodyne_gt.txt"
    gt.parent.mkdir(parents=True, exist_ok=True)
    rows = pose_to_xyzquat(poses)
    gt.write_text("".join(f"{t} " + " ".join(f"{v:.9f}" for v in r) + "\n"
                          for t, r in zip(stamps, rows, strict=True)))  # fmt: skip


@pytest.mark.parametrize(
    "unit", ["absolute seconds", "milliseconds", "shifted by 2 s"],
)
def test_firing_times_beyond_one_sweep_are_refused(tmp_path, unit):
    wrong = {
        "absolute seconds": lambda t, stamp: stamp * 1e-9 + t,
        "milliseconds": lambda t, stamp: t * 1000.0,
        "shifted by 2 s": lambda t, stamp: t + 2.0,
    }[unit]
    _write_velodyne_drive(tmp_path / "raw", wrong, np.random.default_rng(12))
    with pytest.raises(ValueError, match="Velodyne/.*bin: per-point firing times .* beyond one"):
        prepare(tmp_path / "raw", tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "Town01-Velodyne").exists()


def test_firing_times_within_one_sweep_are_undistorted(tmp_path):
    _write_velodyne_drive(tmp_path / "raw", lambda t, stamp: t, np.random.default_rng(12))
    (report,) = prepare(tmp_path / "raw", tmp_path / "out", progress=False)
    assert report.undistorted and report.keyframes == 3


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["--sensors", "Avia,Ouser"], "unknown sensor Ouser"),
        (["--keyframe-m", "nan"], "--keyframe-m must be a finite number"),
        (["--points", "1"], "--points must be >= 8"),
        (["--points", "7", "--voxel-search", "linear"], "--points must be >= 8"),
    ],
)
def test_prepare_cli_refuses_bad_options_in_one_line(raw_tree, tmp_path, arguments, message):
    from helios_lpr.cli import app

    out = tmp_path / "o"
    result = CliRunner().invoke(app, ["prepare", str(raw_tree), "--out", str(out), *arguments])
    assert result.exit_code == 2 and message in result.output, result.output
    assert result.output.count("\n") == 1 and not (out / "Town01-Avia").exists()


def test_eight_points_per_scan_still_work(raw_tree, tmp_path):
    reports = prepare(raw_tree, tmp_path / "o", options=PrepareOptions(n_points=8), progress=False)
    scan = np.fromfile(next((tmp_path / "o" / "Town01-Avia" / "LiDAR").iterdir()), "<f4")
    assert reports[0].keyframes == 3 and scan.shape == (32,)


def test_a_scan_name_too_long_for_a_stamp_is_refused_naming_it(raw_tree, tmp_path):
    first = sorted((raw_tree / "Town01" / "LiDAR" / "Avia").glob("*.bin"))[0]
    first.rename(first.with_name("1" * 25 + ".bin"))
    with pytest.raises(ValueError, match="1111111111111111111111111.bin is not a stamp"):
        prepare(raw_tree, tmp_path / "o", progress=False)


def test_a_rerun_removes_the_work_folders_a_killed_prepare_left(raw_tree, tmp_path):
    import os

    partial = tmp_path / "out" / ".partial"
    stale = partial / "Town01-Avia.999999999.x1y2z3" / "Town01-Avia" / "LiDAR"
    stale.mkdir(parents=True)
    (stale / "1.bin").write_bytes(b"half")
    live = partial / f"Town02-Avia.{os.getpid()}.abc"  # a process still running: kept
    live.mkdir()
    prepare(raw_tree, tmp_path / "out", progress=False)
    assert sorted(p.name for p in partial.iterdir()) == [live.name]
