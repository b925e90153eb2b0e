"""Where one machine stops being enough: descriptor search cost and memory against places.

Synthetic 256-d descriptors (HeLiOS-S's size; Gaussian clusters, 64 places a cluster, so that
near neighbours exist as in a map of revisited places) at N places, one query at a time on one
thread, for the exact flat index the database uses (`places.vectors.FaissStore`) and an IVF-PQ
index (faiss `IVF1024,PQ32`: 32 bytes a place, trained once on 30k places of the whole map, nprobe
16), the kind a Milvus cluster or a sharded faiss serves at city scale. Reported per index: build
seconds, index bytes per place (serialized size), query ms (median of single queries), queries/s,
and how often the top-1 is a visit of the probe's place (the flat index measured in the same run
is the reference). Flat is skipped above ``--flat-max``: it needs N x 1 KiB of memory.

    OMP_NUM_THREADS=1 python benchmarks/places_scale.py --sizes 10000,100000,1000000
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import time

import numpy as np

DIM = 256
CLUSTER = 64  # places per cluster (a street revisited)
CHUNK = 200_000
NPROBE = 16


def _data(rng: np.random.Generator, start: int, n: int, centres: np.ndarray) -> np.ndarray:
    """Descriptors of places start..start+n: their place's centre plus noise."""
    cluster = (np.arange(start, start + n) // CLUSTER) % len(centres)
    noise = rng.standard_normal((n, DIM)).astype(np.float32) * 0.3
    return centres[cluster] + noise


def _queries(index, probes: np.ndarray) -> tuple[float, np.ndarray]:
    """(median ms per single query, (Q,) top-1 rows)."""
    times, top1 = [], []
    for q in probes:
        t0 = time.perf_counter()
        _, idx = index.search(q[None], 5)
        times.append(1e3 * (time.perf_counter() - t0))
        top1.append(idx[0, 0])
    return statistics.median(times), np.asarray(top1)


def _fill(index, size: int, seed: int, centres: np.ndarray) -> float:
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for start in range(0, size, CHUNK):
        index.add(_data(rng, start, min(CHUNK, size - start), centres))
    return time.perf_counter() - t0


def train_ivfpq(centres: np.ndarray, nlist: int, seed: int) -> tuple[object, float]:
    """An IVF-PQ index trained once on places drawn from the whole map (reused for every N)."""
    import faiss

    rng = np.random.default_rng(seed + 2)
    rows = rng.choice(len(centres) * CLUSTER, 30 * nlist, replace=False)
    sample = (
        centres[rows // CLUSTER] + rng.standard_normal((len(rows), DIM)).astype(np.float32) * 0.3
    )
    index = faiss.index_factory(DIM, f"IVF{nlist},PQ32")
    t0 = time.perf_counter()
    index.train(sample)
    return index, time.perf_counter() - t0


def measure(size: int, trained, centres: np.ndarray, flat_max: int, queries: int, seed: int):
    import faiss

    rng = np.random.default_rng(seed + 1)
    probe_rows = rng.choice(size, queries, replace=False)  # revisits of stored places
    place = (probe_rows // CLUSTER) % len(centres)
    probes = centres[place] + rng.standard_normal((queries, DIM)).astype(np.float32) * 0.3
    out: dict = {"places": size}

    def same_place(top1: np.ndarray) -> float:  # the top-1 is a visit of the probe's place
        return float(np.mean((top1 // CLUSTER) % len(centres) == place))

    if size <= flat_max:
        flat = faiss.IndexFlatL2(DIM)
        out["flat_build_s"] = _fill(flat, size, seed, centres)
        out["flat_bytes_per_place"] = len(faiss.serialize_index(flat)) / size
        out["flat_query_ms"], top1 = _queries(flat, probes)
        out["flat_queries_per_s"] = 1e3 / out["flat_query_ms"]
        out["flat_same_place_at_1"] = same_place(top1)
        del flat
    ivf = faiss.clone_index(trained)
    out["ivfpq_add_s"] = _fill(ivf, size, seed, centres)
    ivf.nprobe = NPROBE
    out["ivfpq_bytes_per_place"] = len(faiss.serialize_index(ivf)) / size
    out["ivfpq_query_ms"], top1 = _queries(ivf, probes)
    out["ivfpq_queries_per_s"] = 1e3 / out["ivfpq_query_ms"]
    out["ivfpq_same_place_at_1"] = same_place(top1)
    out["max_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="10000,100000,1000000")
    parser.add_argument("--flat-max", type=int, default=2_000_000)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--nlist", type=int, default=1024, help="IVF lists (trained once)")
    args = parser.parse_args()
    cpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next(
        (ln.split(":", 1)[1].strip() for ln in cpu.splitlines() if "Model name" in ln), "?"
    )
    print(json.dumps({"cpu": model, "cores": os.cpu_count(), "load_avg": os.getloadavg()}))
    sizes = [int(n) for n in args.sizes.split(",")]
    rng = np.random.default_rng(args.seed + 3)
    centres = rng.standard_normal((max(sizes) // CLUSTER + 1, DIM)).astype(np.float32)
    trained, train_s = train_ivfpq(centres, args.nlist, args.seed)
    print(json.dumps({"ivfpq": f"IVF{args.nlist},PQ32", "nprobe": NPROBE, "train_s": train_s}))
    for size in sizes:
        result = measure(size, trained, centres, args.flat_max, args.queries, args.seed)
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
