"""Nearest-neighbour retrieval of global descriptors (PROTOCOL.md 4.2: exact Euclidean, k = 30).

Every retriever has ``search(db (M, D), queries (Q, D), k) -> (indices (Q, k'), distances (Q, k'))``
with ``k' = min(k, M)``, rows sorted by (distance, database index), so equal distances always come
out in database order whatever the backend. Distances are "smaller is closer": squared L2 for
``metric="l2"``, the negated inner product for ``metric="ip"``.

- `FaissRetriever(index="flat")`: exact (faiss IndexFlatL2 / IndexFlatIP), the default of the
  protocol.
- `FaissRetriever(index="hnsw" | "ivf")`: approximate, for very large databases; measure its recall
  against the exact one with `approximate_recall`.
- `BruteForceRetriever`: plain numpy in float64, the reference the tests compare faiss with.

Handcrafted methods with their own distance (Scan Context's column-shift cosine) pass any object
with a ``search`` method of the same signature.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

Metric = Literal["l2", "ip"]
IndexKind = Literal["flat", "hnsw", "ivf"]
_NO_INDEX = np.iinfo(np.int64).max  # sorts after every real index


@runtime_checkable
class Retriever(Protocol):
    def search(
        self, db: np.ndarray, queries: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]: ...


def check_descriptors(array: np.ndarray, where: str) -> np.ndarray:
    """(N, D) finite real array -> C-contiguous float32; else ValueError naming ``where``."""
    array = np.asarray(array)
    if array.ndim != 2:
        raise ValueError(
            f"{where}: descriptors must be a 2-D (N, D) array, got shape {array.shape}"
        )
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise ValueError(f"{where}: descriptors must be real numbers, got dtype {array.dtype}")
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"{where}: {bad.size} descriptor row(s) contain NaN or inf "
            f"(first rows: {bad[:5].tolist()})"
        )
    return np.ascontiguousarray(array, dtype=np.float32)


def _check_search_args(
    db: np.ndarray, queries: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    db = check_descriptors(db, "retrieval database")
    queries = check_descriptors(queries, "retrieval queries")
    if db.shape[1] != queries.shape[1]:
        raise ValueError(
            f"retrieval: database dimension {db.shape[1]} != query dimension {queries.shape[1]}"
        )
    if len(db) == 0:
        raise ValueError("retrieval: the database is empty")
    if k < 1:
        raise ValueError(f"retrieval: k must be >= 1, got {k}")
    return db, queries


def sort_neighbours(indices: np.ndarray, distances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort each row by (distance, index): the deterministic tie rule of every retriever."""
    order = np.lexsort((indices, distances), axis=-1)  # the last key (distance) is the primary one
    return (
        np.take_along_axis(indices, order, axis=1).astype(np.int64),
        np.take_along_axis(distances, order, axis=1),
    )


