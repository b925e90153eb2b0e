"""Recall@N (PROTOCOL.md 4.2), precision-recall / F1max, and the AR@N mean over pairs (4.4).

Recalls are fractions in [0, 1] (the benchmark prints percentages; Table I prints them / 100).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def first_correct_rank(correct: np.ndarray) -> np.ndarray:
    """(Q, K) bool "retrieved item r is a true neighbour" -> (Q,) first such rank (0-based), -1 if
    none."""
    correct = np.asarray(correct, dtype=bool)
    hit = correct.any(axis=1)
    return np.where(hit, correct.argmax(axis=1), -1).astype(np.int64)


def recall_at_n(first_rank: np.ndarray, num_evaluated: int, top_k: int = 30) -> np.ndarray:
    """Recall@1..top_k: cumsum of first-hit counts per rank / num_evaluated (the benchmark's loop).

    first_rank: (Q,) first correct rank of each evaluated query, -1 when none of the top_k is
      correct.
    """
    if num_evaluated <= 0:
        raise ValueError(
            "recall_at_n: num_evaluated must be positive (pairs without queries have None)"
        )
    first_rank = np.asarray(first_rank, dtype=np.int64)
    if first_rank.size > num_evaluated:
        raise ValueError(
            f"recall_at_n: {first_rank.size} ranks for {num_evaluated} evaluated queries"
        )
    hits = np.bincount(first_rank[(first_rank >= 0) & (first_rank < top_k)], minlength=top_k)
    return np.cumsum(hits[:top_k]) / float(num_evaluated)


def mean_recall(recalls: list[np.ndarray | list[float] | None]) -> list[float] | None:
    """AR@N: the unweighted mean over pairs (each pair once, any size); None pairs skipped."""
    kept = [np.asarray(r, dtype=np.float64) for r in recalls if r is not None]
    if not kept:
        return None
    return np.mean(np.stack(kept), axis=0).tolist()


@dataclass
class PRCurve:
    """Precision/recall over a threshold on the top-1 descriptor distance.

    A query is accepted when its top-1 distance <= threshold; accepted and correct is a true
    positive, accepted and wrong a false positive; recall = true positives / queries that have a
    true neighbour.
    """

    thresholds: np.ndarray  # (T,) ascending top-1 distances
    precision: np.ndarray  # (T,)
    recall: np.ndarray  # (T,)

    @property
    def f1(self) -> np.ndarray:
        denom = self.precision + self.recall
        return np.divide(
            2 * self.precision * self.recall, denom, out=np.zeros_like(denom), where=denom > 0
        )

    @property
    def f1_max(self) -> float:
        return float(self.f1.max()) if self.f1.size else 0.0


def pr_curve(top1_distance: np.ndarray, top1_correct: np.ndarray, has_true: np.ndarray) -> PRCurve:
    """PR curve of all considered queries (those without a true neighbour can only be false
    positives). Ties in distance are accepted together."""
    distance = np.asarray(top1_distance, dtype=np.float64)
    correct = np.asarray(top1_correct, dtype=bool)
    has_true = np.asarray(has_true, dtype=bool)
    if not (distance.shape == correct.shape == has_true.shape) or distance.ndim != 1:
        raise ValueError(
            "pr_curve: top1_distance, top1_correct and has_true must be equal-length 1-D"
        )
    if np.any(correct & ~has_true):
        raise ValueError("pr_curve: a query is marked correct without having a true neighbour")
    if distance.size == 0:  # e.g. an intra pair whose queries all fall in the warm-up
        return PRCurve(np.zeros(0), np.zeros(0), np.zeros(0))
    order = np.argsort(distance, kind="stable")
    d, c = distance[order], correct[order]
    tp = np.cumsum(c)
    fp = np.cumsum(~c)
    last = np.r_[d[1:] != d[:-1], True]  # one point per distinct threshold
    positives = max(int(has_true.sum()), 1)
    return PRCurve(
        thresholds=d[last], precision=tp[last] / (tp[last] + fp[last]), recall=tp[last] / positives
    )


def merge_pr_inputs(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> PRCurve:
    """One PR curve over the queries of several pairs (e.g. a Narrow/Wide cell)."""
    if not parts:
        return PRCurve(np.zeros(0), np.zeros(0), np.zeros(0))
    return pr_curve(*(np.concatenate([p[i] for p in parts]) for i in range(3)))
