"""Losses: slow references, separated embeddings, gradient directions, masks honoured."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from helios_lpr.config import LossConfig
from helios_lpr.losses import LOSSES, BatchMasks, build_loss, masks_from_overlap
from helios_lpr.losses.guided_triplet import CombinedLoss, triplet_term
from helios_lpr.losses.tsap import truncated_smooth_ap

OURS = ["helios", "tsap", "tsap_all", "triplet_sn", "triplet_ps", "triplet_both"]


def random_batch(b: int = 12, d: int = 5, seed: int = 0) -> tuple[torch.Tensor, BatchMasks]:
    gen = torch.Generator().manual_seed(seed)
    emb = torch.randn(b, d, generator=gen, dtype=torch.float64)
    ov = torch.rand(b, b, generator=gen, dtype=torch.float64)
    ov = (ov + ov.T) / 2
    ov[ov < 0.35] = 0.0  # some negatives
    ov.fill_diagonal_(1.0)
    masks = masks_from_overlap(ov.numpy(), np.arange(b))
    return emb, masks


def sig(x: float, tau: float) -> float:
    return 1.0 / (1.0 + math.exp(min(max(-x / tau, -50.0), 50.0)))


def slow_tsap(emb: np.ndarray, pos: np.ndarray, neg: np.ndarray, tau: float, k: int) -> float:
    b = len(emb)
    s = -np.linalg.norm(emb[:, None] - emb[None], axis=2)
    aps = []
    for q in range(b):
        positives = [j for j in range(b) if pos[q, j]]
        if not positives:
            continue
        chosen = sorted(positives, key=lambda j: -s[q, j])[:k]
        ratios = []
        for p in chosen:
            r_p = 1.0 + sum(sig(s[q, z] - s[q, p], tau) for z in positives if z != p)
            r_all = r_p + sum(sig(s[q, z] - s[q, p], tau) for z in range(b) if neg[q, z])
            ratios.append(r_p / r_all)
        aps.append(np.mean(ratios))
    return 1.0 - float(np.mean(aps))


def slow_triplet(emb, first, second, ov, pair, margin, adaptive=True) -> float:
    b = len(emb)
    d = np.linalg.norm(emb[:, None] - emb[None], axis=2)
    g = lambda x: math.log(1 + (math.e - 1) * x)  # noqa: E731
    losses = []
    for a in range(b):
        us = [j for j in range(b) if first[a, j]]
        vs = [j for j in range(b) if second[a, j]]
        if not us or not vs:
            continue
        u = max(us, key=lambda j: d[a, j])
        v = min(vs, key=lambda j: d[a, j])
        if not adaptive:
            alpha = margin
        elif pair == "ps":
            alpha = margin * (g(ov[a, u]) - g(ov[a, v]))
        else:
            alpha = margin * (g(ov[a, u]) - 0.0 + 1.0)
        losses.append(max(d[a, u] - d[a, v] + alpha, 0.0))
    nonzero = [x for x in losses if x > 0]
    return float(np.mean(nonzero)) if nonzero else 0.0


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("k", [1, 4])
def test_tsap_equals_slow_reference(seed, k):
    emb, m = random_batch(seed=seed)
    m.positive[0] = False  # a query without positives is dropped
    m.positive[:, 0] = False
    loss, _ = truncated_smooth_ap(emb, m.positive, m.negative, tau=0.1, k=k)
    ref = slow_tsap(emb.numpy(), m.positive.numpy(), m.negative.numpy(), 0.1, k)
    assert loss.item() == pytest.approx(ref, abs=1e-10)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("pair", ["ps", "sn"])
@pytest.mark.parametrize("adaptive", [True, False])
def test_guided_triplet_equals_slow_reference(seed, pair, adaptive):
    emb, m = random_batch(seed=seed)
    margin = 0.7 if pair == "ps" else 0.4  # large enough that some triplets are active
    loss, n = triplet_term(emb, m, pair, margin, adaptive=adaptive)
    first, second = (m.positive, m.semi) if pair == "ps" else (m.semi, m.negative)
    ref = slow_triplet(
        emb.numpy(), first.numpy(), second.numpy(), m.overlap.numpy(), pair, margin, adaptive
    )
    assert n > 0
    assert loss.item() == pytest.approx(ref, abs=1e-6)  # margins from float32 overlaps


def test_adaptive_margins_span_the_papers_ranges():
    # One anchor, u and v at the same embedding distance: the loss is the margin itself.
    emb = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    for ov_u, ov_v, pair, expected in [
        (1.0, 0.0, "ps", 0.02),  # alpha_ps = m1 (OV(1) - OV(0)) = m1
        (0.5, 0.5, "ps", 0.0),
        (0.5, 0.0, "sn", 0.19 * (1 + math.log(1 + (math.e - 1) * 0.5))),
        (1e-6, 0.0, "sn", 0.19 * (1 + math.log(1 + (math.e - 1) * 1e-6))),
    ]:
        ov = torch.zeros(3, 3, dtype=torch.float64)
        ov[0, 1], ov[0, 2] = ov_u, ov_v
        first, second = torch.zeros(3, 3, dtype=torch.bool), torch.zeros(3, 3, dtype=torch.bool)
        first[0, 1] = second[0, 2] = True
        empty = torch.zeros(3, 3, dtype=torch.bool)
        if pair == "ps":
            m = BatchMasks(first, second, empty, ov)
        else:
            m = BatchMasks(empty, first, second, ov)
        margin = 0.02 if pair == "ps" else 0.19
        assert triplet_term(emb, m, pair, margin)[0].item() == pytest.approx(expected, abs=1e-7)


def separated_batch() -> tuple[torch.Tensor, BatchMasks]:
    """Two places far apart; each = 2 groups of 3 scans (A, B) that are semi-positive."""
    centres = [0.0, 1.0, 10.0, 11.0]  # A1 B1 A2 B2 on a line, 3 identical scans each
    emb = torch.tensor([[c, 0.0] for c in centres for _ in range(3)], dtype=torch.float64)
    group = np.repeat(np.arange(4), 3)
    ov = np.zeros((12, 12))
    same, place = group[:, None] == group[None], (group[:, None] // 2) == (group[None] // 2)
    ov[place] = 0.3
    ov[same] = 0.9
    return emb, masks_from_overlap(ov, np.arange(12))


@pytest.mark.parametrize("kind", OURS)
def test_zero_loss_on_perfectly_separated_embeddings(kind):
    emb, m = separated_batch()
    loss, terms = build_loss(LossConfig(kind=kind))(emb, m)
    assert loss.item() == pytest.approx(0.0, abs=1e-12), terms


def test_self_is_not_a_negative():
    # Authors' bug 1: with the diagonal negative, AP with one perfect positive caps at ~0.5.
    emb = torch.tensor([[0.0], [0.0], [5.0], [5.0]], dtype=torch.float64)
    ov = np.array([[1, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 1], [0, 0, 1, 1]], dtype=np.float64)
    m = masks_from_overlap(ov, np.arange(4))
    loss, _ = truncated_smooth_ap(emb, m.positive, m.negative)
    assert loss.item() == pytest.approx(0.0, abs=1e-12)
    buggy_negative = m.negative | torch.eye(4, dtype=torch.bool)
    buggy, _ = truncated_smooth_ap(emb, m.positive, buggy_negative)
    assert buggy.item() == pytest.approx(1 / 3, abs=1e-3)  # R_P / R_all = 1 / (1 + 0.5 + ...)


def test_masks_exclude_diagonal_and_duplicates():
    ov = np.full((4, 4), 0.7, dtype=np.float32)
    ov[0, 3] = ov[3, 0] = 0.0
    ov[1, 2] = ov[2, 1] = 0.2
    m = masks_from_overlap(ov, np.array([5, 5, 8, 9]))  # items 0 and 1 are the same scan
    union = m.positive | m.semi | m.negative
    assert not union.diagonal().any()
    assert not union[0, 1] and not union[1, 0]
    assert m.negative[0, 3] and m.semi[1, 2] and m.positive[0, 2]
    assert m.overlap.dtype == torch.float32


def test_batch_masks_reject_self_pairs_and_overlaps():
    eye = torch.eye(3, dtype=torch.bool)
    zero = torch.zeros(3, 3, dtype=torch.bool)
    with pytest.raises(ValueError, match="itself"):
        BatchMasks(eye, zero, zero, torch.zeros(3, 3))
    one = zero.clone()
    one[0, 1] = True
    with pytest.raises(ValueError, match="disjoint"):
        BatchMasks(one, one, zero, torch.zeros(3, 3))


@pytest.mark.parametrize("kind", OURS)
def test_gradient_step_pulls_positives_in_and_pushes_negatives_out(kind):
    gen = torch.Generator().manual_seed(0)
    b = 16
    group = torch.arange(b) // 4  # 4 places of 4 scans
    ov = torch.where(group[:, None] == group[None], 0.9, 0.0).double()
    ov[(group[:, None] - group[None]).abs() == 1] = 0.25  # neighbouring places: semi-positive
    m = masks_from_overlap(ov.numpy(), np.arange(b))
    emb = torch.randn(b, 8, generator=gen, dtype=torch.float64) * 0.05
    emb.requires_grad_(True)
    loss_fn = build_loss(LossConfig(kind=kind, tsap_tau=0.05))

    def mean_dist(mask):
        return torch.cdist(emb, emb)[mask].mean().item()

    before = mean_dist(m.positive), mean_dist(m.negative)
    opt = torch.optim.SGD([emb], lr=0.01)
    for _ in range(20):
        opt.zero_grad()
        loss_fn(emb, m)[0].backward()
        opt.step()
    after = mean_dist(m.positive), mean_dist(m.negative)
    assert after[0] < before[0] and after[1] > before[1]


def test_mask_change_changes_the_loss():
    emb, m = random_batch(seed=3)
    loss_fn = build_loss(LossConfig(kind="helios"))
    base = loss_fn(emb, m)[0].item()
    # Relabel every semi-positive as negative: the (p, s) term vanishes, TSAP gains negatives.
    no_semi = BatchMasks(m.positive, torch.zeros_like(m.semi), m.negative | m.semi, m.overlap)
    assert loss_fn(emb, no_semi)[0].item() != pytest.approx(base, abs=1e-6)
    # Changing only overlap values changes only the adaptive margins.
    scaled = BatchMasks(m.positive, m.semi, m.negative, m.overlap * 0.5)
    assert loss_fn(emb, scaled)[0].item() != pytest.approx(base, abs=1e-9)
    assert build_loss(LossConfig(kind="triplet_both"))(emb, scaled)[0].item() == pytest.approx(
        build_loss(LossConfig(kind="triplet_both"))(emb, m)[0].item(), abs=1e-12
    )


def test_code_and_paper_weights():
    emb, m = random_batch(seed=4)
    code = build_loss(LossConfig(kind="helios"))(emb, m)[1]
    paper_loss, paper = build_loss(LossConfig(kind="helios", weights="paper"))(emb, m)
    expected_code = 0.8 * code["tsap"] + 0.1 * code["ps_guided"] + 0.1 * code["sn_guided"]
    assert code["loss"] == pytest.approx(expected_code, rel=1e-6)
    expected = paper["tsap"] + 0.1 * paper["ps_guided"] + 0.1 * paper["sn_guided"]
    assert paper_loss.item() == pytest.approx(expected, rel=1e-6)


def test_losses_are_finite_without_any_positive_or_triplet():
    emb = torch.randn(4, 3, requires_grad=True)
    m = masks_from_overlap(np.eye(4), np.arange(4))  # all negatives
    loss, _ = CombinedLoss()(emb, m)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(emb.grad).all()


def test_unknown_term_kind_fails():
    with pytest.raises(ValueError, match="not guided"):
        CombinedLoss(ps="cosine")


def test_every_configured_kind_builds_and_runs():
    emb, m = random_batch(seed=5)
    emb.requires_grad_(True)
    for kind in LOSSES:
        loss, terms = build_loss(LossConfig(kind=kind))(emb, m)
        loss.backward()
        assert torch.isfinite(loss) and isinstance(terms, dict), kind


def test_tsap_semi_negative_charges_a_semi_positive_ranked_above_the_positive():
    # Query 0: positive 1 at distance 0.3, semi-positive 2 at 0.1 (ranked first), negative 3 far.
    emb = torch.tensor([[0.0, 0.0], [0.3, 0.0], [0.0, 0.1], [5.0, 5.0]])
    ov = torch.tensor([[1.0, 0.8, 0.3, 0.0], [0.8, 1.0, 0.2, 0.0],
                       [0.3, 0.2, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    masks = masks_from_overlap(ov, [0, 1, 2, 3])
    paper = build_loss(LossConfig(kind="tsap"))
    ours = build_loss(LossConfig(kind="tsap", tsap_semi_negative=True))
    _, paper_terms = paper(emb, masks)
    _, our_terms = ours(emb, masks)
    # The paper's TSAP does not see the semi-positive: query 0's AP is 1 (its one positive
    # beats the one negative). With the switch, the semi-positive ahead of it halves that AP.
    assert paper_terms["tsap_ap"] > our_terms["tsap_ap"] + 0.1
    far = emb.clone()
    far[2] = torch.tensor([3.0, 0.0])  # the semi-positive behind the positive: no charge
    assert ours(far, masks)[1]["tsap_ap"] == pytest.approx(paper(far, masks)[1]["tsap_ap"])
    assert not LossConfig().tsap_semi_negative  # the paper's loss stays the default