def rerank_exact(
    db: np.ndarray, queries: np.ndarray, candidates: np.ndarray, metric: Metric, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Recompute the distances of (Q, C) candidates directly; keep k by (distance, index).

    BLAS-based distances depend on the kernel path (faiss switches at 20 queries); the direct
    difference ``sum((x - q)^2)`` (pairwise summation, relative error ~1e-7) gives equal descriptors
    bit-identical distances, so the tie rule does not depend on the backend.
    """
    n, width = candidates.shape
    dist = np.full((n, width), np.inf)
    for row in range(n):  # one small gather per query: far cheaper than a (Q, C, D) temporary
        valid = candidates[row] >= 0
        cand = db[candidates[row, valid]]  # (c, D)
        if metric == "l2":
            dist[row, valid] = ((cand - queries[row]) ** 2).sum(axis=1)
        else:
            dist[row, valid] = -(cand @ queries[row].astype(np.float64))
    idx = np.where(candidates >= 0, candidates, _NO_INDEX).astype(np.int64)
    idx, dist = sort_neighbours(idx, dist)
    idx, dist = idx[:, :k], dist[:, :k]
    return np.where(idx == _NO_INDEX, -1, idx), dist.astype(np.float32)


def finish_candidates(
    db: np.ndarray,
    queries: np.ndarray,
    candidates: np.ndarray,
    distances: np.ndarray,
    metric: Metric,
    k: int,
) -> tuple[np.ndarray, np.ndarray]:
    """(Q, C) candidates with float32 distances -> top-k by (distance, index).

    Rows whose candidate distances come closer than the float32 error bound (possible ties) get
    the exact `rerank_exact`; the others keep the backend's distances, whose order cannot change
    under the bound. For squared L2 computed as |q|^2 + |x|^2 - 2 q.x the error is below
    ~eps32 * (|q|^2 + |x|^2) <= eps32 * (3 |q|^2 + 2 d) in typical BLAS sums; the tolerance is
    ~30 times that, so equal descriptors always tie exactly.
    """
    missing = candidates < 0
    idx, dist = sort_neighbours(
        np.where(missing, _NO_INDEX, candidates), np.where(missing, np.inf, distances)
    )
    dist = dist.astype(np.float64)
    if metric == "l2":
        q_sq = (queries.astype(np.float64) ** 2).sum(axis=1)  # (Q,)
        d_max = np.where(np.isfinite(dist), dist, 0.0).max(axis=1, initial=0.0)
        tol = 2e-6 * (3.0 * q_sq + 2.0 * d_max)
        with np.errstate(invalid="ignore"):  # inf - inf at missing candidates
            near = (np.diff(dist, axis=1) <= tol[:, None]).any(axis=1)
    else:  # no cheap bound without the database norms: always exact
        near = np.ones(len(idx), dtype=bool)
    if near.any():
        width = idx.shape[1]
        exact_i, exact_d = rerank_exact(
            db, queries[near], np.where(idx[near] == _NO_INDEX, -1, idx[near]), metric, width
        )
        idx[near] = np.where(exact_i < 0, _NO_INDEX, exact_i)
        dist[near] = np.where(exact_i < 0, np.inf, exact_d)
    idx = np.where(idx == _NO_INDEX, -1, idx)
    return idx[:, :k], dist[:, :k].astype(np.float32)


@dataclass
class BruteForceRetriever:
    """Exact top-k in numpy (BLAS distances, exact re-rank of near ties): the faiss reference."""

    metric: Metric = "l2"
    chunk_rows: int = 256
    tie_margin: int = 8

    def search(self, db: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        db, queries = _check_search_args(db, queries, k)
        k = min(k, len(db))
        k_ask = min(len(db), k + self.tie_margin)
        db_sq = (db.astype(np.float64) ** 2).sum(axis=1)  # (M,)
        out_i, out_d = [], []
        for start in range(0, len(queries), self.chunk_rows):
            q = queries[start : start + self.chunk_rows]
            if self.metric == "l2":
                q_sq = (q.astype(np.float64) ** 2).sum(axis=1)  # (Q,)
                dist = q_sq[:, None] + db_sq[None, :] - 2.0 * (q @ db.T)  # (Q, M)
            else:
                dist = -(q @ db.T)  # (Q, M)
            cand = np.argpartition(dist, k_ask - 1, axis=1)[:, :k_ask]  # (Q, k_ask), unordered
            cand_d = np.take_along_axis(dist, cand, axis=1).astype(np.float32)
            idx, d = finish_candidates(db, q, cand, cand_d, self.metric, k)
            out_i.append(idx)
            out_d.append(d)
        if not out_i:
            return np.zeros((0, k), np.int64), np.zeros((0, k), np.float32)
        return np.concatenate(out_i), np.concatenate(out_d)


@dataclass
class FaissRetriever:
    """faiss search; ``index="flat"`` is exact, ``"hnsw"`` / ``"ivf"`` are approximate.

    hnsw_m, ef_construction, ef_search: HNSW graph degree and build/search breadth (larger = closer
      to exact, slower). HNSW insertion is multi-threaded, so its graph (not the flat results) may
      vary with the thread count.
    nlist, nprobe: IVF cells (default ~4 sqrt(M)) and cells visited per query.
    seed: k-means seed of the IVF training (and of its ``train_rows`` subsample).
    tie_margin: extra neighbours asked from faiss so that ties at the k-th place are resolved by
      database index (`rerank_exact`), not by faiss's heap order.
    """

    metric: Metric = "l2"
    index: IndexKind = "flat"
    hnsw_m: int = 32
    ef_construction: int = 80
    ef_search: int = 128
    nlist: int | None = None
    nprobe: int = 16
    seed: int = 1234
    train_rows: int | None = None  # IVF: train k-means on this many rows drawn with ``seed``
    tie_margin: int = 8

    def build(self, db: np.ndarray):
        """The faiss index over ``db`` (M, D); reuse it with `search_index`."""
        import faiss

        db = check_descriptors(db, "retrieval database")
        dim = db.shape[1]
        faiss_metric = faiss.METRIC_L2 if self.metric == "l2" else faiss.METRIC_INNER_PRODUCT
        if self.index == "flat":
            index = faiss.IndexFlatL2(dim) if self.metric == "l2" else faiss.IndexFlatIP(dim)
        elif self.index == "hnsw":
            index = faiss.IndexHNSWFlat(dim, self.hnsw_m, faiss_metric)
            index.hnsw.efConstruction = self.ef_construction
            index.hnsw.efSearch = self.ef_search
        elif self.index == "ivf":
            nlist = self.nlist or max(1, min(len(db) // 39, int(4 * np.sqrt(len(db)))))
            quantizer = faiss.IndexFlatL2(dim) if self.metric == "l2" else faiss.IndexFlatIP(dim)
            index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss_metric)
            index.cp.seed = self.seed
            index.train(self._training_rows(db))
            index.nprobe = min(self.nprobe, nlist)
        else:
            raise ValueError(f"unknown faiss index kind {self.index!r} (flat, hnsw, ivf)")
        index.add(db)  # faiss's Python wrapper keeps the IVF quantizer alive with the index
        return index

    def _training_rows(self, db: np.ndarray) -> np.ndarray:
        if self.train_rows is None or self.train_rows >= len(db):
            return db
        rng = np.random.default_rng(self.seed)
        return db[np.sort(rng.choice(len(db), self.train_rows, replace=False))]

    def search_index(
        self, index, queries: np.ndarray, k: int, db: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Search a prebuilt index; pass ``db`` for the exact re-rank (`search` always does)."""
        queries = check_descriptors(queries, "retrieval queries")
        if queries.shape[1] != index.d:
            raise ValueError(
                f"retrieval: query dimension {queries.shape[1]} != index dimension {index.d}"
            )
        k = min(k, index.ntotal)
        if len(queries) == 0:  # faiss raises SIGFPE on an empty query batch
            return np.zeros((0, k), np.int64), np.zeros((0, k), np.float32)
        k_ask = min(index.ntotal, k + self.tie_margin)
        distances, indices = index.search(queries, k_ask)  # (Q, k_ask) each
        if self.metric == "ip":
            distances = -distances
        if db is not None:
            return finish_candidates(db, queries, indices, distances, self.metric, k)
        missing = indices < 0  # approximate indexes: fewer than k found
        indices, distances = sort_neighbours(
            np.where(missing, _NO_INDEX, indices), np.where(missing, np.inf, distances)
        )
        indices = np.where(indices == _NO_INDEX, -1, indices)
        return indices[:, :k], distances[:, :k].astype(np.float32)

    def search(self, db: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        db, queries = _check_search_args(db, queries, k)
        return self.search_index(self.build(db), queries, k, db=db)


def make_retriever(metric: Metric = "l2", index: IndexKind = "flat", **options) -> Retriever:
    """The retriever of an `EvalConfig` (``retrieval_index``, ``retrieval_metric``)."""
    return FaissRetriever(metric=metric, index=index, **options)


def approximate_recall(
    exact: tuple[np.ndarray, np.ndarray], approx: tuple[np.ndarray, np.ndarray], n: int = 1
) -> float:
    """Fraction of queries whose exact top-1 is among the approximate top-n (recall@n vs exact)."""
    exact_top1 = exact[0][:, :1]  # (Q, 1)
    found = (approx[0][:, :n] == exact_top1).any(axis=1)
    return float(found.mean())
