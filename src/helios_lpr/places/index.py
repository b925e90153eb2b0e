"""The searchable part of a place database: places in id order and their descriptors, in memory.

Rows of the index are places in id order (ids only grow, places are never removed), so an index
that knows the first N places catches up by appending the places after its last id. Search goes to
a `vectors.VectorStore` (faiss flat by default, or Milvus; squared L2), or the method's own search
over the descriptor array (Scan Context); ties resolve by id, as in `helios evaluate`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from helios_lpr.places.vectors import FaissStore, VectorStore

OwnSearch = Callable[[np.ndarray, np.ndarray, int], tuple[np.ndarray, np.ndarray]]


class PlaceIndex:
    """Ids, sequences, stamps and descriptors of places in id order, with k-NN search.

    ``store``: a `vectors.VectorStore` (faiss or Milvus); with ``own_search`` (Scan Context) the
    descriptors stay a numpy array searched by the method itself.
    """

    def __init__(
        self, dim: int, own_search: OwnSearch | None = None, store: VectorStore | None = None
    ) -> None:
        self.dim, self._own_search = dim, own_search
        self.ids = np.zeros(0, np.int64)
        self.sequences: list[str] = []
        self.stamps_s = np.zeros(0, np.float64)
        self._rows_of: dict[str, list[int]] = {}  # sequence -> its rows, in id order
        if own_search is not None:
            self._vectors: Any = np.zeros((0, dim), np.float32)
        else:
            self._vectors = store if store is not None else FaissStore(dim)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def last_id(self) -> int:
        return int(self.ids[-1]) if len(self.ids) else 0

    def add_places(
        self, ids: np.ndarray, sequences: Sequence[str], stamps_s: Sequence[float]
    ) -> None:
        """Metadata of places after the last one (their vectors come with `add_vectors`)."""
        if len(ids) and int(ids[0]) <= self.last_id:
            raise RuntimeError(f"place ids must grow: {int(ids[0])} after {self.last_id}")
        for row, name in enumerate(sequences, start=len(self.ids)):
            self._rows_of.setdefault(name, []).append(row)
        self.ids = np.concatenate([self.ids, np.asarray(ids, np.int64)])
        self.sequences += list(sequences)
        self.stamps_s = np.concatenate([self.stamps_s, np.asarray(stamps_s, np.float64)])

    def add_vectors(self, desc: np.ndarray, place_ids: np.ndarray) -> None:
        """(B, D) descriptors of the places ``place_ids`` (already in `add_places`)."""
        desc = np.ascontiguousarray(desc, dtype=np.float32).reshape(-1, self.dim)
        if self._own_search is not None:
            self._vectors = np.concatenate([self._vectors, desc])
        else:
            self._vectors.add(desc, np.asarray(place_ids, np.int64))

    def append(self, ids: np.ndarray, sequences: Sequence[str], stamps_s, desc: np.ndarray) -> None:
        self.add_places(ids, sequences, stamps_s)
        self.add_vectors(desc, ids)

    def serialize(self) -> bytes | None:
        """The faiss index as bytes (None: rebuilt from SQLite, or kept by Milvus)."""
        return None if self._own_search is not None else self._vectors.serialize()

    def close(self) -> None:
        if self._own_search is None:
            self._vectors.close()

    # --------------------------------------------------------------------------------- search
    def excluded_rows(
        self, exclude_recent_s: float, sequence: str | None, stamp_s: float | None
    ) -> np.ndarray:
        """(E,) int64 rows that a query of ``sequence`` at ``stamp_s`` may not retrieve."""
        own = np.asarray(self._rows_of.get(sequence, []) if sequence is not None else [], np.int64)
        if len(own) == 0:
            return own
        stamps = self.stamps_s[own]
        reference_s = float(stamps.max()) if stamp_s is None else float(stamp_s)
        # as the protocol's intra pairs: only places older than t - exclude_recent_s remain
        return own[stamps >= reference_s - exclude_recent_s]

    def search(self, query: np.ndarray, k: int, excluded: np.ndarray):
        """(1, D) query -> (rows (k',), distances (k',)) over the non-excluded rows."""
        allowed = len(self) - len(excluded)
        if allowed <= 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        k = min(k, allowed)
        if self._own_search is None:
            return self._vectors.search(query, k, excluded)
        keep = np.ones(len(self), bool)  # the method's own retrieval (Scan Context)
        keep[excluded] = False
        rows = np.flatnonzero(keep)
        idx, dist = self._own_search(self._vectors[rows], query, k)
        return rows[idx[0]], dist[0]
