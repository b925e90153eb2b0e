"""Batch-hard triplet loss with masks (the MinkLoc3D family; CASSPR and CrossLoc3D baselines).

For each anchor with at least one positive and one negative, the hardest positive (largest distance)
and the hardest negative (smallest distance) are mined on detached Euclidean distances; per triplet
relu(d(a, p) - d(a, n) + margin), margin 0.2. With ``swap``
(``TripletMarginLoss(swap=True)`` in MinkLoc3D, CASSPR and CrossLoc3D's ``losses/triplet_loss.py``)
the negative distance is min(d(a, n), d(p, n)).
The reduction averages the triplets with a non-zero loss (pytorch-metric-learning's
AvgNonZeroReducer); embeddings are not normalised (``normalize_embeddings = False`` in the benchmark
configs).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from helios_lpr.losses.guided_triplet import avg_nonzero
from helios_lpr.losses.masks import BatchMasks

if TYPE_CHECKING:  # pragma: no cover
    from helios_lpr.config import LossConfig


class BatchHardTripletLoss:
    """``loss(embeddings (B, D), masks) -> (loss, stats)``."""

    def __init__(self, margin: float = 0.2, swap: bool = True) -> None:
        if margin <= 0:
            raise ValueError(f"BatchHardTripletLoss: margin must be > 0, got {margin}")
        self.margin, self.swap = margin, swap

    @classmethod
    def from_config(cls, cfg: LossConfig) -> BatchHardTripletLoss:
        return cls(margin=cfg.triplet_margin)

    def __call__(
        self, embeddings: torch.Tensor, masks: BatchMasks
    ) -> tuple[torch.Tensor, dict[str, float]]:
        embeddings = embeddings.float()
        dist = torch.cdist(embeddings, embeddings)  # (B, B)
        d = dist.detach()
        hardest_pos = d.masked_fill(~masks.positive, float("-inf")).argmax(dim=1)  # (B,)
        hardest_neg = d.masked_fill(~masks.negative, float("inf")).argmin(dim=1)  # (B,)
        anchors = torch.nonzero(masks.positive.any(dim=1) & masks.negative.any(dim=1)).squeeze(1)
        if anchors.numel() == 0:
            zero = embeddings.sum() * 0.0
            return zero, {"loss": 0.0, "triplets": 0.0, "active": 0.0}
        p, n = hardest_pos[anchors], hardest_neg[anchors]
        d_an = dist[anchors, n]
        if self.swap:
            d_an = torch.minimum(d_an, dist[p, n])
        losses = torch.relu(dist[anchors, p] - d_an + self.margin)  # (T,)
        loss = avg_nonzero(losses)
        return loss, {
            "loss": float(loss.detach()),
            "triplets": float(anchors.numel()),
            "active": float((losses > 0).sum()),
        }
