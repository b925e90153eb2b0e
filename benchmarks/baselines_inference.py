"""Inference time per 8192-point scan of every Table I method, in one run on CPU threads.

Learned models (every ``build_model`` name: the baselines and HeLiOS) run in eval mode without grad
on benchmark-unit input, batch 1; handcrafted methods (``helios_lpr.handcrafted.METHODS``) describe
the same scans in metres. Methods are timed round-robin (one scan of each method in turn) so that
load changes on a shared machine hit all of them alike; prints the median and minimum ms per scan
and their ratios to the reference method measured in the same run (default MinkLoc3Dv2). Scan
Context's two-stage search is timed separately (per query against ``--db`` random descriptors).

    python benchmarks/baselines_inference.py                  # 2 threads, 3 scans x 3 repeats
    python benchmarks/baselines_inference.py --repeats 5 --methods solid,minkloc3dv2,pointnetvlad
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from helios_lpr.handcrafted import METHODS
from helios_lpr.io.preprocess import to_benchmark
from helios_lpr.model import build_model, list_models


def street_scan(rng: np.random.Generator, n: int = 30000, radius_m: float = 80.0) -> np.ndarray:
    """(n, 4) metres + intensity: ground, two building faces, poles (a street-like toy scene)."""
    k = n // 3
    r = radius_m * np.sqrt(rng.uniform(0.005, 1, k))
    a = rng.uniform(-np.pi, np.pi, k)
    ground = np.stack([r * np.cos(a), r * np.sin(a), -1.8 + rng.normal(0, 0.05, k)], 1)
    t = rng.uniform(-radius_m, radius_m, k)
    walls = np.stack(
        [t, rng.choice([-12.0, 15.0], k) + rng.normal(0, 0.1, k), rng.uniform(-1.8, 8, k)], 1
    )
    m = n - 2 * k
    centres = rng.uniform(-radius_m / 2, radius_m / 2, (20, 2))[rng.integers(0, 20, m)]
    poles = np.concatenate([centres + rng.normal(0, 0.3, (m, 2)), rng.uniform(-1.8, 8, (m, 1))], 1)
    xyz = np.concatenate([ground, walls, poles])
    return np.column_stack([xyz, rng.random(len(xyz))])


def learned_runner(name: str) -> Callable[[np.ndarray], object]:
    model = build_model(name).eval()

    def run(bench: np.ndarray) -> object:
        with torch.inference_mode():
            return model([torch.from_numpy(bench)])

    return run


def handcrafted_runner(name: str) -> Callable[[np.ndarray], object]:
    method = METHODS[name]
    return lambda bench: method.describe(bench[:, :3].astype(np.float64) * 100.0)


def time_round_robin(
    runners: dict[str, Callable[[np.ndarray], object]], scans: list[np.ndarray], repeats: int
) -> dict[str, list[float]]:
    """ms per call for every method, interleaved; one warm-up call each first."""
    times: dict[str, list[float]] = {name: [] for name in runners}
    for run in runners.values():
        run(scans[0])
    for _ in range(repeats):
        for scan in scans:
            for name, run in runners.items():
                start = time.perf_counter()
                run(scan)
                times[name].append(1e3 * (time.perf_counter() - start))
    return times


def scancontext_search_ms(rng: np.random.Generator, db_size: int, queries: int = 20) -> float:
    sc = METHODS["scancontext"]
    db = rng.random((db_size, sc.descriptor_dim)).astype(np.float32)
    start = time.perf_counter()
    sc.search(db, db[:queries], k=30)
    return 1e3 * (time.perf_counter() - start) / queries


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--scans", type=int, default=3)
    parser.add_argument("--reference", default="minkloc3dv2")
    parser.add_argument("--methods", default="", help="comma-separated subset (default: all)")
    parser.add_argument("--db", type=int, default=1600, help="Scan Context search database size")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    scans = [to_benchmark(street_scan(rng), rng).astype(np.float32) for _ in range(args.scans)]
    names = list(METHODS) + list_models()
    if args.methods:
        names = [n for n in names if n in args.methods.split(",")]
    if args.reference not in names:
        raise SystemExit(f"reference {args.reference!r} is not among the methods {names}")
    runners = {n: handcrafted_runner(n) if n in METHODS else learned_runner(n) for n in names}
    times = time_round_robin(runners, scans, args.repeats)
    ref_med, ref_min = statistics.median(times[args.reference]), min(times[args.reference])
    print(
        f"threads={args.threads} scans={args.scans} repeats={args.repeats} "
        f"points={len(scans[0])} reference={args.reference}"
    )
    # Under shared load the minimum is the least disturbed estimate; both ratios are printed.
    print(f"{'method':<16}{'median ms':>12}{'min ms':>10}{'ratio med':>11}{'ratio min':>11}")
    for name in names:
        med, low = statistics.median(times[name]), min(times[name])
        print(f"{name:<16}{med:>12.1f}{low:>10.1f}{med / ref_med:>11.3g}{low / ref_min:>11.3g}")
    if "scancontext" in names:
        print(
            f"scancontext search: {scancontext_search_ms(rng, args.db):.2f} ms per query "
            f"(db {args.db}, k=30, ring-key preselection + column-shift re-ranking)"
        )


if __name__ == "__main__":
    main()
