"""ROS bag decoding (io.bags) per driver layout, streaming memory, and kiss-icp odometry drift.

1. Decode: for each driver layout one MCAP bag of `--messages` clouds of a realistic point count
   (SENSORS.md) is written in a temporary folder; `Bag.cloud` (deserialise + field-table decode +
   times + intensity) is timed against the reference of the same run, iterating the same
   messages' bytes without decoding (`Bag.messages`), and against `load_scan` of one raw HeLiPR
   file of the same points. Reported: scans/s and Mpts/s of the decode, ratio = decode / bytes.
2. Streaming memory: tracemalloc peak while decoding every message of the largest bag, against
   the size of one decoded message (a bounded stream holds about one message at a time).
3. Odometry (with --odometry): a simulated drive (`simulate --raw`, every 10 Hz frame) written as
   a bag, kiss-icp on its clouds against the true sensor poses: drift (end-point error / path
   length, 3-D and horizontal) and cost per scan (ratio: odometry / decode of the same scans).

    python benchmarks/bags.py [--messages 10] [--odometry] [--route-m 60]
"""

from __future__ import annotations

import argparse
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from helios_lpr.io.bag_export import LIVOX_CUSTOM, driver_records, random_raw_records
from helios_lpr.io.bag_writer import BagWriter
from helios_lpr.io.bags import open_bag
from helios_lpr.io.records import write_records

STAMP_NS = 1_690_000_000_000_000_000
# layout -> (raw HeLiPR layout it is made from, points per message)
LAYOUTS = {
    "ouster": ("ouster", 119_682),
    "ouster-native": ("ouster", 119_682),
    "velodyne": ("velodyne", 28_800),
    LIVOX_CUSTOM: ("avia", 12_320),
    "livox2": ("avia", 12_320),
    "aeva": ("aeva29", 68_301),
    "hesai": ("velodyne", 28_800),
    "robosense": ("velodyne", 28_800),
    "nebula": ("velodyne", 28_800),
}


def write_bag(path: Path, layout: str, messages: int, rng: np.random.Generator) -> np.ndarray:
    fmt, n = LAYOUTS[layout]
    records = random_raw_records(fmt, n, rng)
    with BagWriter(path, "mcap") as bag:
        for k in range(messages):
            stamp = STAMP_NS + k * 100_000_000
            packed = driver_records(records, fmt, layout, stamp)
            if layout == LIVOX_CUSTOM:
                bag.livox_custom("/points", stamp, "livox_frame", stamp, packed)
            else:
                bag.pointcloud2("/points", stamp, "lidar", packed)
    return records


def time_decode(path: Path, passes: int = 3) -> tuple[float, float, int]:
    """(seconds decoding all messages, seconds iterating their bytes, messages): the fastest of
    `passes` alternating passes (load drift on a shared machine hits both alike)."""
    decode, plain = [], []
    with open_bag(path) as bag:
        for _ in range(passes):
            start = time.perf_counter()
            count = sum(1 for _ in bag.messages(["/points"]))
            plain.append(time.perf_counter() - start)
            start = time.perf_counter()
            for i, (topic, kind, raw) in enumerate(bag.messages(["/points"])):
                bag.cloud(topic, kind, raw, i)
            decode.append(time.perf_counter() - start)
    return min(decode), min(plain), count


def time_load_scan(folder: Path, fmt: str, records: np.ndarray, repeats: int) -> float:
    from helios_lpr.io import load_scan

    path = write_records(folder / f"{STAMP_NS}.bin", records, fmt)
    start = time.perf_counter()
    for _ in range(repeats):
        load_scan(path, fmt)
    return (time.perf_counter() - start) / repeats


def decode_table(messages: int) -> Path:
    rng = np.random.default_rng(0)
    folder = Path(tempfile.mkdtemp(prefix="helios-bags-"))
    print("| layout | points | scans/s | Mpts/s | bytes-only scans/s | ratio | load_scan ms |")
    print("|---|---|---|---|---|---|---|")
    for layout, (fmt, n) in LAYOUTS.items():
        path = folder / layout
        records = write_bag(path, layout, messages, rng)
        decode_s, bytes_s, count = time_decode(path)
        raw_ms = time_load_scan(folder / layout, fmt, records, messages) * 1e3
        print(
            f"| {layout} | {n:,} | {count / decode_s:.1f} | {count * n / decode_s / 1e6:.1f} | "
            f"{count / bytes_s:.0f} | {decode_s / bytes_s:.1f} | {raw_ms:.2f} |"
        )
    return folder


