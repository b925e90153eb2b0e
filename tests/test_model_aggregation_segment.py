"""Per-scan reductions over the batch index (model/segment.py)."""

from __future__ import annotations

import pytest
import torch

from helios_lpr.model.segment import pad_by_batch, segment_max, segment_mean, segment_sum


def test_pad_by_batch_keeps_row_order_inside_each_scan_for_an_unsorted_batch():
    batch = torch.tensor([1, 0, 1, 2, 0, 1])
    values = torch.arange(6, dtype=torch.float32)[:, None] * torch.ones(1, 2)
    padded, mask = pad_by_batch(values, batch, 4, fill=-1.0)
    assert padded.shape == (4, 3, 2)
    assert padded[:, :, 0].tolist() == [[1, 4, -1], [0, 2, 5], [3, -1, -1], [-1, -1, -1]]
    assert mask.sum(1).tolist() == [2, 3, 1, 0]


def test_segment_reductions_match_a_loop(rng):
    batch = torch.from_numpy(rng.integers(0, 5, 400))
    values = torch.from_numpy(rng.normal(size=(400, 7)).astype("float32"))
    for b in range(5):
        rows = values[batch == b]
        torch.testing.assert_close(segment_sum(values, batch, 5)[b], rows.sum(0))
        torch.testing.assert_close(segment_mean(values, batch, 5)[b], rows.mean(0))
        torch.testing.assert_close(segment_max(values, batch, 5)[b], rows.max(0).values)


def test_segment_gradients_flow_to_the_rows():
    values = torch.randn(10, 3, requires_grad=True)
    batch = torch.tensor([0] * 4 + [1] * 6)
    segment_mean(values, batch, 2).sum().backward()
    torch.testing.assert_close(values.grad[:4], torch.full((4, 3), 0.25))
    torch.testing.assert_close(values.grad[4:], torch.full((6, 3), 1 / 6))


def test_out_of_range_batch_indices_and_empty_scans_raise():
    values = torch.randn(3, 2)
    with pytest.raises(ValueError, match=r"\[0, 2\)"):
        segment_sum(values, torch.tensor([0, 1, 2]), 2)
    with pytest.raises(ValueError, match="no voxels"):
        segment_mean(values, torch.tensor([0, 0, 2]), 3)
    assert segment_sum(values, torch.tensor([0, 0, 2]), 3)[1].tolist() == [0.0, 0.0]
