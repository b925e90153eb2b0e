"""Raw HeLiPR sequences: `<seq>/LiDAR/<Sensor>/<ns>.bin` paired with `LiDAR_GT/<Sensor>_gt.txt`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from helios_lpr.io.poses import load_helipr_gt, match_poses
from helios_lpr.io.records import name_stamp_ns
from helios_lpr.sensors.extrinsics import HELIPR_SENSORS


@dataclass
class RawSequence:
    """The scans of one sensor of a raw HeLiPR sequence, time-sorted.

    timestamps_ns: (N,) int64 from the file names; scan_paths: N paths; poses: (N, 4, 4) sensor
    poses in the local ENU frame (from ``LiDAR_GT``) or None; fmt: the ``load_scan`` format of the
    files.
    """

    sensor: str
    timestamps_ns: np.ndarray
    scan_paths: list[Path]
    poses: np.ndarray | None
    fmt: str

    def __len__(self) -> int:
        return len(self.scan_paths)


def load_raw_sequence(root: str | Path, sensor: str, with_poses: bool = True) -> RawSequence:
    """List ``<root>/LiDAR/<sensor>/*.bin`` and, with ``with_poses``, take each scan's GT pose by
    exact stamp. Raises ValueError naming the folder for a file name that is not a 19-digit stamp,
    no scans, or scans without a pose (no scan is skipped silently)."""
    root = Path(root)
    if sensor not in HELIPR_SENSORS:
        raise ValueError(f"unknown HeLiPR sensor {sensor!r}; known: {', '.join(HELIPR_SENSORS)}")
    folder = root / "LiDAR" / sensor
    paths = sorted(folder.glob("*.bin")) if folder.is_dir() else []
    if not paths:
        raise ValueError(f"{folder}: no .bin scans")
    stamps = [name_stamp_ns(path) for path in paths]
    odd = [path.name for path, stamp in zip(paths, stamps, strict=True) if stamp is None]
    if odd:
        raise ValueError(f"{folder}: {len(odd)} file names are not 19-digit ns stamps ({odd[:3]})")
    order = np.argsort(np.array(stamps, dtype=np.int64), kind="stable")
    timestamps = np.array(stamps, dtype=np.int64)[order]
    scan_paths = [paths[i] for i in order]
    poses = None
    if with_poses:
        gt_path = root / "LiDAR_GT" / f"{sensor}_gt.txt"
        gt_stamps, gt_poses = load_helipr_gt(gt_path)
        poses = match_poses(timestamps, gt_stamps, gt_poses, source=str(gt_path))
    return RawSequence(sensor, timestamps, scan_paths, poses, sensor.lower())
