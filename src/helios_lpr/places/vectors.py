"""Where a place database's descriptors are searched: faiss (default, in memory) or Milvus.

A store holds the descriptors of places in index-row order (row i = the i-th place by id) and
answers k-NN queries in squared L2 with some rows left out. Both return the same matches for the
same data: candidates (k + a margin) come from the engine, then their exact distances are
recomputed from their vectors and ties broken by row, the rule of `helios evaluate`
(`finish_candidates`). `open_store(spec, dim, name)`: ``"faiss"`` or ``"milvus:URI"`` (a
milvus-lite file such as ``milvus:places.milvus.db``, or a server ``milvus:http://host:19530``;
``pip install 'helios-lpr[milvus]'``), so a fleet moves its index to a Milvus cluster without
code changes.
"""

from __future__ import annotations

import re
from typing import Any, Protocol

import numpy as np

TIE_MARGIN = 8  # extra neighbours asked from the engine so that ties resolve by row
_FILTER_AFTER = 2048  # up to this many excluded rows are dropped from a longer result list


class VectorStore(Protocol):
    dim: int

    def __len__(self) -> int: ...

    def add(self, desc: np.ndarray, place_ids: np.ndarray) -> None:
        """Append (B, D) float32 descriptors (of these places) as the next B rows."""

    def search(self, query: np.ndarray, k: int, excluded: np.ndarray):
        """(1, D) query -> (rows (k',), distances (k',)) over the rows not in ``excluded``."""

    def serialize(self) -> bytes | None:
        """Bytes for PATH.faiss, or None when the store keeps itself (Milvus)."""

    def close(self) -> None: ...


def open_store(spec: str, dim: int, name: str) -> MilvusStore:
    """The outside store ``spec`` names (``milvus:URI``); ``name``: this database's collection."""
    if spec.startswith("milvus:"):
        return MilvusStore(spec[len("milvus:") :], dim, name)
    raise ValueError(f"unknown descriptor index {spec!r}: faiss or milvus:URI")


def _finish(vectors: np.ndarray, rows: np.ndarray, distances: np.ndarray, query, k: int):
    """The exact tie rule of evaluate over engine candidates: (rows (k',), distances (k',))."""
    from helios_lpr.evaluation.retrieval import finish_candidates

    local, dist = finish_candidates(
        vectors, query, np.arange(len(rows))[None], distances[None], "l2", k
    )
    return rows[local[0]], dist[0]


class FaissStore:
    """An exact flat faiss index in memory, saved as PATH.faiss."""

    def __init__(self, dim: int, index: Any = None) -> None:
        import faiss

        self.dim = dim
        self.index = index if index is not None else faiss.IndexFlatL2(dim)

    def __len__(self) -> int:
        return int(self.index.ntotal)

    def add(self, desc: np.ndarray, place_ids: np.ndarray | None = None) -> None:
        self.index.add(np.ascontiguousarray(desc, dtype=np.float32).reshape(-1, self.dim))

    def search(self, query: np.ndarray, k: int, excluded: np.ndarray):
        import faiss

        k_ask = min(len(self) - len(excluded), k + TIE_MARGIN)
        params = None
        if len(excluded) > _FILTER_AFTER:  # many: faiss skips them (slower per row)
            inner = faiss.IDSelectorBatch(np.ascontiguousarray(excluded, dtype=np.int64))
            params = faiss.SearchParameters(sel=faiss.IDSelectorNot(inner))
        elif len(excluded):  # a few: ask for that many more and drop them
            k_ask = min(len(self), k_ask + len(excluded))
        distances, rows = self.index.search(query, k_ask, params=params)  # (1, k_ask)
        found = (rows[0] >= 0) & ~np.isin(rows[0], excluded)
        cand = rows[0][found]
        return _finish(self.index.reconstruct_batch(cand), cand, distances[0][found], query, k)

    def serialize(self) -> bytes:
        import faiss

        return faiss.serialize_index(self.index).tobytes()

    @staticmethod
    def deserialize(data: bytes) -> Any:
        import faiss

        return faiss.deserialize_index(np.frombuffer(data, dtype=np.uint8))

    def close(self) -> None:
        pass  # in memory: nothing to release


class MilvusStore:
    """A Milvus collection (FLAT, L2) with the row number as primary key; kept by Milvus itself.

    Reopened, the collection is reused for the rows it already holds when its last row carries
    the expected place id (`check`), else dropped and rebuilt from SQLite by the database.
    """

    def __init__(self, uri: str, dim: int, name: str) -> None:
        try:
            from pymilvus import MilvusClient
        except ImportError as exc:
            raise ValueError(
                f"index milvus:{uri} needs pymilvus: pip install 'helios-lpr[milvus]' ({exc})"
            ) from exc
        self.dim, self.uri = dim, uri
        self.name = "places_" + re.sub(r"[^A-Za-z0-9_]", "_", name)[-200:]
        self._client = MilvusClient(uri)
        self._count = 0
        if self._client.has_collection(self.name):
            self._count = self._stored_count()
        else:
            self._create()

    def _create(self) -> None:
        from pymilvus import DataType

        schema = self._client.create_schema(auto_id=False, enable_dynamic_field=False)
        schema.add_field("row", DataType.INT64, is_primary=True)
        schema.add_field("place_id", DataType.INT64)
        schema.add_field("vec", DataType.FLOAT_VECTOR, dim=self.dim)
        index = self._client.prepare_index_params()
        index.add_index(field_name="vec", index_type="FLAT", metric_type="L2")
        self._client.create_collection(self.name, schema=schema, index_params=index)
        self._count = 0

    def _stored_count(self) -> int:
        got = self._client.query(self.name, filter="", output_fields=["count(*)"])
        return int(got[0]["count(*)"])

    def keep_rows(self, place_ids: np.ndarray) -> int:
        """Rows of this collection that match the database's first places (0: rebuilt)."""
        n = self._count
        if 0 < n <= len(place_ids):
            last = self._client.get(self.name, ids=[n - 1], output_fields=["place_id"])
            if last and int(last[0]["place_id"]) == int(place_ids[n - 1]):
                return n
        self._client.drop_collection(self.name)
        self._create()
        return 0

    def __len__(self) -> int:
        return self._count

    def add(self, desc: np.ndarray, place_ids: np.ndarray | None = None) -> None:
        desc = np.ascontiguousarray(desc, dtype=np.float32).reshape(-1, self.dim)
        ids = np.zeros(len(desc), np.int64) if place_ids is None else place_ids
        rows = [
            {"row": self._count + i, "place_id": int(ids[i]), "vec": d.tolist()}
            for i, d in enumerate(desc)
        ]
        for start in range(0, len(rows), 5000):
            self._client.insert(self.name, rows[start : start + 5000])
        self._count += len(rows)

    def search(self, query: np.ndarray, k: int, excluded: np.ndarray):
        k_ask = min(len(self) - len(excluded), k + TIE_MARGIN)
        where = f"row not in {[int(r) for r in excluded]}" if len(excluded) else ""
        hits = self._client.search(
            self.name,
            data=[query[0].tolist()],
            limit=k_ask,
            filter=where,
            output_fields=["row", "vec"],
            search_params={"metric_type": "L2"},
        )[0]
        rows = np.array([h["entity"]["row"] for h in hits], np.int64)
        vectors = np.array([h["entity"]["vec"] for h in hits], np.float32).reshape(-1, self.dim)
        distances = np.array([h["distance"] for h in hits], np.float32)
        return _finish(vectors, rows, distances, query, k)

    def serialize(self) -> None:
        return None

    def close(self) -> None:
        self._client.close()
