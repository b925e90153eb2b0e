"""Ground-truth pose readers (HeLiPR, MulRan, KITTI) and pairing of scans with poses by stamp.

All return 4x4 float64 poses; stamps stay exact int64 nanoseconds. Columns may be separated by
commas and/or whitespace; a non-numeric first line is taken as a header and skipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from helios_lpr.geometry import pose_from_rows, pose_from_xyzquat
from helios_lpr.io.tables import ANY_DELIMITER, parse_float, parse_int64, read_numeric_rows


def load_helipr_gt(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """HeLiPR ``LiDAR_GT/<Sensor>_gt.txt`` (``t_ns x y z qx qy qz qw``, sensor pose in the local ENU
    frame) -> (timestamps_ns (N,) int64, poses (N, 4, 4))."""
    path = Path(path)
    rows = read_numeric_rows(path, 8, ANY_DELIMITER)
    stamps = parse_int64(path, rows[:, 0])
    return stamps, _poses(path, pose_from_xyzquat, parse_float(path, rows[:, 1:], "pose value"))


def load_mulran_poses(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """MulRan ``global_pose.csv`` (``t_ns``, row-major 3x4 base pose) -> (stamps, poses).

    MulRan has more poses than scans; pair them with `nearest_poses`.
    """
    path = Path(path)
    rows = read_numeric_rows(path, 13, ANY_DELIMITER)
    stamps = parse_int64(path, rows[:, 0])
    return stamps, _poses(path, pose_from_rows, parse_float(path, rows[:, 1:], "pose value"))


def load_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI ``poses/NN.txt`` (12 values per line, row-major 3x4 camera-0 poses) -> (N, 4, 4)."""
    path = Path(path)
    rows = read_numeric_rows(path, 12, ANY_DELIMITER)
    return _poses(path, pose_from_rows, parse_float(path, rows, "pose value"))


def match_poses(
    scan_stamps_ns: np.ndarray, pose_stamps_ns: np.ndarray, poses: np.ndarray, source: str = "poses"
) -> np.ndarray:
    """Poses whose stamp equals each scan stamp exactly (HeLiPR GT) -> (M, 4, 4); ValueError listing
    the scans without a pose (a scan is never skipped silently)."""
    order = np.argsort(pose_stamps_ns, kind="stable")
    sorted_stamps = np.asarray(pose_stamps_ns, dtype=np.int64)[order]
    scan_stamps = np.asarray(scan_stamps_ns, dtype=np.int64)
    if len(sorted_stamps) == 0:
        raise ValueError(f"{source}: no poses")
    where = np.minimum(np.searchsorted(sorted_stamps, scan_stamps), len(sorted_stamps) - 1)
    found = sorted_stamps[where] == scan_stamps
    if not np.all(found):
        missing = scan_stamps[~found][:3].tolist()
        raise ValueError(
            f"{source}: no pose with the stamp of {int(np.sum(~found))} scans (first {missing})"
        )
    return np.asarray(poses)[order[where]]


def nearest_poses(
    scan_stamps_ns: np.ndarray,
    pose_stamps_ns: np.ndarray,
    poses: np.ndarray,
    max_gap_ns: int | None = 100_000_000,
    source: str = "poses",
) -> np.ndarray:
    """Pose of the nearest stamp for each scan (MulRan) -> (M, 4, 4); ValueError when a scan's
    nearest pose is farther than ``max_gap_ns`` (None: no limit)."""
    order = np.argsort(pose_stamps_ns, kind="stable")
    sorted_stamps = np.asarray(pose_stamps_ns, dtype=np.int64)[order]
    if len(sorted_stamps) == 0:
        raise ValueError(f"{source}: no poses")
    scan_stamps = np.asarray(scan_stamps_ns, dtype=np.int64)
    right = np.minimum(np.searchsorted(sorted_stamps, scan_stamps), len(sorted_stamps) - 1)
    left = np.maximum(right - 1, 0)
    gap_left = np.abs(scan_stamps - sorted_stamps[left])
    gap_right = np.abs(sorted_stamps[right] - scan_stamps)
    nearest = np.where(gap_right < gap_left, right, left)
    gap = np.minimum(gap_left, gap_right)
    if max_gap_ns is not None and np.any(gap > max_gap_ns):
        worst = int(np.argmax(gap))
        raise ValueError(
            f"{source}: scan {scan_stamps[worst]} is {gap[worst] / 1e9:.3f} s from the nearest "
            "pose "
            f"(limit {max_gap_ns / 1e9:.3f} s)"
        )
    return np.asarray(poses)[order[nearest]]


def _poses(path: Path, build, values: np.ndarray) -> np.ndarray:
    try:
        return build(values)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None
