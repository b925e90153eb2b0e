"""Batch masks: which pairs of a batch are positives, semi-positives and negatives (NETWORK.md 6).

The authors' collate labels the diagonal (and repeated dataset indices) negative, so every query
becomes its own closest negative (NETWORK.md bug 1). Here a pair of elements with the same dataset
index is in none of the three masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class BatchMasks:
    """positive, semi, negative: (B, B) bool, row = query; overlap: (B, B) float32 ov(q, item)."""

    positive: torch.Tensor
    semi: torch.Tensor
    negative: torch.Tensor
    overlap: torch.Tensor

    def __post_init__(self) -> None:
        b = self.positive.shape[0]
        for name in ("positive", "semi", "negative", "overlap"):
            value = getattr(self, name)
            if value.shape != (b, b):
                raise ValueError(
                    f"BatchMasks.{name} has shape {tuple(value.shape)}, expected ({b}, {b})"
                )
        if (self.positive & self.semi).any() or ((self.positive | self.semi) & self.negative).any():
            raise ValueError("BatchMasks: positive, semi and negative masks must be disjoint")
        if torch.diagonal(self.positive | self.semi | self.negative).any():
            raise ValueError("BatchMasks: a batch element cannot be paired with itself")

    @property
    def batch_size(self) -> int:
        return int(self.positive.shape[0])

    def to(self, device: torch.device | str) -> BatchMasks:
        return BatchMasks(
            *(t.to(device) for t in (self.positive, self.semi, self.negative, self.overlap))
        )


def masks_from_overlap(
    overlap_block: np.ndarray | torch.Tensor,
    indices: np.ndarray | torch.Tensor | list[int],
    pos_thr: float = 0.5,
    neg_thr: float = 0.0,
) -> BatchMasks:
    """Class of each batch pair: positive ov > pos_thr, semi neg_thr < ov <= pos_thr, else negative.

    overlap_block: (B, B) overlaps between the batch items (PairIndex.overlap_block); indices: (B,)
    dataset indices, used to drop pairs of the same scan (the diagonal and any duplicates).
    """
    ov = torch.as_tensor(np.asarray(overlap_block), dtype=torch.float32)
    idx = torch.as_tensor(np.asarray(indices), dtype=torch.int64)
    if ov.ndim != 2 or ov.shape[0] != ov.shape[1] or idx.shape != (ov.shape[0],):
        raise ValueError(
            f"masks_from_overlap: overlap block {tuple(ov.shape)} and indices {tuple(idx.shape)} "
            "disagree"
        )
    if not pos_thr > neg_thr:
        raise ValueError(f"masks_from_overlap: pos_thr {pos_thr} must exceed neg_thr {neg_thr}")
    other = idx[:, None] != idx[None, :]  # (B, B): False on the diagonal and for duplicated scans
    positive = (ov > pos_thr) & other
    semi = (ov > neg_thr) & (ov <= pos_thr) & other
    negative = (ov <= neg_thr) & other
    return BatchMasks(positive, semi, negative, ov.contiguous())
