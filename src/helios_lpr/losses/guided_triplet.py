"""Guided triplet loss with overlap-adaptive margins (paper Eq. 5-6, NETWORK.md 7), total loss.

One triplet per anchor, mined on detached distances: u = the farthest element of the first class,
v = the closest element of the second class; anchors lacking either are skipped. Per triplet
relu(d(a, u) - d(a, v) + alpha) with
  alpha_ps = m1 (OV(a, p) - OV(a, s))        for (u, v) = (positive, semi-positive)
  alpha_sn = m2 (OV(a, s) - OV(a, n) + 1)    for (u, v) = (semi-positive, negative)
and OV(x) = log(beta x + 1), beta = e - 1, so OV maps [0, 1] onto [0, 1]. The reduction averages the
triplets with a non-zero loss (pytorch-metric-learning's AvgNonZeroReducer).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

import torch

from helios_lpr.losses.masks import BatchMasks
from helios_lpr.losses.tsap import truncated_smooth_ap

if TYPE_CHECKING:  # pragma: no cover
    from helios_lpr.config import LossConfig

Pair = Literal["ps", "sn"]


def overlap_score(overlap: torch.Tensor, beta: float = math.e - 1.0) -> torch.Tensor:
    """OV(x) = log(beta x + 1): compresses large overlaps, spreads small ones."""
    return torch.log1p(beta * overlap)


def hardest_triplets(
    embeddings: torch.Tensor, first: torch.Tensor, second: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batch-hard mining: (anchors (T,), u (T,), v (T,), distances (B, B) with grad)."""
    dist = torch.cdist(embeddings, embeddings)  # (B, B)
    d = dist.detach()
    u = d.masked_fill(~first, float("-inf")).argmax(dim=1)  # farthest of the first class
    v = d.masked_fill(~second, float("inf")).argmin(dim=1)  # closest of the second class
    anchors = torch.nonzero(first.any(dim=1) & second.any(dim=1)).squeeze(1)  # (T,)
    return anchors, u[anchors], v[anchors], dist


def avg_nonzero(losses: torch.Tensor) -> torch.Tensor:
    """Mean over the positive entries; 0 (with a graph) when there are none."""
    nonzero = losses > 0
    if not nonzero.any():
        return losses.sum() * 0.0
    return losses[nonzero].sum() / nonzero.sum()


def triplet_term(
    embeddings: torch.Tensor,
    masks: BatchMasks,
    pair: Pair,
    margin: float,
    adaptive: bool = True,
    beta: float = math.e - 1.0,
) -> tuple[torch.Tensor, int]:
    """L_GT(q, p, s) (pair "ps") or L_GT(q, s, n) (pair "sn"); fixed margin when adaptive is False.

    Returns (loss, number of triplets mined).
    """
    first, second = (masks.positive, masks.semi) if pair == "ps" else (masks.semi, masks.negative)
    anchors, u, v, dist = hardest_triplets(embeddings, first, second)
    if anchors.numel() == 0:
        return embeddings.sum() * 0.0, 0
    if adaptive:
        ov_u = overlap_score(masks.overlap[anchors, u], beta)  # (T,)
        # OV(q, n) is 0 by definition; the overlap block holds 0 for negatives anyway.
        ov_v = overlap_score(masks.overlap[anchors, v], beta) if pair == "ps" else 0.0 * ov_u
        alpha = margin * (ov_u - ov_v) if pair == "ps" else margin * (ov_u - ov_v + 1.0)
    else:
        alpha = torch.full((anchors.numel(),), margin, dtype=dist.dtype, device=dist.device)
    losses = torch.relu(dist[anchors, u] - dist[anchors, v] + alpha.to(dist.dtype))  # (T,)
    return avg_nonzero(losses), int(anchors.numel())


class GuidedTripletLoss:
    """`loss(embeddings, masks)`: one guided (or fixed-margin) triplet term."""

    def __init__(
        self, pair: Pair, margin: float, adaptive: bool = True, beta: float = math.e - 1
    ) -> None:
        if pair not in ("ps", "sn"):
            raise ValueError(f"GuidedTripletLoss: pair must be 'ps' or 'sn', got {pair!r}")
        self.pair, self.margin, self.adaptive, self.beta = pair, margin, adaptive, beta

    def __call__(
        self, embeddings: torch.Tensor, masks: BatchMasks
    ) -> tuple[torch.Tensor, dict[str, float]]:
        loss, n = triplet_term(embeddings, masks, self.pair, self.margin, self.adaptive, self.beta)
        return loss, {f"gt_{self.pair}": float(loss.detach()), f"gt_{self.pair}_triplets": float(n)}


WEIGHTS: dict[str, tuple[float, float, float]] = {"code": (0.8, 0.1, 0.1), "paper": (1.0, 0.1, 0.1)}


