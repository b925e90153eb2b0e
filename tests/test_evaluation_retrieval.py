"""faiss retrieval equals brute-force numpy; ties, approximate indexes and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.evaluation.retrieval import (
    BruteForceRetriever,
    FaissRetriever,
    approximate_recall,
    check_descriptors,
)


@pytest.mark.parametrize("n_queries", [1, 7, 300])  # faiss switches to BLAS at 20 queries
@pytest.mark.parametrize("metric", ["l2", "ip"])
def test_faiss_flat_equals_brute_force_numpy(rng, n_queries, metric):
    db = rng.standard_normal((1500, 96)).astype(np.float32)
    queries = rng.standard_normal((n_queries, 96)).astype(np.float32)
    f_idx, f_dist = FaissRetriever(metric=metric).search(db, queries, 30)
    b_idx, b_dist = BruteForceRetriever(metric=metric).search(db, queries, 30)
    assert f_idx.shape == (n_queries, 30) and f_idx.dtype == np.int64
    np.testing.assert_array_equal(f_idx, b_idx)
    np.testing.assert_allclose(f_dist, b_dist, rtol=1e-5, atol=1e-4)
    # And both equal a plain float64 argsort.
    db64, q64 = db.astype(np.float64), queries.astype(np.float64)
    if metric == "l2":
        full = np.stack([((db64 - q) ** 2).sum(axis=1) for q in q64])  # (Q, M)
    else:
        full = -(q64 @ db64.T)
    np.testing.assert_array_equal(np.argsort(full, axis=1, kind="stable")[:, :30], b_idx)
    assert np.all(np.diff(f_dist, axis=1) >= 0)  # sorted, smaller = closer


def test_ties_come_out_in_database_order_for_every_backend(rng):
    db = rng.standard_normal((200, 16)).astype(np.float32)
    db[[40, 7, 150]] = db[99]  # four identical rows: 7, 40, 99, 150
    queries = np.repeat(db[99:100] + 0.01, 25, axis=0)  # 25 queries -> faiss BLAS path
    for retriever in (FaissRetriever(), BruteForceRetriever(), FaissRetriever(tie_margin=0)):
        idx, dist = retriever.search(db, queries, 3)
        np.testing.assert_array_equal(idx, np.tile([7, 40, 99], (25, 1)))
        assert dist[0, 0] == dist[0, 1] == dist[0, 2]
    idx, _ = FaissRetriever().search(db, queries[:1], 3)  # single query: direct faiss path
    np.testing.assert_array_equal(idx, [[7, 40, 99]])


def test_empty_query_batch_returns_empty_arrays(rng):
    db = rng.standard_normal((50, 8)).astype(np.float32)
    for retriever in (FaissRetriever(), BruteForceRetriever(), FaissRetriever(index="hnsw")):
        idx, dist = retriever.search(db, np.zeros((0, 8), np.float32), 5)
        assert idx.shape == (0, 5) and dist.shape == (0, 5)


def test_k_larger_than_database_returns_every_row(rng):
    db = rng.standard_normal((5, 4)).astype(np.float32)
    idx, dist = FaissRetriever().search(db, db, 30)
    assert idx.shape == (5, 5)
    np.testing.assert_array_equal(idx[:, 0], np.arange(5))
    assert np.all(dist[:, 0] == 0)


@pytest.mark.parametrize("kind", ["hnsw", "ivf"])
def test_approximate_indexes_are_close_to_exact(rng, kind):
    centers = rng.standard_normal((50, 32)).astype(np.float32) * 4
    db = (centers[rng.integers(0, 50, 5000)] + rng.standard_normal((5000, 32))).astype(np.float32)
    queries = (db[rng.integers(0, 5000, 200)] + 0.1 * rng.standard_normal((200, 32))).astype(
        np.float32
    )
    exact = FaissRetriever().search(db, queries, 10)
    approx = FaissRetriever(index=kind).search(db, queries, 10)
    assert approx[0].shape == (200, 10)
    assert approximate_recall(exact, approx) >= 0.9
    assert approximate_recall(exact, exact) == 1.0


def test_ivf_is_deterministic(rng):
    db = rng.standard_normal((3000, 16)).astype(np.float32)
    queries = rng.standard_normal((50, 16)).astype(np.float32)
    a = FaissRetriever(index="ivf", nprobe=2).search(db, queries, 5)
    b = FaissRetriever(index="ivf", nprobe=2).search(db, queries, 5)
    np.testing.assert_array_equal(a[0], b[0])


def test_bad_descriptors_raise_clear_errors(rng):
    db = rng.standard_normal((10, 4)).astype(np.float32)
    with pytest.raises(ValueError, match="dimension 4 != query dimension 3"):
        FaissRetriever().search(db, np.zeros((2, 3), np.float32), 3)
    bad = db.copy()
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match=r"retrieval database: 1 descriptor row.*\[3\]"):
        FaissRetriever().search(bad, db, 3)
    with pytest.raises(ValueError, match="2-D"):
        check_descriptors(np.zeros(5), "x")
    with pytest.raises(ValueError, match="empty"):
        BruteForceRetriever().search(np.zeros((0, 4)), db, 3)
    with pytest.raises(ValueError, match="unknown faiss index"):
        FaissRetriever(index="lsh").search(db, db, 3)  # type: ignore[arg-type]
