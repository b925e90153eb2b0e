"""Global aggregation: GeM and SALAD (optimal-transport cluster assignment), NETWORK.md 4 and 11.4.

Both take the flat voxel features of a batch, ``forward(feats (N, C), batch (N,) long, batch_size)
-> (B, D)``. SALAD runs its two MLP heads on the real voxels only and pads only for the Sinkhorn
solver, with masks and each scan's own voxel count in the marginals: padding never changes a
descriptor (the authors' zero padding does, NETWORK.md bug 2). GeM's power, the Sinkhorn solver and
the aggregation are fp32 islands under autocast.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from helios_lpr.model.segment import Segments, pad_by_batch, segment_mean, segments_of


def _fp32_island(device: torch.device):
    return torch.autocast(device_type=device.type, enabled=False)


class GeM(nn.Module):
    """Generalised mean pooling per scan: (mean clamp(x, eps)^p)^(1/p), learnable p (init 3).

    channels only sets ``output_dim`` (the pooling works for any C). The output is not normalised.
    """

    def __init__(self, p_init: float = 3.0, eps: float = 1e-6, channels: int = 256) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.full((1,), float(p_init)))
        self.eps = eps
        self.channels = channels

    @property
    def output_dim(self) -> int:
        return self.channels

    def forward(
        self, feats: Tensor, batch: Tensor, batch_size: int, segments: Segments | None = None
    ) -> Tensor:
        with _fp32_island(feats.device):
            p = self.p.float()
            powered = feats.float().clamp(min=self.eps).pow(p)  # (N, C); the clamp acts as a ReLU
            return segment_mean(powered, batch, batch_size, segments).pow(1.0 / p)  # (B, C)


def log_sinkhorn(
    scores: Tensor, counts: Tensor, clusters: int, iterations: int, clamp_dustbin: bool = True
) -> Tensor:
    """Masked batched log-domain Sinkhorn with a dustbin row, in fp32 (autocast off).

    scores: (B, m + 1, N_max), dustbin row last, finite everywhere (padding: any finite value).
    counts: (B,) real columns n per scan (>= 1), occupying columns [0, n).
    Marginals per scan (NETWORK.md 4), with n the scan's own count:
      log a_k = -log(m + n) for the m clusters,
      log a_dust = log(max(n - m, 1)) - log(m + n): for n <= m the authors' log(n - m) is undefined;
        we clamp the dustbin to one unit of mass (documented choice, tested on tiny scans),
      log b_i = -log(m + n) on real columns, -inf on padding (v also starts at -inf there).
    clamp_dustbin=False keeps the authors' log(n - m): -inf for n = m (the dustbin takes no mass).
    Returns log P (B, m + 1, N_max) scaled by (m + n): each real column sums to exactly 1 over the
    m + 1 rows (v is updated last); padded columns are -inf (zero mass).
    """
    with _fp32_island(scores.device):
        scores = scores.float()
        b, rows, n_max = scores.shape
        if rows != clusters + 1:
            raise ValueError(
                f"log_sinkhorn: expected {clusters + 1} rows (clusters + dustbin), got {rows}"
            )
        n = counts.to(scores.dtype)
        norm = -torch.log(n + clusters)  # (B,)
        real = torch.arange(n_max, device=scores.device)[None, :] < counts[:, None]  # (B, N_max)
        log_b = torch.where(real, norm[:, None], -math.inf)  # (B, N_max)
        spare = torch.clamp(n - clusters, min=1.0) if clamp_dustbin else n - clusters
        dust = torch.log(spare) + norm  # (B,)
        log_a = torch.cat([norm[:, None].expand(b, clusters), dust[:, None]], dim=1)  # (B, m + 1)
        u = torch.zeros_like(log_a)
        v = torch.where(real, 0.0, -math.inf).to(scores.dtype)  # keeps padding out of u's update
        for _ in range(iterations):
            u = log_a - torch.logsumexp(scores + v[:, None, :], dim=2)
            v = log_b - torch.logsumexp(scores + u[:, :, None], dim=1)
        return scores + u[:, :, None] + v[:, None, :] - norm[:, None, None]


class SALAD(nn.Module):
    """SALAD aggregation (serizba/salad as used by HeLiOS) with masking.

    Feature head C -> hidden -> cluster_dim and score head C -> hidden -> clusters (1x1 convs =
    per-voxel Linear layers, dropout after the first layer), learnable dustbin (init 1), log-domain
    Sinkhorn (``sinkhorn_iterations``), V = F P^T per scan, L2 per cluster, l-major flattening.
    token_dim > 0 adds GeM -> Linear(C, hidden) -> ReLU -> Linear(hidden, token_dim), L2-normalised
    and placed first; token_dim = 0 builds neither. The concatenation is L2-normalised.
    authors_compat: a scan with n < m voxels is zero-padded to m columns (zero scores and
    features) and the dustbin gets log(n - m) = -inf at n = m, as the authors' SALAD does at batch 1
    (the default clamps the dustbin mass instead); per scan, so still batch-independent.
    """

    def __init__(
        self,
        in_channels: int = 256,
        clusters: int = 64,
        cluster_dim: int = 128,
        token_dim: int = 256,
        dropout: float = 0.3,
        sinkhorn_iterations: int = 10,
        hidden: int = 512,
        authors_compat: bool = False,
    ) -> None:
        super().__init__()
        self.authors_compat = authors_compat
        if clusters < 1 or cluster_dim < 1 or token_dim < 0 or sinkhorn_iterations < 1:
            raise ValueError(
                f"SALAD: need clusters, cluster_dim, iterations >= 1 and token_dim >= 0; got "
                f"({clusters}, {cluster_dim}, {token_dim}, {sinkhorn_iterations})"
            )
        self.clusters, self.cluster_dim, self.token_dim = clusters, cluster_dim, token_dim
        self.iterations = sinkhorn_iterations
        self.cluster_features = nn.Sequential(
            nn.Linear(in_channels, hidden),
            nn.Dropout(dropout),
            nn.ReLU(),
            nn.Linear(hidden, cluster_dim),
        )
        self.score = nn.Sequential(
            nn.Linear(in_channels, hidden),
            nn.Dropout(dropout),
            nn.ReLU(),
            nn.Linear(hidden, clusters),
        )
        self.dustbin = nn.Parameter(torch.tensor(1.0))
        if token_dim:
            self.gem = GeM(channels=in_channels)
            self.token_features = nn.Sequential(
                nn.Linear(in_channels, hidden), nn.ReLU(), nn.Linear(hidden, token_dim)
            )
        else:
            self.gem = self.token_features = None

    @property
    def output_dim(self) -> int:
        return self.token_dim + self.clusters * self.cluster_dim

    def assignment(
        self, feats: Tensor, batch: Tensor, batch_size: int, segments: Segments | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """-> (P (B, m, N_max) transport plan without the dustbin, F (B, N_max, l) padded with
        zeros, (B, N_max) mask of real columns). ``segments``: ``segments_of(batch, batch_size)``
        computed beforehand (``build_maps``)."""
        segments = segments_of(batch, batch_size) if segments is None else segments
        if segments.empty:
            raise ValueError(f"SALAD: scan(s) {segments.empty} of the batch have no voxels")
        counts = segments.counts
        local = self.cluster_features(feats)  # (N, l), real voxels only
        scores = self.score(feats)  # (N, m)
        with _fp32_island(feats.device):
            # one padding for both heads; zeros keep the padded scores finite
            both = torch.cat([local.float(), scores.float()], dim=1)  # (N, l + m)
            padded, mask = pad_by_batch(both, batch, batch_size, 0.0, segments)  # (B, N_max, l+m)
            if self.authors_compat:  # at least m columns per scan, the extra ones zero
                short = self.clusters - padded.shape[1]
                if short > 0:
                    padded = F.pad(padded, (0, 0, 0, short))
                    mask = F.pad(mask, (0, short))
                counts = counts.clamp(min=self.clusters)
            local_pad, scores_pad = padded.split([self.cluster_dim, self.clusters], dim=2)
            b, n_max = mask.shape
            dust = self.dustbin.float().expand(b, 1, n_max)
            full = torch.cat([scores_pad.transpose(1, 2), dust], dim=1)  # (B, m + 1, N_max)
            log_p = log_sinkhorn(
                full, counts, self.clusters, self.iterations, not self.authors_compat
            )
            plan = log_p[:, :-1].exp()  # (B, m, N_max), exactly 0 on padded columns
        return plan, local_pad, mask

    def forward(
        self, feats: Tensor, batch: Tensor, batch_size: int, segments: Segments | None = None
    ) -> Tensor:
        segments = segments_of(batch, batch_size) if segments is None else segments
        plan, local_pad, _ = self.assignment(feats, batch, batch_size, segments)
        token = None
        if self.token_features is not None:
            token = self.token_features(self.gem(feats, batch, batch_size, segments))  # (B, e)
        with _fp32_island(feats.device):
            # V[j, k] = sum_n F[j, n] P[k, n]: (B, l, m)
            v = torch.einsum("bnl,bmn->blm", local_pad, plan)
            # each cluster's l-vector unit, flattened l-major: index j m + k
            v = F.normalize(v, dim=1).flatten(1)
            if token is not None:
                v = torch.cat([F.normalize(token.float(), dim=1), v], dim=1)  # (B, e + l m)
            return F.normalize(v, dim=1)
