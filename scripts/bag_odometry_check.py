"""Issue 28 acceptance: the evaluation table from kiss-icp poses beside the true-pose table.

A place of the simulator is driven in --sessions sessions with every 10 Hz frame kept
(`simulate --raw`, one LiDAR). Each session is written twice as an MCAP bag in its driver's layout:
once WITH the ground truth on /tf and once WITHOUT any poses (what a robot without localisation
records). Then:

- `helios prepare bags_tf/*.mcap` (poses from /tf: the truth) and
  `helios prepare bags_no_poses/*.mcap --odometry kiss-icp` (poses from LiDAR odometry on the bag's
  own clouds and firing times). kiss-icp's poses decide the 5 m keyframes and the undistortion;
  its world frame is each session's first scan, so the sessions do not share a frame.
- Odometry quality per session: end-point drift (3-D and x/y, % of path length) of the kiss-icp
  keyframe poses against the true sensor poses at the same stamps, both in the first scan's frame.
- Ground truth of the evaluation = the TRUE poses in both cases. The kiss-icp folders keep their
  own scans (kiss-icp keyframes, kiss-icp undistortion) but are given the true sensor poses at their
  keyframe stamps (trajectory.csv, poses.csv; the raw tree's LiDAR_GT, one pose per scan stamp) in
  a copy, `kiss_truth/`, whose scan files are hard links; kiss-icp's poses stay in
  `kiss/<folder>/poses.csv`. So the positives (overlap > 0.5, from `helios overlap` on each root's
  own scans placed with the true poses) are honest, and what differs between the two tables is
  only what odometry changes: which scans are keyframes, and how they are undistorted.
- `helios overlap` and `helios evaluate --method M --pair <session 01>:<session k>` (k = 2..) on
  `truth/` and on `kiss_truth/`; the two tables are printed side by side (AR@1/AR@5, per pair).

    python scripts/bag_odometry_check.py [--sessions 2] [--route-m 120] [--sensor Velodyne]
        [--method solid] [--out DIR]

Example (the numbers in docs/ROBOT.md):

    OMP_NUM_THREADS=1 python scripts/bag_odometry_check.py --sessions 3 --route-m 150 \\
        --out /tmp/odometry_check
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def simulate_drive(out: Path, sessions: int, route_m: float, sensor: str) -> Path:
    """Raw tree with every 10 Hz frame (keyframe_m 0.05): kiss-icp needs the whole sequence."""
    from helios_lpr.simulation import simulate
    from helios_lpr.simulation.presets import DatasetSpec, PlaceSpec

    place = PlaceSpec("test", "Town", "town", sessions, route_m, max(150.0, route_m))
    spec = DatasetSpec("odometry", (place,), sensors=(sensor,), keyframe_m=0.05)
    return simulate(spec, out / "sim", progress=False, write_raw=True) / "raw"


def write_bags(raw: Path, out: Path, sessions: int) -> tuple[list[Path], list[Path]]:
    from helios_lpr.io.bag_export import write_raw_sequence_bag

    with_tf, without = [], []
    for s in range(1, sessions + 1):
        name = f"Town{s:02d}"
        with_tf.append(write_raw_sequence_bag(raw / name, out / "bags_tf" / f"{name}.mcap", "mcap"))
        without.append(
            write_raw_sequence_bag(
                raw / name, out / "bags_no_poses" / f"{name}.mcap", "mcap", tf=False
            )
        )
    return with_tf, without


def cli(*arguments: str) -> tuple[str, float]:
    from typer.testing import CliRunner

    from helios_lpr.cli import app

    start = time.perf_counter()
    result = CliRunner().invoke(app, list(arguments))
    seconds = time.perf_counter() - start
    if result.exit_code != 0:
        raise SystemExit(f"helios {' '.join(arguments)}:\n{result.output}")
    return result.output, seconds


def true_poses(raw: Path, folder: str) -> dict[int, np.ndarray]:
    from helios_lpr.io.poses import load_helipr_gt

    session, sensor = folder.split("-")
    stamps, poses = load_helipr_gt(raw / session / "LiDAR_GT" / f"{sensor}_gt.txt")
    return dict(zip(stamps.tolist(), poses, strict=True))


def with_true_poses(kiss: Path, out: Path, raw: Path) -> None:
    """`out/<folder>`: kiss's scans (hard links), trajectory.csv/poses.csv from the truth."""
    from helios_lpr.geometry import pose_to_xyzquat
    from helios_lpr.io import list_sequences
    from helios_lpr.io.benchmark import write_poses_csv, write_trajectory

    for sequence in list_sequences(kiss):
        folder = out / sequence.name
        (folder / "LiDAR").mkdir(parents=True)
        for path in sequence.scan_paths:
            os.link(path, folder / "LiDAR" / path.name)
        truth = true_poses(raw, sequence.name)
        poses = np.stack([truth[int(t)] for t in sequence.timestamps_ns])
        write_trajectory(folder / "trajectory.csv", sequence.timestamps_ns, poses[:, :2, 3])
        write_poses_csv(folder / "poses.csv", sequence.timestamps_ns, pose_to_xyzquat(poses))


