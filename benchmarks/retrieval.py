"""Retrieval time: faiss vs brute-force numpy against the paper's ~1.6k database, and an
approximate index vs exact search on a large database (same run and data; ratios on a noisy box).

Part 1 (Table V's retrieval column): 1.6k x 8448 float32 database (HeLiOS (64, 128, 256)), top-30 by
L2. Exact faiss (`FaissRetriever`: IndexFlatL2 + the re-rank of near ties) on a prebuilt index vs
numpy brute force (precomputed database norms, one matmul, argpartition + sort), both for single
queries (the online case; the paper reports 19.8 ms) and for a batch of queries (ms per query,
amortised). Checks that both return the same top-30.

Part 2: N x 256 database (default 1M), clustered like place descriptors (queries = database rows
plus noise). Exact faiss flat vs IVF-Flat (and HNSW at a smaller N: its build is the slow part):
build time, ms per query and recall@1 of the approximate index against the exact top-1.

    python benchmarks/retrieval.py                                  # full run, several minutes
    python benchmarks/retrieval.py --large-n 200000 --hnsw-n 20000  # quicker
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from helios_lpr.evaluation.retrieval import FaissRetriever, approximate_recall


def numpy_topk(db: np.ndarray, db_sq: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """Brute-force squared-L2 top-k: |d|^2 - 2 q.d (|q|^2 is constant per row), partial sort."""
    dist = db_sq[None, :] - 2.0 * (queries @ db.T)  # (Q, M)
    part = np.argpartition(dist, k - 1, axis=1)[:, :k]  # (Q, k) unordered
    order = np.argsort(np.take_along_axis(dist, part, axis=1), axis=1, kind="stable")
    return np.take_along_axis(part, order, axis=1)


def per_query_ms(fn, queries: np.ndarray, single: int) -> tuple[float, float]:
    """(median ms of single-query calls, ms per query of one batched call)."""
    fn(queries[:1])  # warm-up
    times = []
    for i in range(min(single, len(queries))):
        start = time.perf_counter()
        fn(queries[i : i + 1])
        times.append(time.perf_counter() - start)
    start = time.perf_counter()
    fn(queries)
    batched = (time.perf_counter() - start) / len(queries)
    return float(np.median(times)) * 1e3, batched * 1e3


def part_paper_database(rng: np.random.Generator, m: int, dim: int, n_queries: int, k: int) -> None:
    print(f"== retrieval vs a {m} x {dim} database, top-{k}, {n_queries} queries ==")
    db = rng.standard_normal((m, dim)).astype(np.float32)
    queries = (db[rng.integers(0, m, n_queries)] + rng.standard_normal((n_queries, dim))).astype(
        np.float32
    )
    retriever = FaissRetriever()
    start = time.perf_counter()
    index = retriever.build(db)
    build_ms = (time.perf_counter() - start) * 1e3
    db_sq = (db.astype(np.float64) ** 2).sum(1).astype(np.float32)
    faiss_idx = retriever.search_index(index, queries, k, db=db)[0]
    numpy_idx = numpy_topk(db, db_sq, queries, k)
    agree = float((faiss_idx == numpy_idx).all(axis=1).mean())
    f_single, f_batch = per_query_ms(
        lambda q: retriever.search_index(index, q, k, db=db), queries, 100
    )
    n_single, n_batch = per_query_ms(lambda q: numpy_topk(db, db_sq, q, k), queries, 100)
    r_single, r_batch = per_query_ms(lambda q: index.search(q, k), queries, 100)
    print(f"faiss index build: {build_ms:.1f} ms; identical top-{k} lists: {agree * 100:.1f} %")
    print(f"{'':24s}{'single query':>14s}{'batched':>12s}   (ms per query)")
    print(f"{'faiss flat (exact)':24s}{f_single:14.3f}{f_batch:12.3f}")
    print(f"{'numpy brute force':24s}{n_single:14.3f}{n_batch:12.3f}")
    print(f"{'faiss raw (no re-rank)':24s}{r_single:14.3f}{r_batch:12.3f}")
    print(
        f"ratio numpy / faiss: single {n_single / f_single:.2f}x, batched {n_batch / f_batch:.2f}x"
    )
    print(f"paper (RTX 3090 box, (64,128,256)): 19.8 ms -> faiss single is {19.8 / f_single:.1f}x "
          f"faster; target <= 2 ms per query: {'met' if min(f_single, f_batch) <= 2 else 'NOT met'}"
          f" (single {f_single:.2f} ms, batched {f_batch:.2f} ms)")  # fmt: skip


def clustered(rng: np.random.Generator, n: int, dim: int, centres: int) -> np.ndarray:
    """Descriptor-like data: Gaussian blobs around random centres, built in chunks (float32)."""
    c = rng.standard_normal((centres, dim)).astype(np.float32) * 2.0
    out = np.empty((n, dim), np.float32)
    for start in range(0, n, 100_000):
        stop = min(n, start + 100_000)
        out[start:stop] = c[rng.integers(0, centres, stop - start)]
        out[start:stop] += rng.standard_normal((stop - start, dim), dtype=np.float32)
    return out


def part_large(rng: np.random.Generator, n: int, hnsw_n: int, dim: int, n_queries: int) -> None:
    print(f"\n== approximate vs exact, {n} x {dim} clustered database, {n_queries} queries ==")
    db = clustered(rng, n, dim, centres=max(16, n // 100))
    queries = db[rng.integers(0, n, n_queries)]
    queries = queries + 0.3 * rng.standard_normal((n_queries, dim), dtype=np.float32)
    rows = []

    def timed(name, retriever, index, q, exact, build_s, size):
        single, batched = per_query_ms(lambda x: retriever.search_index(index, x, 10), q, 10)
        found = retriever.search_index(index, q, 10)
        recall = 1.0 if exact is None else approximate_recall(exact, found, n=1)
        rows.append((name, size, build_s, single, batched, recall))
        return found

    def build(retriever, data):
        start = time.perf_counter()
        index = retriever.build(data)
        return index, time.perf_counter() - start

    flat = FaissRetriever()
    index, build_s = build(flat, db)
    exact = timed("faiss flat (exact)", flat, index, queries, None, build_s, n)
    del index
    nlist = min(1024, int(4 * np.sqrt(n)))
    ivf = FaissRetriever(index="ivf", nlist=nlist, train_rows=min(n, 64 * nlist))
    index, build_s = build(ivf, db)  # one build, several nprobe
    for nprobe in (8, 32):
        index.nprobe = nprobe
        timed(f"ivf{nlist} nprobe {nprobe}", ivf, index, queries, exact, build_s, n)
    del index
    if hnsw_n > 0:
        small = db[:hnsw_n]
        q_small = small[rng.integers(0, hnsw_n, n_queries)]
        q_small = q_small + 0.3 * rng.standard_normal(q_small.shape, dtype=np.float32)
        index, build_s = build(flat, small)
        exact_small = timed("faiss flat (exact)", flat, index, q_small, None, build_s, hnsw_n)
        hnsw = FaissRetriever(index="hnsw", ef_search=64)
        index, build_s = build(hnsw, small)
        timed("hnsw32 ef 64", hnsw, index, q_small, exact_small, build_s, hnsw_n)
    print(f"{'index':24s}{'N':>9s}{'build s':>9s}{'single ms':>11s}{'batched ms':>12s}"
          f"{'recall@1 vs exact':>19s}")  # fmt: skip
    for name, size, build_s, single, batched, recall in rows:
        print(f"{name:24s}{size:9d}{build_s:9.1f}{single:11.3f}{batched:12.4f}{recall:19.3f}")
    ref = {size: (single, batched) for name, size, _, single, batched, _ in rows if "exact" in name}
    for name, size, _, single, batched, _ in rows:
        if "exact" not in name:
            print(f"speed-up {name} vs exact at N={size}: single {ref[size][0] / single:.1f}x, "
                  f"batched {ref[size][1] / batched:.1f}x")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=int, default=1600, help="paper database size")
    parser.add_argument("--dim", type=int, default=8448, help="HeLiOS (64,128,256) dimension")
    parser.add_argument("--queries", type=int, default=500)
    parser.add_argument("--large-n", type=int, default=1_000_000)
    parser.add_argument("--hnsw-n", type=int, default=50_000)
    parser.add_argument("--large-dim", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    import faiss

    print(f"faiss {faiss.__version__}, {faiss.omp_get_max_threads()} threads")
    rng = np.random.default_rng(args.seed)
    part_paper_database(rng, args.db, args.dim, args.queries, 30)
    if args.large_n > 0:
        part_large(rng, args.large_n, args.hnsw_n, args.large_dim, 200)


if __name__ == "__main__":
    main()
