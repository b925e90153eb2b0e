"""Lazy quadruplet loss (PointNetVLAD, Uy and Lee 2018) on a batch with masks.

The reference works on tuples (query, 2 positives, 18 negatives, one "other" negative n* that is
negative to every member of the tuple), with squared Euclidean distances and, as the benchmark runs
it (lazy, hardest positive, margins 0.5 / 0.2, mean over queries):

    L = max_j [m1 + d(q, p_hard) - d(q, n_j)]_+ + max_j [m2 + d(q, p_hard) - d(n*, n_j)]_+

with p_hard the farthest positive. Here the tuple comes from the batch masks: every batch element is
a positive or negative of each anchor, and n* is drawn (seeded generator) among the anchor's
negatives that are also negative to all of its positives; the second max runs over the anchor's
negatives that are negative to n*. Anchors without a positive and a negative are skipped; anchors
without a valid n* contribute only the first term.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from helios_lpr.losses.masks import BatchMasks

if TYPE_CHECKING:  # pragma: no cover
    from helios_lpr.config import LossConfig


class LazyQuadrupletLoss:
    """``loss(embeddings (B, D), masks) -> (loss, stats)``."""

    def __init__(
        self, margin1: float = 0.5, margin2: float = 0.2, lazy: bool = True, seed: int = 0
    ) -> None:
        if margin1 <= 0 or margin2 <= 0:
            raise ValueError(f"LazyQuadrupletLoss: margins must be > 0, got {margin1}, {margin2}")
        self.margin1, self.margin2, self.lazy = margin1, margin2, lazy
        self.generator = torch.Generator().manual_seed(seed)

    @classmethod
    def from_config(cls, cfg: LossConfig) -> LazyQuadrupletLoss:
        # m1 = 0.5 is PointNetVLAD's fixed first margin; m2 takes the configured triplet margin.
        return cls(margin1=0.5, margin2=cfg.triplet_margin)

    def _reduce(self, hinge: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(T, B) hinge terms, (T, B) mask -> (T,): max (lazy) or sum over the valid entries."""
        hinge = hinge * valid
        return hinge.max(dim=1).values if self.lazy else hinge.sum(dim=1)

    def _other_negatives(self, masks: BatchMasks, anchors: torch.Tensor) -> torch.Tensor:
        """(T,) index of n* per anchor, -1 where none is valid."""
        pos, neg = masks.positive[anchors].float(), masks.negative
        # n is negative to all positives of the anchor: no positive p with neg[p, n] False.
        not_neg_to_pos = (pos @ (~neg).float()) > 0  # (T, B)
        candidates = neg[anchors] & ~not_neg_to_pos & neg.any(dim=1)[None, :]
        scores = torch.rand(candidates.shape, generator=self.generator).to(candidates.device)
        choice = scores.masked_fill(~candidates, -1.0).argmax(dim=1)
        return torch.where(candidates.any(dim=1), choice, torch.full_like(choice, -1))

    def __call__(
        self, embeddings: torch.Tensor, masks: BatchMasks
    ) -> tuple[torch.Tensor, dict[str, float]]:
        embeddings = embeddings.float()
        sq = torch.cdist(embeddings, embeddings).pow(2)  # (B, B) squared Euclidean
        anchors = torch.nonzero(masks.positive.any(dim=1) & masks.negative.any(dim=1)).squeeze(1)
        if anchors.numel() == 0:
            zero = embeddings.sum() * 0.0
            return zero, {"loss": 0.0, "triplet": 0.0, "second": 0.0, "tuples": 0.0}
        d_pos = sq[anchors].masked_fill(~masks.positive[anchors], float("-inf")).max(dim=1).values
        neg = masks.negative[anchors]  # (T, B)
        triplet = self._reduce(torch.relu(self.margin1 + d_pos[:, None] - sq[anchors]), neg)

        other = self._other_negatives(masks, anchors)  # (T,)
        has_other = other >= 0
        second = torch.zeros_like(triplet)
        if has_other.any():
            o = other[has_other]
            valid = neg[has_other] & masks.negative[o]  # negatives of the anchor and of n*
            hinge = torch.relu(self.margin2 + d_pos[has_other, None] - sq[o])
            second = second.masked_scatter(has_other, self._reduce(hinge, valid))
        loss = (triplet + second).mean()
        return loss, {
            "loss": float(loss.detach()),
            "triplet": float(triplet.mean().detach()),
            "second": float(second.mean().detach()),
            "tuples": float(anchors.numel()),
        }
