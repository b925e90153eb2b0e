"""The Milvus descriptor store (milvus-lite, the client API a Milvus cluster serves) gives the
file database's faiss matches, reopens with its collection and refuses what faiss refuses."""

from __future__ import annotations

import logging

import numpy as np
import pytest

pytest.importorskip("pymilvus")
pytest.importorskip("milvus_lite")

from helios_lpr.places import PlaceDatabase  # noqa: E402

# milvus-lite stops its servers at exit and logs it at INFO, after pytest closed the streams
logging.getLogger("milvus_lite").setLevel(logging.WARNING)

DIM = 32


def _fill(db, desc, sequences):
    return db.add_descriptors(desc, np.arange(len(desc), dtype=np.float64), sequences)


def _answers(db, probes, **kwargs):
    return [db.query_descriptor(q, k=7, **kwargs) for q in probes]


def _same(a, b) -> bool:
    """Same places in the same order; distances equal up to float32 rounding (each engine sums
    in its own order)."""
    ids = [[(m.id, m.sequence) for m in ms] for ms in a] == [
        [(m.id, m.sequence) for m in ms] for ms in b
    ]
    da, db = ([m.distance for ms in x for m in ms] for x in (a, b))
    return ids and np.allclose(da, db, rtol=1e-5, atol=1e-5)


def test_milvus_and_faiss_give_the_same_matches_and_milvus_reopens_its_collection(tmp_path):
    rng = np.random.default_rng(0)
    desc = rng.standard_normal((300, DIM)).astype(np.float32)
    names = [("a", "b")[i % 2] for i in range(300)]
    probes = np.concatenate([desc[:5], rng.standard_normal((5, DIM)).astype(np.float32)])
    uri = f"milvus:{tmp_path / 'places.milvus.db'}"
    with PlaceDatabase.open(tmp_path / "faiss.sqlite", method="solid") as flat:
        _fill(flat, desc[:200], names[:200])
        with PlaceDatabase.open(tmp_path / "milvus.sqlite", method="solid", index=uri) as milvus:
            assert _fill(milvus, desc[:200], names[:200]) == list(range(1, 201))
            for kwargs in ({}, {"sequence": "a", "exclude_recent_s": 50.0}):
                assert _same(_answers(milvus, probes, **kwargs), _answers(flat, probes, **kwargs))
        with PlaceDatabase.open(tmp_path / "milvus.sqlite", method=None, index=uri) as milvus:
            assert len(milvus._index._vectors) == 200  # the collection was kept, not rebuilt
            _fill(milvus, desc, names)  # the first 200 are already there: 100 new
            _fill(flat, desc, names)
            assert len(milvus) == len(flat) == 300
            assert _same(
                _answers(milvus, probes, sequence="b"), _answers(flat, probes, sequence="b")
            )


def test_a_collection_that_is_not_this_databases_is_rebuilt_from_sqlite(tmp_path):
    rng = np.random.default_rng(1)
    desc = rng.standard_normal((50, DIM)).astype(np.float32)
    uri = f"milvus:{tmp_path / 'places.milvus.db'}"
    path = tmp_path / "db.sqlite"
    with PlaceDatabase.open(path, method="solid", index=uri) as db:
        _fill(db, desc, ["a"] * 50)
        db._index._vectors.add(desc[:3], np.array([7, 8, 9]))  # rows SQLite does not have
    with PlaceDatabase.open(path, method=None, index=uri) as db:
        assert len(db._index._vectors) == 50
        assert db.query_descriptor(desc[10], k=1, exclude_recent_s=0.0)[0].id == 11


def test_an_unknown_index_is_refused_before_any_file_exists(tmp_path):
    with pytest.raises(ValueError, match="unknown descriptor index 'annoy'"):
        PlaceDatabase.open(tmp_path / "db.sqlite", method="solid", index="annoy")
    assert not (tmp_path / "db.sqlite").exists()
