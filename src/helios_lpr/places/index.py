"""The searchable part of a place database: places in id order and their descriptors, in memory.

Rows of the index are places in id order (ids only grow, places are never removed), so an index
that knows the first N places catches up by appending the places after its last id. Search is an
exact flat faiss index (squared L2), or the method's own search over the descriptor array (Scan
Context); ties resolve by id, as in `helios evaluate`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

_TIE_MARGIN = 8  # extra neighbours asked from faiss so that ties resolve by id (as `evaluate`)
_FILTER_AFTER = 2048  # up to this many excluded places are filtered from a longer result list

OwnSearch = Callable[[np.ndarray, np.ndarray, int], tuple[np.ndarray, np.ndarray]]


class PlaceIndex:
    """Ids, sequences, stamps and descriptors of places in id order, with k-NN search."""

    def __init__(self, dim: int, own_search: OwnSearch | None = None, vectors: Any = None) -> None:
        self.dim, self._own_search = dim, own_search
        self.ids = np.zeros(0, np.int64)
        self.sequences: list[str] = []
        self.stamps_s = np.zeros(0, np.float64)
        self._rows_of: dict[str, list[int]] = {}  # sequence -> its rows, in id order
        self._vectors = vectors if vectors is not None else self._empty()

    def _empty(self) -> Any:
        if self._own_search is not None:
            return np.zeros((0, self.dim), np.float32)
        import faiss

        return faiss.IndexFlatL2(self.dim)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def last_id(self) -> int:
        return int(self.ids[-1]) if len(self.ids) else 0

    @property
    def vector_count(self) -> int:
        own = self._own_search is not None
        return len(self._vectors) if own else int(self._vectors.ntotal)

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

    def add_vectors(self, desc: np.ndarray) -> None:
        desc = np.ascontiguousarray(desc, dtype=np.float32).reshape(-1, self.dim)
        if self._own_search is not None:
            self._vectors = np.concatenate([self._vectors, desc])
        else:
            self._vectors.add(desc)

    def append(self, ids: np.ndarray, sequences: Sequence[str], stamps_s, desc: np.ndarray) -> None:
        self.add_places(ids, sequences, stamps_s)
        self.add_vectors(desc)

    # ------------------------------------------------------------------------------ file form
    def serialize(self) -> bytes | None:
        """The faiss index as bytes (None for a method's own search: rebuilt from SQLite)."""
        if self._own_search is not None:
            return None
        import faiss

        return faiss.serialize_index(self._vectors).tobytes()

    @staticmethod
    def deserialize(data: bytes) -> Any:
        import faiss

        return faiss.deserialize_index(np.frombuffer(data, dtype=np.uint8))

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
        if self._own_search is not None:  # the method's own retrieval (Scan Context)
            keep = np.ones(len(self), bool)
            keep[excluded] = False
            rows = np.flatnonzero(keep)
            idx, dist = self._own_search(self._vectors[rows], query, k)
            return rows[idx[0]], dist[0]
        return self._faiss_search(query, k, excluded)

    def _faiss_search(self, query: np.ndarray, k: int, excluded: np.ndarray):
        import faiss

        from helios_lpr.evaluation.retrieval import finish_candidates

        k_ask = min(len(self) - len(excluded), k + _TIE_MARGIN)
        params = None
        if len(excluded) > _FILTER_AFTER:  # many: faiss skips them (slower per row)
            inner = faiss.IDSelectorBatch(np.ascontiguousarray(excluded, dtype=np.int64))
            params = faiss.SearchParameters(sel=faiss.IDSelectorNot(inner))
        elif len(excluded):  # a few: ask for that many more and drop them
            k_ask = min(len(self), k_ask + len(excluded))
        distances, rows = self._vectors.search(query, k_ask, params=params)  # (1, k_ask)
        found = (rows[0] >= 0) & ~np.isin(rows[0], excluded)
        cand = rows[0][found]
        vectors = self._vectors.reconstruct_batch(cand)  # (C, D): the exact tie rule of evaluate
        local, dist = finish_candidates(
            vectors, query, np.arange(len(cand))[None], distances[:, found], "l2", k
        )
        return cand[local[0]], dist[0]
