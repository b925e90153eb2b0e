"""Metric losses on (B, D) embeddings and `BatchMasks`; no data imports.

`LOSSES` maps `loss.kind` to a class; `build_loss(cfg)` makes the configured one. Every loss
is called as `loss(embeddings (B, D), masks) -> (Tensor, dict[str, float])`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from helios_lpr.losses.batch_hard_triplet import BatchHardTripletLoss
from helios_lpr.losses.guided_triplet import (
    CombinedLoss,
    GuidedTripletLoss,
    HeliosLoss,
    TripletBothLoss,
    TripletPSLoss,
    TripletSNLoss,
    TSAPAllLoss,
    TSAPLoss,
)
from helios_lpr.losses.masks import BatchMasks, masks_from_overlap
from helios_lpr.losses.quadruplet import LazyQuadrupletLoss
from helios_lpr.losses.tsap import TruncatedSmoothAP

if TYPE_CHECKING:  # pragma: no cover
    from helios_lpr.config import LossConfig

LOSSES: dict[str, type] = {
    "helios": HeliosLoss,
    "tsap": TSAPLoss,
    "tsap_all": TSAPAllLoss,
    "triplet_sn": TripletSNLoss,
    "triplet_ps": TripletPSLoss,
    "triplet_both": TripletBothLoss,
    "lazy_quadruplet": LazyQuadrupletLoss,  # PointNetVLAD baseline
    "batch_hard_triplet": BatchHardTripletLoss,  # CASSPR / CrossLoc3D baselines
}


def build_loss(cfg: LossConfig) -> Any:
    """The loss of `cfg.kind`, configured from `cfg`."""
    if cfg.kind not in LOSSES:
        raise ValueError(f"loss.kind {cfg.kind!r} is not available; known: {sorted(LOSSES)}")
    return LOSSES[cfg.kind].from_config(cfg)


__all__ = [
    "LOSSES",
    "BatchMasks",
    "CombinedLoss",
    "GuidedTripletLoss",
    "TruncatedSmoothAP",
    "build_loss",
    "masks_from_overlap",
]
