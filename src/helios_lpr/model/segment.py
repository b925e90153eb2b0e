"""Per-scan reductions over the rows of a flat (N, ...) tensor, grouped by batch index.

All reductions go through `pad_by_batch` (a gather into [B, N_max, ...] plus a mask) instead of
atomics-based `index_add`, so reruns are bit-identical on every device.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


def segment_counts(batch: Tensor, batch_size: int) -> Tensor:
    """(N,) batch index -> (B,) rows per scan."""
    if batch.numel() and (int(batch.min()) < 0 or int(batch.max()) >= batch_size):
        raise ValueError(
            f"helios_lpr.model.segment: batch indices must lie in [0, {batch_size}), got "
            f"[{int(batch.min())}, {int(batch.max())}]"
        )
    return torch.bincount(batch, minlength=batch_size)


def require_nonempty(counts: Tensor, what: str) -> None:
    """Raise when a scan has no rows (a descriptor of nothing is undefined)."""
    empty = torch.nonzero(counts == 0).squeeze(1)
    if empty.numel():
        raise ValueError(f"{what}: scan(s) {empty.tolist()} of the batch have no voxels")


@dataclass
class Segments:
    """How (N, ...) rows of a batch pad into (B, N_max, ...): computed once per voxel set
    (``segments_of``), so the padding itself makes no tensor-to-Python conversion.

    counts: (B,) rows per scan; order: (N,) rows grouped by scan (stable); flat_index: (N,) slot of
    each grouped row in the flattened (B N_max) padding; mask: (B, N_max) bool, True on real rows;
    n_max: the largest count; empty: scans without rows.
    """

    counts: Tensor
    order: Tensor
    flat_index: Tensor
    mask: Tensor
    n_max: int
    empty: list[int]

    @property
    def batch_size(self) -> int:
        return self.counts.shape[0]


def segments_of(batch: Tensor, batch_size: int) -> Segments:
    """(N,) batch index -> its Segments (batch indices validated)."""
    counts = segment_counts(batch, batch_size)
    n_max = int(counts.max()) if batch_size else 0
    order = torch.argsort(batch, stable=True)
    start = torch.cumsum(counts, 0) - counts
    sorted_batch = batch.index_select(0, order)  # index_select: ~2x faster than t[i] on CPU
    slot = torch.arange(batch.shape[0], device=batch.device) - start.index_select(0, sorted_batch)
    flat_index = sorted_batch * n_max + slot  # (N,) row in the flattened padded tensor
    mask = torch.zeros(batch_size * n_max, dtype=torch.bool, device=batch.device)
    mask.index_fill_(0, flat_index, True)
    empty = torch.nonzero(counts == 0).squeeze(1).tolist()
    return Segments(counts, order, flat_index, mask.reshape(batch_size, n_max), n_max, empty)


def pad_by_batch(
    values: Tensor,
    batch: Tensor,
    batch_size: int,
    fill: float = 0.0,
    segments: Segments | None = None,
) -> tuple[Tensor, Tensor]:
    """(N, ...) rows -> ((B, N_max, ...) padded with ``fill``, (B, N_max) bool mask of real rows).

    Rows keep their relative order inside each scan; the batch index need not be sorted.
    ``segments``: ``segments_of(batch, batch_size)`` computed beforehand (then reused as given).
    """
    seg = segments_of(batch, batch_size) if segments is None else segments
    n_max = seg.n_max
    padded = values.new_full((seg.batch_size * n_max, *values.shape[1:]), fill)
    # the slots are distinct: a copy, no accumulation
    padded = padded.index_copy(0, seg.flat_index, values.index_select(0, seg.order))
    return padded.reshape(seg.batch_size, n_max, *values.shape[1:]), seg.mask


def segment_sum(
    values: Tensor, batch: Tensor, batch_size: int, segments: Segments | None = None
) -> Tensor:
    """(N, C) -> (B, C) per-scan sums (0 for a scan without rows)."""
    padded, _ = pad_by_batch(values, batch, batch_size, 0.0, segments)
    return padded.sum(1)


def segment_mean(
    values: Tensor, batch: Tensor, batch_size: int, segments: Segments | None = None
) -> Tensor:
    """(N, C) -> (B, C) per-scan means; raises on a scan without rows."""
    seg = segments_of(batch, batch_size) if segments is None else segments
    if seg.empty:
        raise ValueError(
            f"helios_lpr.model.segment.segment_mean: scan(s) {seg.empty} of the batch have no "
            "voxels"
        )
    shape = (batch_size,) + (1,) * (values.dim() - 1)
    return segment_sum(values, batch, batch_size, seg) / seg.counts.reshape(shape).to(values.dtype)


def segment_max(values: Tensor, batch: Tensor, batch_size: int) -> Tensor:
    """(N, C) -> (B, C) per-scan maxima; raises on a scan without rows."""
    padded, mask = pad_by_batch(values, batch, batch_size, 0.0)
    require_nonempty(mask.sum(1), "helios_lpr.model.segment.segment_max")
    mask = mask.reshape(*mask.shape, *(1,) * (values.dim() - 1))
    return padded.masked_fill(~mask, -torch.inf).amax(1)
