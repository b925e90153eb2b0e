"""Scan Context (Kim and Kim, IROS 2018): a polar max-height image, ring-key retrieval, column-shift
distance.

A second handcrafted reference next to SOLID. Settings are the authors' defaults: 20 rings x 60
sectors over 80 m of horizontal range; a bin holds the highest ``z + lidar_height_m`` of its points
(empty bins 0). Retrieval: the ring key (mean of each ring over the sectors, yaw invariant)
preselects candidates by Euclidean distance; each candidate is re-ranked by the Scan Context
distance, 1 - the best (over all 60 column shifts) mean cosine similarity of the columns that are
non-empty in both images.

Differences from the authors' code: every shift is scored (their C++ first aligns with the sector
key and searches a few shifts around it; their Python scores every shift, as here); when more than
``num_candidates`` neighbours are asked for, that many ring-key candidates are re-ranked instead, so
that a Recall@30 protocol gets 30 re-ranked results; a pair with no common non-empty column gets
distance 1 (the authors' Python divides by zero).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from helios_lpr.handcrafted.base import check_points, check_search_inputs

_EMPTY = -1000.0  # the authors' NO_POINT marker; replaced by 0 once every point is binned


@dataclass(frozen=True)
class ScanContext:
    """Scan Context descriptor (flattened ring-major image) with its own two-stage retrieval."""

    name: str = "scancontext"
    num_rings: int = 20
    num_sectors: int = 60
    max_range_m: float = 80.0
    lidar_height_m: float = 2.0  # added to z so that ground bins are positive, as the authors do
    num_candidates: int = 10
    chunk: int = 256  # queries per block in the ring-key search (bounds memory)

    @property
    def descriptor_dim(self) -> int:
        return self.num_rings * self.num_sectors

    def describe(self, points_m: np.ndarray) -> np.ndarray:
        """(N, 3|4) scan in metres -> (num_rings * num_sectors,) float32 image, ring-major."""
        xyz = check_points(points_m, "ScanContext.describe")
        horizontal_m = np.hypot(xyz[:, 0], xyz[:, 1])
        inside = horizontal_m <= self.max_range_m
        xyz, horizontal_m = xyz[inside], horizontal_m[inside]
        azimuth_deg = np.mod(np.rad2deg(np.arctan2(xyz[:, 1], xyz[:, 0])), 360.0)

        ring = np.floor(horizontal_m / self.max_range_m * self.num_rings).astype(np.int64)
        sector = np.floor(azimuth_deg / 360.0 * self.num_sectors).astype(np.int64)
        ring = np.minimum(ring, self.num_rings - 1)
        sector = np.minimum(sector, self.num_sectors - 1)  # azimuth may round to exactly 360

        image = np.full(self.num_rings * self.num_sectors, _EMPTY)
        np.maximum.at(image, ring * self.num_sectors + sector, xyz[:, 2] + self.lidar_height_m)
        image[image == _EMPTY] = 0.0
        return image.astype(np.float32)

    def ring_keys(self, descriptors: np.ndarray) -> np.ndarray:
        """(M, D) flattened images -> (M, num_rings) ring keys (mean over sectors)."""
        m = len(descriptors)
        images = descriptors.reshape(m, self.num_rings, self.num_sectors)  # (M, R, S)
        return images.mean(axis=2)

    def distance(self, query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One (D,) query vs (C, D) candidates -> (distances (C,), best column shift (C,)).

        Shift s compares query column j with candidate column (j - s) mod S, i.e. the candidate
        rotated by s sectors.
        """
        r, s = self.num_rings, self.num_sectors
        q_unit, q_valid = _unit_columns(query.reshape(1, r, s))  # (1, R, S), (1, S)
        c_unit, c_valid = _unit_columns(candidates.reshape(-1, r, s))  # (C, R, S), (C, S)
        # rolled[shift, col] = the candidate column compared with query column col
        rolled = (np.arange(s)[None, :] - np.arange(s)[:, None]) % s  # (S, S)
        c_rolled = c_unit[:, :, rolled]  # (C, R, shift, S)
        valid = q_valid[:, None, :] & c_valid[:, rolled]  # (C, shift, S)
        cos = np.einsum("rj,crsj->csj", q_unit[0], c_rolled)  # (C, shift, S)
        engaged = valid.sum(axis=2)  # (C, shift)
        mean_cos = np.where(engaged > 0, (cos * valid).sum(axis=2) / np.maximum(engaged, 1), 0.0)
        best = mean_cos.argmax(axis=1)
        return 1.0 - mean_cos.max(axis=1), best

    def search(
        self, db: np.ndarray, queries: np.ndarray, k: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """(M, D) database, (Q, D) queries -> (indices (Q, k'), distances (Q, k')), k' = min(k, M).

        Nearest first by Scan Context distance among the ring-key candidates.
        """
        db = np.asarray(db, dtype=np.float64)
        queries = np.asarray(queries, dtype=np.float64)
        k = check_search_inputs(db, queries, k, self.descriptor_dim, "ScanContext.search")
        n_cand = min(max(self.num_candidates, k), len(db))
        candidates = self._ring_key_candidates(self.ring_keys(db), self.ring_keys(queries), n_cand)
        indices = np.empty((len(queries), k), dtype=np.int64)
        distances = np.empty((len(queries), k), dtype=np.float32)
        for qi, cand in enumerate(candidates):
            dist, _ = self.distance(queries[qi], db[cand])
            order = np.argsort(dist, kind="stable")[:k]  # ties keep the ring-key order
            indices[qi], distances[qi] = cand[order], dist[order]
        return indices, distances

    def _ring_key_candidates(self, db_keys: np.ndarray, q_keys: np.ndarray, n: int) -> np.ndarray:
        """(Q, n) indices of the n nearest ring keys, nearest first (exact, blocked brute force)."""
        out = np.empty((len(q_keys), n), dtype=np.int64)
        db_sq = np.einsum("ij,ij->i", db_keys, db_keys)
        for start in range(0, len(q_keys), self.chunk):
            block = q_keys[start : start + self.chunk]
            block_sq = np.einsum("ij,ij->i", block, block)
            d2 = db_sq[None, :] - 2.0 * block @ db_keys.T + block_sq[:, None]  # (q, M)
            if n < len(db_keys):
                part = np.argpartition(d2, n - 1, axis=1)[:, :n]  # (q, n) unordered
            else:
                part = np.broadcast_to(np.arange(len(db_keys)), d2.shape)
            order = np.argsort(np.take_along_axis(d2, part, axis=1), axis=1, kind="stable")
            out[start : start + len(block)] = np.take_along_axis(part, order, axis=1)
        return out


def _unit_columns(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(C, R, S) images -> column-normalised images and (C, S) masks of non-empty columns."""
    norms = np.linalg.norm(images, axis=1)  # (C, S)
    valid = norms > 0
    return images / np.where(valid, norms, 1.0)[:, None, :], valid
