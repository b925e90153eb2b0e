"""Issue 28 acceptance: `helios loops` on a simulated multi-session recording finds the revisits.

A place of the simulator is driven in `--sessions` sessions (`simulate --raw`, one LiDAR), each
session written as an MCAP bag in its driver's layout with the ground truth as /tf, or with
`--one-bag` all sessions one after another in ONE bag (`Town01.mcap`: one topic, one sequence
`Town01-<Sensor>`, the sessions a day apart in its stamps, as a robot recording its days into one
file); `helios loops` over the bag(s) in session order (SOLID descriptors unless --method, GICP
verification) writes CSV, g2o, a bag of closures (PoseGraphEdge + LIO-SAM pairs), the PNG and the
HTML report. Against the true sensor positions (the prepared folders' poses.csv, from /tf):

- a closure is true when query and match are within --radius-m (default 10 m);
- precision = true verified / verified; recall = queries with a true verified closure / queries
  with any earlier place (other session, or own session older than 30 s) within the radius;
- the CSV and g2o files are read back (row and edge counts agree), and the bag's two topics
  counted (PoseGraphEdge = closures, LIO-SAM pairs = verified).

    python scripts/loops_check.py [--sessions 3] [--route-m 200] [--sensor Ouster] [--one-bag]
        [--out DIR]

Examples (the numbers in docs/ROBOT.md):

    OMP_NUM_THREADS=1 python scripts/loops_check.py --sessions 3 --route-m 200
    OMP_NUM_THREADS=1 python scripts/loops_check.py --sessions 3 --route-m 200 --one-bag
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import numpy as np


def simulate_bags(
    out: Path, sessions: int, route_m: float, sensor: str, one_bag: bool = False
) -> list[Path]:
    from helios_lpr.io.bag_export import write_raw_sequence_bag, write_raw_sessions_bag
    from helios_lpr.simulation import simulate
    from helios_lpr.simulation.presets import DatasetSpec, PlaceSpec

    place = PlaceSpec("test", "Town", "town", sessions, route_m, max(150.0, route_m))
    root = simulate(DatasetSpec("loops", (place,), sensors=(sensor,)), out / "sim",
                    progress=False, write_raw=True)  # fmt: skip
    names = [f"Town{s:02d}" for s in range(1, sessions + 1)]
    if one_bag:
        return [write_raw_sessions_bag([root / "raw" / n for n in names], out / "Town01.mcap",
                                       "mcap")]  # fmt: skip
    return [
        write_raw_sequence_bag(root / "raw" / f"Town{s:02d}", out / f"Town{s:02d}.mcap", "mcap")
        for s in range(1, sessions + 1)
    ]


def positions(prepared: Path) -> dict[tuple[str, int], np.ndarray]:
    from helios_lpr.io import list_sequences

    out = {}
    for sequence in list_sequences(prepared):
        for stamp, pose in zip(sequence.timestamps_ns, sequence.poses, strict=True):
            out[(sequence.name, int(stamp))] = pose[:3, 3]
    return out


def score(rows: list[dict], where: dict, radius_m: float, exclude_s: float = 30.0) -> dict:
    keys = sorted(where, key=lambda key: (int(key[0][4:6]), key[1]))  # session, then time
    verified = [r for r in rows if r["verified"] == "1"]

    def distance(row: dict) -> float:
        a = where[(row["query_sequence"], int(row["query_stamp_ns"]))]
        b = where[(row["match_sequence"], int(row["match_stamp_ns"]))]
        return float(np.linalg.norm(a - b))

    true_verified = {(r["query_sequence"], int(r["query_stamp_ns"])) for r in verified
                     if distance(r) <= radius_m}  # fmt: skip
    revisits = 0
    for i, key in enumerate(keys):
        earlier = [k for k in keys[:i] if k[0] != key[0] or key[1] - k[1] > exclude_s * 1e9]
        if any(np.linalg.norm(where[k] - where[key]) <= radius_m for k in earlier):
            revisits += 1
    return {
        "scans": len(keys),
        "closures": len(rows),
        "verified": len(verified),
        "true_verified": len(true_verified),
        "revisits": revisits,
        "precision": len(true_verified) / len(verified) if verified else float("nan"),
        "recall": len(true_verified) / revisits if revisits else float("nan"),
        "rejected_true": sum(1 for r in rows if r["verified"] == "0" and distance(r) <= radius_m),
    }


def main() -> None:
    from typer.testing import CliRunner

    from helios_lpr.cli import app

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sessions", type=int, default=3)
    parser.add_argument("--route-m", type=float, default=200.0)
    parser.add_argument("--sensor", default="Ouster")
    parser.add_argument("--method", default="solid")
    parser.add_argument("--min-fitness", type=float, default=0.5)
    parser.add_argument("--radius-m", type=float, default=10.0)
    parser.add_argument("--one-bag", action="store_true", help="all sessions in one bag")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="helios-loops-"))
    start = time.perf_counter()
    bags = simulate_bags(out, args.sessions, args.route_m, args.sensor, args.one_bag)
    simulated_s = time.perf_counter() - start
    files = [out / f"closures.{suffix}" for suffix in ("csv", "g2o", "mcap")]
    arguments = ["loops", *map(str, bags), "--db", str(out / "town.sqlite"), "--method",
                 args.method, "--min-fitness", str(args.min_fitness), "--plot",
                 str(out / "closures.png"), "--report", str(out / "report"),
                 "--no-progress"]  # fmt: skip
    for path in files:
        arguments += ["--out", str(path)]
    start = time.perf_counter()
    result = CliRunner().invoke(app, arguments)
    loops_s = time.perf_counter() - start
    if result.exit_code != 0:
        raise SystemExit(result.output)
    with files[0].open() as handle:
        rows = list(csv.DictReader(handle))
    from helios_lpr.io.bags import open_bag
    from helios_lpr.places.loops import read_closures_csv, read_g2o

    closures = read_closures_csv(files[0])  # the loaders of the library
    vertices, edges = read_g2o(files[1])
    verified_poses = [c.relative_pose for c in closures if c.verified]
    worst = max((float(np.abs(e[2] - pose).max()) for e, pose in
                 zip(edges, verified_poses, strict=True)), default=0.0)  # fmt: skip
    with open_bag(files[2]) as bag:
        topics = {topic: count for topic, (_, count) in bag.topics().items()}
    numbers = score(rows, positions(out / "town_prepared"), args.radius_m)
    print(result.output.strip())
    print(f"bags: {', '.join(b.name for b in bags)}; simulate + bags {simulated_s:.0f} s, loops "
          f"{loops_s:.0f} s; CSV rows {len(closures)}; g2o vertices {len(vertices)}, edges "
          f"{len(edges)} (= verified {numbers['verified']}; edge poses = CSV poses within "
          f"{worst:.1e}); closure bag {topics}; report "
          f"{out / 'report' / 'report.html'}; files in {out}")  # fmt: skip
    print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                   for k, v in numbers.items()))  # fmt: skip


if __name__ == "__main__":
    main()
