"""Simulator benchmark: throughput per sensor, realism against the real samples, difficulty check.

Timings are printed as ratios against a reference numpy workload measured in the same run (the dev
box
is shared and noisy). Usage:

    python benchmarks/simulate.py throughput [--frames 6]
    python benchmarks/simulate.py realism [--frames 4]
    python benchmarks/simulate.py difficulty DATASET_ROOT [--place Town]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

SENSORS = ("Ouster", "Velodyne", "Avia", "Aeva", "OS1")
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def reference_seconds(repeats: int = 5, clock=time.perf_counter) -> float:
    """Reference workload: sort 1M float64 values (median of `repeats`)."""
    rng = np.random.default_rng(0)
    data = rng.random(1_000_000)
    times = []
    for _ in range(repeats):
        t = clock()
        np.sort(data)
        times.append(clock() - t)
    return float(np.median(times))


def _drive(frames: int, seed: int = 0, kind: str = "town"):
    from helios_lpr.simulation.dataset import plan_place, stream
    from helios_lpr.simulation.presets import PlaceSpec
    from helios_lpr.simulation.session import make_session

    spec = PlaceSpec("test", "Bench", kind, 1, 250.0, 240.0)
    plan = plan_place(spec, 0, seed)
    session = make_session(
        plan.world, 0, stream(seed, 0, "session", 0), plan.routes[0].positions_m[:, :2]
    )
    keys = plan.keyframes[0]
    return plan, session, keys[np.linspace(0, len(keys) - 1, frames).astype(int)]


def throughput(frames: int) -> None:
    from helios_lpr.io.preprocess import to_benchmark
    from helios_lpr.sensors import get_sensor, mounting_pose
    from helios_lpr.simulation.raycast import scan_full

    ref = reference_seconds()
    ref_cpu = reference_seconds(clock=time.process_time)
    t0 = time.perf_counter()
    plan, session, keys = _drive(frames)
    setup = time.perf_counter() - t0
    print(
        f"reference (sort 1M float64): wall {ref * 1e3:.1f} ms, cpu {ref_cpu * 1e3:.1f} ms; "
        f"world + session build: {setup:.2f} s wall ({setup / ref:.0f} x ref), "
        f"{len(session.parts):,} triangles"
    )
    print(
        f"{'sensor':9s} {'returns':>8s} {'cast/s':>7s} {'cast/s cpu':>10s} {'cpu ratio':>9s} "
        f"{'+to_benchmark/s cpu':>20s}"
    )
    for name in SENSORS:
        sensor = get_sensor(name)
        rng = np.random.default_rng(0)
        results = []
        t, c = time.perf_counter(), time.process_time()
        for f in keys:
            pose = plan.routes[0].poses[f] @ mounting_pose(name)
            results.append(scan_full([session.scene], sensor, pose, rng))
        cast_s = (time.perf_counter() - t) / len(keys)
        cast_cpu = (time.process_time() - c) / len(keys)
        c = time.process_time()
        for r in results[:2]:
            to_benchmark(r.points, rng, intensity_full_scale=1.0, search="bisect")
        bench_cpu = (time.process_time() - c) / 2
        print(
            f"{name:9s} {np.mean([len(r.points) for r in results]):8.0f} {1 / cast_s:7.1f} "
            f"{1 / cast_cpu:10.1f} {ref_cpu / cast_cpu:9.3f} {1 / (cast_cpu + bench_cpu):20.2f}"
        )
    print("cpu ratio = reference cpu seconds / cpu seconds per scan (higher is faster); cpu = this")
    print("process's CPU time, the wall-clock rate on a shared box is lower")


def realism(frames: int) -> None:
    from helios_lpr.io import load_ouster_pcap, load_scan
    from helios_lpr.sensors import get_sensor, mounting_pose
    from helios_lpr.simulation.raycast import scan_full
    from helios_lpr.simulation.realism import (
        angular_coverage,
        centre_edge_density,
        histogram_intersection,
        range_histogram,
    )

    real = {
        "Avia": [load_scan(REAL / f"helipr_avia/00000{i}.bin", "avia") for i in (0, 1)],
        "Aeva": [load_scan(REAL / f"helipr_aeva/00000{i}.bin", "aeva") for i in (0, 1)],
        "Ouster": [
            load_ouster_pcap(
                REAL / "ouster/OS-2-128-U1_v2.3.0_1024x10.pcap",
                REAL / "ouster/OS-2-128-U1_v2.3.0_1024x10.json",
            )
        ],
        "HDL64": [load_scan(REAL / "kitti/hdl64_000000.bin", "kitti")],
    }
    sim: dict[str, list[np.ndarray]] = {n: [] for n in real}
    for kind in ("town", "roundabout", "bridge"):
        plan, session, keys = _drive(frames, kind=kind)
        for k, f in enumerate(keys):
            for name in sim:
                pose = plan.routes[0].poses[f] @ mounting_pose(name)
                sim[name].append(
                    scan_full(
                        [session.scene], get_sensor(name), pose, np.random.default_rng(k)
                    ).points
                )
    print(
        "| sensor | returns real | returns sim | median range real (m) | median range sim (m) | "
        "log-range histogram intersection |"
    )
    print("|---|---|---|---|---|---|")
    for name in real:
        hist_real = np.mean([range_histogram(x) for x in real[name]], axis=0)
        hist_sim = np.mean([range_histogram(x) for x in sim[name]], axis=0)
        med = lambda xs: np.mean([np.median(np.linalg.norm(x[:, :3], axis=1)) for x in xs])  # noqa: E731
        n_real = np.mean([len(x) for x in real[name]])
        n_sim = np.mean([len(x) for x in sim[name]])
        overlap = histogram_intersection(hist_real, hist_sim)
        print(
            f"| {name} | {n_real:,.0f} | {n_sim:,.0f} | {med(real[name]):.1f} "
            f"| {med(sim[name]):.1f} | {overlap:.2f} |"
        )
    for cell in (0.5, 1.0):
        cr = np.mean([angular_coverage(x, cell) for x in real["Avia"]])
        cs = np.mean([angular_coverage(x, cell) for x in sim["Avia"]])
        print(
            f"Avia coverage of {cell} deg cells (|az|<35, -25<el<20): real {cr:.3f}  sim {cs:.3f}"
        )
    dr = np.mean([centre_edge_density(x) for x in real["Avia"]])
    ds = np.mean([centre_edge_density(x) for x in sim["Avia"]])
    print(f"Avia centre/edge density ratio (returns): real {dr:.2f}  sim {ds:.2f}")


def ring_histogram(points_m: np.ndarray, bins: int = 20, max_range_m: float = 100.0) -> np.ndarray:
    """Handcrafted descriptor: share of points per 5 m range ring (horizontal range),
    L2-normalised."""
    r = np.hypot(points_m[:, 0], points_m[:, 1])
    hist, _ = np.histogram(r, bins=bins, range=(0.0, max_range_m))
    hist = hist / max(hist.sum(), 1)
    return hist / max(np.linalg.norm(hist), 1e-12)


def difficulty(root: Path, place: str, radius_m: float) -> None:
    """Recall@1 of the ring histogram, database = session 1 of a sensor, queries = later
    sessions."""
    from helios_lpr.io import list_sequences, load_scan

    seqs = list_sequences(root / "test", place)
    sensors = sorted({s.folder.sensor for s in seqs})
    desc = {
        s.name: np.stack([ring_histogram(load_scan(p, "benchmark")) for p in s.scan_paths])
        for s in seqs
    }
    by = {(s.folder.session, s.folder.sensor): s for s in seqs}
    sessions = sorted({s.folder.session for s in seqs})
    print(
        f"Recall@1 (positive = within {radius_m} m), rows = query sensor, cols = database sensor "
        f"(database {place}{sessions[0]:02d}, queries {place}{sessions[1]:02d}..)"
    )
    print("| query \\ db | " + " | ".join(sensors) + " |")
    print("|---" * (len(sensors) + 1) + "|")
    same, cross = [], []
    for q_sensor in sensors:
        row = []
        for db_sensor in sensors:
            db = by[(sessions[0], db_sensor)]
            hits = total = 0
            for s in sessions[1:]:
                q = by[(s, q_sensor)]
                dist_xy = np.linalg.norm(
                    q.positions_m[:, None] - db.positions_m[None], axis=-1
                )  # (Q, D)
                has_pos = dist_xy.min(1) < radius_m
                d = np.linalg.norm(desc[q.name][:, None] - desc[db.name][None], axis=-1)
                top = d.argmin(1)
                hits += int((dist_xy[np.arange(len(top)), top] < radius_m)[has_pos].sum())
                total += int(has_pos.sum())
            recall = hits / max(total, 1)
            row.append(recall)
            (same if q_sensor == db_sensor else cross).append(recall)
        print(f"| {q_sensor} | " + " | ".join(f"{r:.2f}" for r in row) + " |")
    print(f"mean same-sensor R@1 {np.mean(same):.3f}, mean cross-sensor R@1 {np.mean(cross):.3f}")
    q_all = sum(len(by[(s, sensors[0])]) for s in sessions[1:])
    print(
        f"queries per pair with a positive: {total} of {q_all} (last pair); database size "
        f"{len(by[(sessions[0], sensors[-1])])}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="what", required=True)
    p = sub.add_parser("throughput")
    p.add_argument("--frames", type=int, default=6)
    p = sub.add_parser("realism")
    p.add_argument("--frames", type=int, default=4)
    p = sub.add_parser("difficulty")
    p.add_argument("root", type=Path)
    p.add_argument("--place", default="Town")
    p.add_argument("--radius", type=float, default=10.0)
    args = parser.parse_args()
    if args.what == "throughput":
        throughput(args.frames)
    elif args.what == "realism":
        realism(args.frames)
    else:
        difficulty(args.root, args.place, args.radius)


if __name__ == "__main__":
    main()
