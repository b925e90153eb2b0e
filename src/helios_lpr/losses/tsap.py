"""Truncated Smooth-AP (MinkLoc3Dv2), on Euclidean similarity s(a, b) = -||a - b|| (NETWORK.md 7).

For each query the k most similar positives are ranked against all positives (R_P) and against
positives plus negatives (R_all) with a sigmoid of temperature tau; AP_q is the mean of R_P / R_all
over those positives and the loss is 1 - mean_q AP_q. Semi-positives enter neither sum.
"""

from __future__ import annotations

import torch

from helios_lpr.losses.masks import BatchMasks


def _sigmoid(x: torch.Tensor, tau: float) -> torch.Tensor:
    # Clamped exponent as in MinkLoc3Dv2: no inf for large |x| / tau.
    return 1.0 / (1.0 + torch.exp(torch.clamp(-x / tau, -50.0, 50.0)))


def truncated_smooth_ap(
    embeddings: torch.Tensor,
    positive: torch.Tensor,
    negative: torch.Tensor,
    tau: float = 0.01,
    k: int = 4,
) -> tuple[torch.Tensor, dict[str, float]]:
    """embeddings (B, D); positive, negative (B, B) bool masks (row = query) -> (loss, stats)."""
    b = embeddings.shape[0]
    k = min(k, b)
    sim = -torch.cdist(embeddings, embeddings)  # (B, B) s(q, z)
    # The k most similar positives of each query; the selection carries no gradient.
    sim_pos = sim.detach().masked_fill(~positive, float("-inf"))
    top = torch.topk(sim_pos, k=k, dim=1).indices  # (B, k)
    valid = torch.gather(positive, 1, top)  # (B, k): False where a query has fewer than k positives
    s_qp = torch.gather(sim, 1, top)  # (B, k)
    ranks = _sigmoid(sim.unsqueeze(1) - s_qp.unsqueeze(2), tau)  # (B, k, B): z ranked above p?
    not_self = torch.ones_like(ranks).scatter(
        2, top.unsqueeze(2), 0.0
    )  # drop z = p (sigma(0) = 0.5)
    r_p = 1.0 + (ranks * (positive.unsqueeze(1) * not_self)).sum(dim=2)  # (B, k)
    r_all = r_p + (ranks * negative.unsqueeze(1)).sum(dim=2)  # (B, k)
    n_valid = valid.sum(dim=1)  # (B,)
    has_pos = n_valid > 0
    if not has_pos.any():
        zero = embeddings.sum() * 0.0  # keeps the graph so backward still works
        return zero, {"ap": 0.0, "queries": 0.0}
    ap_q = ((r_p / r_all) * valid).sum(dim=1)[has_pos] / n_valid[has_pos]  # (Q,)
    ap = ap_q.mean()
    return 1.0 - ap, {"ap": float(ap.detach()), "queries": float(has_pos.sum())}


class TruncatedSmoothAP:
    """`loss(embeddings, masks)`: TSAP on (positive, negative) masks."""

    def __init__(self, tau: float = 0.01, positives: int = 4) -> None:
        if tau <= 0 or positives < 1:
            raise ValueError(
                f"TruncatedSmoothAP: tau {tau} must be > 0 and positives {positives} >= 1"
            )
        self.tau = tau
        self.positives = positives

    def __call__(
        self, embeddings: torch.Tensor, masks: BatchMasks
    ) -> tuple[torch.Tensor, dict[str, float]]:
        loss, stats = truncated_smooth_ap(
            embeddings, masks.positive, masks.negative, self.tau, self.positives
        )
        return loss, {"tsap": float(loss.detach()), "tsap_ap": stats["ap"]}