def drift(kiss: Path, raw: Path) -> list[dict]:
    """Per folder: keyframes, path length and end-point error of kiss-icp's keyframe poses."""
    from helios_lpr.io import list_sequences

    rows = []
    for sequence in list_sequences(kiss):
        truth = true_poses(raw, sequence.name)
        true = np.stack([truth[int(t)] for t in sequence.timestamps_ns])
        true = np.linalg.inv(true[0]) @ true  # in the first keyframe's frame
        odo = np.linalg.inv(sequence.poses[0]) @ sequence.poses
        length = float(np.linalg.norm(np.diff(true[:, :3, 3], axis=0), axis=1).sum())
        error = odo[-1, :3, 3] - true[-1, :3, 3]
        rows.append({
            "folder": sequence.name,
            "keyframes": len(sequence),
            "path_m": length,
            "drift_3d_pct": 100.0 * float(np.linalg.norm(error)) / length,
            "drift_xy_pct": 100.0 * float(np.linalg.norm(error[:2])) / length,
            "z_error_m": float(error[2]),
        })  # fmt: skip
    return rows


def evaluate(root: Path, sensor: str, sessions: int, method: str) -> tuple[dict, float]:
    """`helios overlap` + `helios evaluate` on root; -> (pair -> recall list, seconds)."""
    overlap = root / "overlap_Town.npz"
    _, overlap_s = cli("overlap", str(root), "--place", "Town", "--out", str(overlap))
    pairs = []
    for s in range(2, sessions + 1):
        pairs += ["--pair", f"Town01-{sensor}:Town{s:02d}-{sensor}"]
    report = root / "evaluation.json"
    _, evaluate_s = cli(
        "evaluate", str(root), "--place", "Town", "--overlap", str(overlap), "--method", method,
        *pairs, "--json", str(report),
    )  # fmt: skip
    recall = {f"{p['database']}:{p['query']}": p["recall"] for p in
              json.loads(report.read_text())["pairs"]}  # fmt: skip
    return recall, overlap_s + evaluate_s


def _ar(recall: list[float] | None) -> str:
    return "-" if recall is None else f"{recall[0]:.3f}/{recall[4]:.3f}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sessions", type=int, default=2, help="sessions of the place (>= 2)")
    parser.add_argument("--route-m", type=float, default=120.0, help="route length per session")
    parser.add_argument("--sensor", default="Velodyne", help="one HeLiPR sensor")
    parser.add_argument("--method", default="solid", help="evaluate --method: solid, scancontext")
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: a temp dir)")
    args = parser.parse_args()
    if args.sessions < 2:
        parser.error("--sessions must be at least 2 (session 01 is the database)")
    out = args.out or Path(tempfile.mkdtemp(prefix="helios-odometry-"))
    if out.exists() and any(out.iterdir()):
        parser.error(f"{out}: not empty; give a new folder")
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    raw = simulate_drive(out, args.sessions, args.route_m, args.sensor)
    with_tf, without = write_bags(raw, out, args.sessions)
    setup_s = time.perf_counter() - start
    scans = sum(len(list((raw / b.stem / "LiDAR" / args.sensor).glob("*.bin"))) for b in with_tf)
    _, truth_s = cli("prepare", *map(str, with_tf), "--out", str(out / "truth"), "--no-progress")
    _, kiss_s = cli("prepare", *map(str, without), "--out", str(out / "kiss"), "--odometry",
                    "kiss-icp", "--no-progress")  # fmt: skip
    with_true_poses(out / "kiss", out / "kiss_truth", raw)
    odometry = drift(out / "kiss", raw)
    tables = {}
    for name in ("truth", "kiss_truth"):
        tables[name], _ = evaluate(out / name, args.sensor, args.sessions, args.method)
    shutil.rmtree(out / "sim" / "test", ignore_errors=True)  # the simulator's own benchmark copy

    print(
        f"{args.sessions} sessions x {args.route_m:.0f} m, {args.sensor}, {scans} scans in the "
        f"bags; simulate + bags {setup_s:.0f} s; prepare from /tf {truth_s:.1f} s, with kiss-icp "
        f"{kiss_s:.1f} s ({1000 * (kiss_s - truth_s) / scans:.1f} ms/scan more); files in {out}"
    )
    print(
        "\n| folder | keyframes (kiss-icp) | keyframes (truth) | same stamps | path m | "
        "drift 3-D % | drift x/y % | z error m |\n|---|---|---|---|---|---|---|---|"
    )
    from helios_lpr.io import load_sequence

    for row in odometry:
        true_stamps = load_sequence(out / "truth" / row["folder"]).timestamps_ns
        kiss_stamps = load_sequence(out / "kiss" / row["folder"]).timestamps_ns
        same = len(np.intersect1d(true_stamps, kiss_stamps))
        print(
            f"| {row['folder']} | {row['keyframes']} | {len(true_stamps)} | {same} | "
            f"{row['path_m']:.1f} | "
            f"{row['drift_3d_pct']:.2f} | {row['drift_xy_pct']:.2f} | {row['z_error_m']:+.2f} |"
        )
    print(
        f"\nhelios evaluate --method {args.method}, ground truth from the true poses in both "
        "(AR@1/AR@5):\n\n| pair (database:query) | poses from /tf (truth) | poses from kiss-icp |"
        "\n|---|---|---|"
    )
    for pair, recall in tables["truth"].items():
        print(f"| {pair} | {_ar(recall)} | {_ar(tables['kiss_truth'].get(pair))} |")


if __name__ == "__main__":
    main()
