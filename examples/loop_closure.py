"""Loop closure on a stream of scans: query the place database, verify, then add the scan.

Streams benchmark folders (`<Place><NN>-<Sensor>`) in time order, one after the other (several
folders = several sessions or robots sharing one map), and prints every verified loop closure
with its relative pose. `LoopCloser.process` is the part a ROS 2 node wraps (docs/PLACES.md has
an rclpy sketch): one scan in metres and its stamp in, a loop closure or None out.

    python examples/loop_closure.py data/test/Town01-Ouster data/test/Town02-Velodyne \\
        --method solid --db /tmp/town.sqlite
    python examples/loop_closure.py runs/demo/data/test/Town01-Ouster --method helios-s \\
        --weights runs/demo/runs/helios-s --min-score 0.4
    python examples/loop_closure.py --bag Yard01.mcap --bag Yard02.mcap --method solid

A bag (`--bag`, the `bags` extra) is first prepared into benchmark folders (`helios prepare BAG`:
one per LiDAR topic, poses from /tf; `--prepared` keeps them for a rerun), then streamed alike.
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from helios_lpr.io import load_scan, load_sequence
from helios_lpr.places import Match, PlaceDatabase


@dataclass(frozen=True)
class LoopClosure:
    query_stamp_s: float
    sequence: str
    match: Match  # the verified place: id, sequence, stamp_s, score, relative_pose


class LoopCloser:
    """Per scan: query (own last ``exclude_recent_s`` left out), verify the top k, add the scan."""

    def __init__(
        self, db: PlaceDatabase, k: int = 5, min_score: float = 0.4, exclude_recent_s: float = 30.0
    ) -> None:
        self.db, self.k, self.min_score, self.exclude_recent_s = db, k, min_score, exclude_recent_s

    def process(
        self, scan_m: np.ndarray, stamp_s: float, sequence: str, pose: np.ndarray | None = None
    ) -> LoopClosure | None:
        matches = self.db.query(
            scan_m,
            k=self.k,
            exclude_recent_s=self.exclude_recent_s,
            sequence=sequence,
            verify=True,
            stamp_s=stamp_s,
        )
        self.db.add(scan_m, stamp_s, sequence, pose)
        if matches and matches[0].score is not None and matches[0].score >= self.min_score:
            return LoopClosure(stamp_s, sequence, matches[0])
        return None


def _yaw_deg(pose: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(pose[1, 0], pose[0, 0])))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("folders", nargs="*", type=Path, help="benchmark folders, streamed in turn")
    parser.add_argument("--bag", action="append", type=Path, default=[], help="ROS bag(s)")
    parser.add_argument("--prepared", type=Path, help="where bags are prepared (default: temp)")
    parser.add_argument("--db", type=Path, help="database file (default: a temporary one)")
    parser.add_argument("--method", default="solid", help="solid, scancontext, helios-s, ...")
    parser.add_argument("--weights", help="checkpoint or run folder (models)")
    parser.add_argument("-k", type=int, default=5, help="candidates verified per scan")
    parser.add_argument("--min-score", type=float, default=0.4, help="fitness to accept")
    parser.add_argument("--exclude-recent-s", type=float, default=30.0)
    args = parser.parse_args()
    if not args.folders and not args.bag:
        parser.error("give benchmark folders or --bag")
    with tempfile.TemporaryDirectory() as tmp:
        folders = list(args.folders)
        if args.bag:
            from helios_lpr.preparation.bags import benchmark_folders

            folders += benchmark_folders(args.bag, args.prepared or Path(tmp) / "prepared")
        path = args.db or Path(tmp) / "places.sqlite"
        with PlaceDatabase.open(path, method=args.method, weights=args.weights) as db:
            closer = LoopCloser(db, args.k, args.min_score, args.exclude_recent_s)
            for folder in folders:
                seq = load_sequence(folder)
                for row in np.argsort(seq.timestamps_ns, kind="stable"):
                    stamp_s = int(seq.timestamps_ns[row]) / 1e9
                    pose = None if seq.poses is None else seq.poses[row]
                    scan = load_scan(seq.scan_paths[row], "benchmark")
                    closure = closer.process(scan, stamp_s, seq.name, pose)
                    if closure is None:
                        continue
                    m = closure.match
                    x, y, z = m.relative_pose[:3, 3]
                    yaw = _yaw_deg(m.relative_pose)
                    print(
                        f"{seq.name} t={stamp_s:.1f} s -> place {m.id} ({m.sequence} "
                        f"t={m.stamp_s:.1f} s) fitness {m.score:.2f}, relative pose "
                        f"x={x:.2f} y={y:.2f} z={z:.2f} m yaw={yaw:.1f} deg"
                    )
            print(f"{len(db)} places in {path}")


if __name__ == "__main__":
    main()