def streaming_memory(folder: Path, messages: int) -> None:
    """tracemalloc peak while decoding an Ouster bag of `messages` and of 4 x `messages`."""
    rng = np.random.default_rng(1)
    for count in (messages, 4 * messages):
        path = folder / f"stream_{count}"
        write_bag(path, "ouster", count, rng)
        with open_bag(path) as bag:
            tracemalloc.start()
            one = 0
            for i, (topic, kind, raw) in enumerate(bag.messages(["/points"])):
                cloud = bag.cloud(topic, kind, raw, i)
                one = max(one, len(raw) + cloud.points.nbytes + cloud.times_s.nbytes)
            _, peak = tracemalloc.get_traced_memory()
            tracemalloc.stop()
        size_mb = sum(p.stat().st_size for p in path.iterdir()) / 1e6
        print(
            f"streaming {count} ouster messages ({size_mb:.0f} MB bag): "
            f"tracemalloc peak {peak / 1e6:.1f} MB, one message (bytes + decoded) "
            f"{one / 1e6:.1f} MB, peak / one = {peak / one:.1f}"
        )


def odometry(route_m: float, sensors: tuple[str, ...]) -> None:
    from helios_lpr.io.bag_export import write_raw_sequence_bag
    from helios_lpr.io.poses import load_helipr_gt
    from helios_lpr.preparation.odometry import kiss_icp_poses
    from helios_lpr.simulation import simulate
    from helios_lpr.simulation.presets import DatasetSpec, PlaceSpec

    folder = Path(tempfile.mkdtemp(prefix="helios-odometry-"))
    place = PlaceSpec("test", "Town", "town", 1, route_m, max(150.0, route_m + 90.0))
    spec = DatasetSpec("odometry", (place,), sensors=sensors, keyframe_m=0.05)  # every frame
    root = simulate(spec, folder / "sim", progress=False, write_raw=True)
    bag_path = write_raw_sequence_bag(root / "raw" / "Town01", folder / "Town01", "mcap")
    print("\n| sensor | scans | path m | drift 3-D % | drift xy % | odometry ms/scan | "
          "decode ms/scan | ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for name in sensors:
        with open_bag(bag_path) as bag:
            start = time.perf_counter()
            clouds = [
                (c.stamp_ns, c.points, c.times_s)
                for c in (bag.cloud(t, k, raw, i) for i, (t, k, raw)
                          in enumerate(bag.messages([f"/{name.lower()}/points"])))
            ]  # fmt: skip
            decode_s = time.perf_counter() - start
        start = time.perf_counter()
        stamps, poses = kiss_icp_poses(clouds, threads=1)
        odometry_s = time.perf_counter() - start
        gt_path = root / "raw" / "Town01" / "LiDAR_GT" / f"{name}_gt.txt"
        gt_stamps, gt_poses = load_helipr_gt(gt_path)
        truth = dict(zip(gt_stamps.tolist(), gt_poses, strict=True))
        true = np.stack([truth[int(s)] for s in stamps])
        true = np.linalg.inv(true[0]) @ true  # (K, 4, 4) in the first scan's frame
        length = float(np.sum(np.linalg.norm(np.diff(true[:, :3, 3], axis=0), axis=1)))
        error = poses[-1, :3, 3] - true[-1, :3, 3]
        n = len(stamps)
        print(
            f"| {name} | {n} | {length:.1f} | {100 * np.linalg.norm(error) / length:.2f} | "
            f"{100 * np.linalg.norm(error[:2]) / length:.2f} | {1e3 * odometry_s / n:.1f} | "
            f"{1e3 * decode_s / n:.1f} | {odometry_s / decode_s:.1f} |"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=10)
    parser.add_argument("--odometry", action="store_true")
    parser.add_argument("--route-m", type=float, default=60.0)
    parser.add_argument("--sensors", default="Velodyne,Ouster")
    args = parser.parse_args()
    folder = decode_table(args.messages)
    print()
    streaming_memory(folder, args.messages)
    if args.odometry:
        odometry(args.route_m, tuple(args.sensors.split(",")))


if __name__ == "__main__":
    main()