class CombinedLoss:
    """w0 TSAP(p, n) + w1 term(p, s) + w2 term(s, n): HeLiOS and the Table IV ablations.

    ps, sn: "guided" (adaptive margin), "fixed" (plain triplet, margin m1 / m2), "tsap" (TSAP
    with the first class as positives and the second as negatives) or None (term off).
    """

    def __init__(
        self,
        ps: str | None = "guided",
        sn: str | None = "guided",
        weights: tuple[float, float, float] = WEIGHTS["code"],
        tau: float = 0.01,
        positives: int = 4,
        margin_ps: float = 0.02,
        margin_sn: float = 0.19,
        beta: float = math.e - 1.0,
        semi_negative: bool = False,
    ) -> None:
        for name, kind in (("ps", ps), ("sn", sn)):
            if kind not in (None, "guided", "fixed", "tsap"):
                raise ValueError(
                    f"CombinedLoss: {name} term {kind!r} is not guided, fixed, tsap or None"
                )
        self.ps, self.sn, self.weights = ps, sn, weights
        self.tau, self.positives, self.beta = tau, positives, beta
        self.margins = {"ps": margin_ps, "sn": margin_sn}
        self.semi_negative = semi_negative

    def _term(
        self, embeddings: torch.Tensor, masks: BatchMasks, pair: Pair, kind: str
    ) -> torch.Tensor:
        if kind == "tsap":
            first, second = (
                (masks.positive, masks.semi) if pair == "ps" else (masks.semi, masks.negative)
            )
            return truncated_smooth_ap(embeddings, first, second, self.tau, self.positives)[0]
        return triplet_term(
            embeddings, masks, pair, self.margins[pair], adaptive=kind == "guided", beta=self.beta
        )[0]

    def __call__(
        self, embeddings: torch.Tensor, masks: BatchMasks
    ) -> tuple[torch.Tensor, dict[str, float]]:
        embeddings = embeddings.float()  # losses in fp32 even under autocast
        # semi_negative: a semi-positive ranked above a positive costs AP, as it costs the
        # evaluation's recall (there a top-1 with overlap <= 0.5 is wrong)
        negative = masks.negative | masks.semi if self.semi_negative else masks.negative
        tsap, stats = truncated_smooth_ap(
            embeddings, masks.positive, negative, self.tau, self.positives
        )
        total = self.weights[0] * tsap
        terms = {"tsap": float(tsap.detach()), "tsap_ap": stats["ap"]}
        for pair, kind, weight in (
            ("ps", self.ps, self.weights[1]),
            ("sn", self.sn, self.weights[2]),
        ):
            if kind is not None:
                term = self._term(embeddings, masks, pair, kind)
                total = total + weight * term
                terms[f"{pair}_{kind}"] = float(term.detach())
        terms["loss"] = float(total.detach())
        return total, terms


class _ConfiguredLoss(CombinedLoss):
    """A CombinedLoss whose two extra terms are fixed by the subclass (one LOSSES entry each)."""

    terms: tuple[str | None, str | None] = ("guided", "guided")

    def __init__(self, **kwargs: float | tuple[float, float, float]) -> None:
        super().__init__(ps=self.terms[0], sn=self.terms[1], **kwargs)  # type: ignore[arg-type]

    @classmethod
    def from_config(cls, cfg: LossConfig) -> _ConfiguredLoss:
        return cls(
            weights=WEIGHTS[cfg.weights],
            tau=cfg.tsap_tau,
            positives=cfg.tsap_positives,
            margin_ps=cfg.margin_ps,
            margin_sn=cfg.margin_sn,
            beta=cfg.overlap_beta,
            semi_negative=cfg.tsap_semi_negative,
        )


class HeliosLoss(_ConfiguredLoss):
    """TSAP + guided triplets on (p, s) and (s, n): the HeLiOS loss."""

    terms = ("guided", "guided")


class TSAPLoss(_ConfiguredLoss):
    """TSAP on (p, n) only; semi-positives unused."""

    terms = (None, None)


class TSAPAllLoss(_ConfiguredLoss):
    """TSAP on (p, n), (p, s) and (s, n): Table IV's first row."""

    terms = ("tsap", "tsap")


class TripletSNLoss(_ConfiguredLoss):
    """TSAP + fixed-margin (m2) triplet on (s, n)."""

    terms = (None, "fixed")


class TripletPSLoss(_ConfiguredLoss):
    """TSAP + fixed-margin (m1) triplet on (p, s)."""

    terms = ("fixed", None)


class TripletBothLoss(_ConfiguredLoss):
    """TSAP + fixed-margin triplets on (p, s) and (s, n)."""

    terms = ("fixed", "fixed")
