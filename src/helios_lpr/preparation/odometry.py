"""LiDAR odometry with kiss-icp (the `odometry` extra) for recordings without poses.

Each scan is registered to kiss-icp's local map with its per-point firing times. kiss-icp
normalises the times of a scan to u in [0, 1] (first to last point) and deskews to the last
point, so the pose it returns is the sensor pose at the latest firing time. The pose at the scan
stamp (u0 = -t_min / (t_max - t_min)) is interpolated between the previous and the new pose (the
motion kiss-icp assumes over the sweep; slerp + linear). Scans without times are registered as
they are. The world frame is the sensor frame of the first scan.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def kiss_icp_poses(
    clouds: Iterable[tuple[int, np.ndarray, np.ndarray | None]],
    max_range_m: float = 100.0,
    threads: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """(stamp ns, (N, >=3) points m, (N,) times s after the stamp or None) per scan, in time order
    -> (stamps (K,) int64, poses (K, 4, 4) sensor -> first-scan frame).

    threads: kiss-icp's worker threads (0: all cores).
    """
    odometry = _kiss_icp(max_range_m, threads)
    stamps, poses = [], []
    for stamp_ns, points, times_s in clouds:
        xyz = np.ascontiguousarray(points[:, :3], np.float64)  # (N, 3)
        times = np.zeros(len(xyz)) if times_s is None else np.asarray(times_s, np.float64)
        odometry.register_frame(xyz, times)
        stamps.append(int(stamp_ns))
        poses.append(_pose_at_stamp(odometry.last_pose, odometry.last_delta, times))
    if not stamps:
        raise ValueError("kiss-icp odometry: no scans")
    return np.array(stamps, np.int64), np.stack(poses)


def _pose_at_stamp(end: np.ndarray, delta: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """The pose at time 0 of a scan whose pose at its latest point is `end` (4x4), moving by
    `delta` over its first-to-last span."""
    from helios_lpr.preparation.undistort import Trajectory

    span = float(times_s.max() - times_s.min()) if len(times_s) else 0.0
    if span <= 0.0:
        return end.copy()
    u0 = -float(times_s.min()) / span  # 0 when the first point fires at the stamp
    start = end @ np.linalg.inv(delta)  # the pose at the first point
    knots = Trajectory(np.array([0, 1_000_000_000]), np.stack([start, end]), "kiss-icp")
    if 0.0 <= u0 <= 1.0:
        return knots.interpolate(np.array([round(u0 * 1e9)]))[0]
    return end.copy()  # the stamp outside the sweep: keep kiss-icp's pose


def _kiss_icp(max_range_m: float, threads: int):
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError:  # pragma: no cover - depends on the install
        raise ValueError(
            "--odometry kiss-icp needs the `odometry` extra: pip install 'helios-lpr[odometry]'"
        ) from None
    config = KISSConfig()
    config.data.max_range = float(max_range_m)
    config.data.deskew = True
    config.mapping.voxel_size = float(max_range_m) / 100.0  # kiss-icp's own default rule
    config.registration.max_num_threads = int(threads)
    return KissICP(config)
