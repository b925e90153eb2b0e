"""Batch-hard triplet and lazy quadruplet losses on hand-made embeddings and masks."""

from __future__ import annotations

import pytest
import torch

from helios_lpr.losses import LOSSES, BatchMasks
from helios_lpr.losses.batch_hard_triplet import BatchHardTripletLoss
from helios_lpr.losses.quadruplet import LazyQuadrupletLoss


def _masks(places: list[int]) -> BatchMasks:
    """Positives: same place (not itself); negatives: other places; no semi-positives."""
    p = torch.tensor(places)
    same = p[:, None] == p[None, :]
    eye = torch.eye(len(places), dtype=torch.bool)
    return BatchMasks(
        positive=same & ~eye,
        semi=torch.zeros_like(same),
        negative=~same,
        overlap=same.float(),
    )


def _points(*xs: float) -> torch.Tensor:
    return torch.tensor([[x, 0.0] for x in xs], requires_grad=True)


def test_registered_in_losses():
    assert LOSSES["batch_hard_triplet"] is BatchHardTripletLoss
    assert LOSSES["lazy_quadruplet"] is LazyQuadrupletLoss


def test_batch_hard_triplet_matches_hand_computation():
    # places A: x = 0, 0.1, 0.3; B: x = 0.35. Margin 0.2, no swap.
    emb = _points(0.0, 0.1, 0.3, 0.35)
    loss, stats = BatchHardTripletLoss(margin=0.2, swap=False)(emb, _masks([0, 0, 0, 1]))
    # anchor 0: 0.3 - 0.35 + 0.2 = 0.15; anchor 1: 0.2 - 0.25 + 0.2 = 0.15; anchor 2: 0.3 - 0.05 +
    # 0.2 = 0.45; anchor 3 has no positive. Mean over the non-zero triplets.
    assert loss.item() == pytest.approx((0.15 + 0.15 + 0.45) / 3, abs=1e-6)
    assert stats["triplets"] == 3 and stats["active"] == 3
    loss.backward()
    assert emb.grad.abs().sum() > 0


def test_swap_uses_the_closer_of_anchor_and_positive_to_the_negative():
    emb = _points(0.0, 0.3, 0.35)
    loss, _ = BatchHardTripletLoss(margin=0.2, swap=True)(emb, _masks([0, 0, 1]))
    # anchor 0: d(a,p)=0.3, d(a,n)=0.35, d(p,n)=0.05 -> 0.3 - 0.05 + 0.2 = 0.45
    # anchor 1: d(a,p)=0.3, d(a,n)=0.05, d(p,n)=0.35 -> 0.3 - 0.05 + 0.2 = 0.45
    assert loss.item() == pytest.approx(0.45, abs=1e-6)


def test_separated_embeddings_give_zero_triplet_loss():
    emb = _points(0.0, 0.01, 5.0, 5.01)
    loss, stats = BatchHardTripletLoss()(emb, _masks([0, 0, 1, 1]))
    assert loss.item() == 0.0 and stats["active"] == 0
    loss.backward()  # still differentiable


def test_lazy_quadruplet_matches_hand_computation():
    # Places 0: x = 0, 0.5; 1: x = 0.6; 2: x = 0.9 (squared distances, m1 = 0.5, m2 = 0.2).
    emb = _points(0.0, 0.5, 0.6, 0.9)
    masks = _masks([0, 0, 1, 2])
    loss, stats = LazyQuadrupletLoss(0.5, 0.2)(emb, masks)
    # Anchor 0: d_pos = 0.25; negatives 2 (0.36), 3 (0.81): first = max(0.39, 0) = 0.39.
    #   n* in {2, 3} (both negative to the positive 1); the other negative of n* gives
    #   d(2,3) = 0.09 -> 0.2 + 0.25 - 0.09 = 0.36 either way.
    # Anchor 1: d_pos = 0.25; d(1,2) = 0.01, d(1,3) = 0.16: first = 0.74; second 0.36.
    # Anchors 2 and 3 have no positive.
    assert stats["tuples"] == 2
    assert loss.item() == pytest.approx(((0.39 + 0.36) + (0.74 + 0.36)) / 2, abs=1e-5)
    loss.backward()
    assert emb.grad.abs().sum() > 0


def test_non_lazy_sums_over_negatives():
    emb = _points(0.0, 0.5, 0.6, 0.9)
    lazy, _ = LazyQuadrupletLoss(0.5, 0.2, lazy=True)(emb, _masks([0, 0, 1, 2]))
    summed, _ = LazyQuadrupletLoss(0.5, 0.2, lazy=False)(emb, _masks([0, 0, 1, 2]))
    assert summed.item() > lazy.item()


def test_quadruplet_without_other_negative_keeps_only_the_first_term():
    # Only two places: no element is negative to both the anchor's negatives and n*.
    emb = _points(0.0, 0.5, 0.6)
    loss, stats = LazyQuadrupletLoss(0.5, 0.2)(emb, _masks([0, 0, 1]))
    # anchor 0: 0.5 + 0.25 - 0.36 = 0.39; anchor 1: 0.5 + 0.25 - 0.01 = 0.74
    assert loss.item() == pytest.approx((0.39 + 0.74) / 2, abs=1e-5)
    assert stats["second"] == 0.0


def test_quadruplet_is_deterministic_for_a_seed():
    torch.manual_seed(0)
    emb = torch.randn(12, 8)
    masks = _masks([0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3])
    a = LazyQuadrupletLoss(seed=3)(emb, masks)[0]
    b = LazyQuadrupletLoss(seed=3)(emb, masks)[0]
    assert a.item() == b.item()


def test_quadruplet_separated_embeddings_give_zero():
    emb = _points(0.0, 0.01, 10.0, 10.01, 20.0, 20.01)
    loss, _ = LazyQuadrupletLoss()(emb, _masks([0, 0, 1, 1, 2, 2]))
    assert loss.item() == 0.0


def test_margins_must_be_positive():
    with pytest.raises(ValueError):
        LazyQuadrupletLoss(margin1=0.0)
    with pytest.raises(ValueError):
        BatchHardTripletLoss(margin=-1.0)
