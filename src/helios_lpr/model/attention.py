"""Local spherical window attention (HeLiOS, NETWORK.md 3 and 11.2).

Multi-head attention with head dim 16: the first floor(h/2) heads attend inside cubic windows, the
others inside local spherical windows (theta, beta, r). Contextual relative position encoding with
query, key and value tables. Windows are anchored at a fixed origin, so a scan's output does not
depend on the other scans of its batch (the authors' batch-minimum origin, bug 3, does).

Execution: tokens sorted by window key, windows bucketed by power-of-two capacity, one padded
batched product per bucket with a key-padding mask. Singleton windows (most of them at 8192 points)
take a direct path; in inference (no gradients) a branch whose windows all hold one token (the cubic
branch from stride 4 on) does not project its q and k at all. With the value tables the
probabilities are needed explicitly (value RPE is a scatter of p_ij into bins); without them
`scaled_dot_product_attention` runs with the score bias as a float mask.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from helios_lpr.model.sparse import SparseTensor, gather_rows
from helios_lpr.model.windows import (
    Bucketing,
    CubicWindows,
    SphericalWindows,
    WindowBucket,
    WindowPlan,
    cached_plan,
    expanded_angles,
)

AttentionMode = Literal["local_expand", "local", "full_radius"]
# Up to this window capacity the RPE gathers each pair's table rows ((W, S, S, h, d) tensors); above
# it, q and k are projected onto the plan's U used table rows and the value encoding bins p.
DIRECT_RPE_MAX_WINDOW = 2
MODES = ("local_expand", "local", "full_radius")


class RelativePositionTables(nn.Module):
    """Contextual RPE tables Tq, Tk (and Tv), each (L, 3, heads, head_dim), trunc-normal 0.02."""

    def __init__(self, rows: int, heads: int, head_dim: int, value: bool) -> None:
        super().__init__()
        self.rows = rows
        self.query = nn.Parameter(torch.empty(rows, 3, heads, head_dim))
        self.key = nn.Parameter(torch.empty(rows, 3, heads, head_dim))
        self.value = nn.Parameter(torch.empty(rows, 3, heads, head_dim)) if value else None
        for table in self.parameters():
            nn.init.trunc_normal_(table, std=0.02)

    @staticmethod
    def flat(table: Tensor) -> Tensor:
        """(L, 3, h, d) -> (3 L, h, d), row a * L + l, matching the plan's flat RPE rows."""
        return table.transpose(0, 1).reshape(-1, table.shape[2], table.shape[3])


class LocalSphericalAttention(nn.Module):
    """Half cubic, half local spherical window attention over the voxels of one level.

    channels: C, a multiple of head_dim (16): h = C / 16 heads, floor(h / 2) cubic, rest spherical.
    level: strided convs before this module (0 at stride 2, 1 at stride 4, ...): sets the expansion.
    Windows are given in metres on a grid of ``voxel_m`` voxels (1 m for HeLiOS).
    mode: "local_expand" (paper: angles x expansion^level, r fixed), "local" (no expansion),
        "full_radius" (SphereFormer-like wedges: the r window covers the whole range; angles not
        expanded, as the paper's "S.T. w/ r_f" row). "none" is the caller's (no module).
    relative_position: contextual RPE with query, key and value tables; value_position=False drops
        the value table, which lets `scaled_dot_product_attention` run.
    cubic_scale_with_stride: cubic window x stride / 2, keeping the voxel count it has at stride 2
        (ablation of NETWORK.md bug 5; off reproduces the paper).
    bucketing: "pow2" (default) or "global" (every window padded to the largest; for comparisons).
    authors_compat: the authors' window arithmetic as their code gives it for a scan alone (origin
        at the scan's minimum, theta not wrapped, float32 spherical coordinates; windows.py), for
        weights converted from their checkpoints (helios_lpr.model.convert).
    forward(x) -> (N, C) new features, fp32 (the caller decides whether they replace or add).
    """

    def __init__(
        self,
        channels: int,
        level: int,
        head_dim: int = 16,
        spherical_window_deg: tuple[float, float] = (1.8, 1.8),
        spherical_window_r_m: float = 10.0,
        cubic_window_m: float = 4.0,
        expansion: float = 1.5,
        mode: AttentionMode = "local_expand",
        relative_position: bool = True,
        value_position: bool = True,
        cubic_scale_with_stride: bool = False,
        voxel_m: float = 1.0,
        bucketing: Bucketing = "pow2",
        authors_compat: bool = False,
    ) -> None:
        super().__init__()
        if channels <= 0 or channels % head_dim:
            raise ValueError(
                f"LocalSphericalAttention: channels ({channels}) must be a positive multiple of "
                f"head_dim ({head_dim})"
            )
        if mode not in MODES:
            raise ValueError(
                f"LocalSphericalAttention: mode {mode!r} not in {MODES} ('none' = no module)"
            )
        if level < 0:
            raise ValueError(f"LocalSphericalAttention: level must be >= 0, got {level}")
        if bucketing not in ("pow2", "global"):
            raise ValueError(
                f"LocalSphericalAttention: bucketing {bucketing!r} not in (pow2, global)"
            )
        self.channels, self.level, self.head_dim = channels, level, head_dim
        heads = channels // head_dim
        self.cubic_heads = heads // 2  # odd counts give the extra head to the spherical branch
        self.spherical_heads = heads - self.cubic_heads
        self.scale = head_dim**-0.5
        self.mode = mode
        self.bucketing: Bucketing = bucketing
        self.cubic_window_units = cubic_window_m / voxel_m
        self.cubic_scale_with_stride = cubic_scale_with_stride
        self.authors_compat = authors_compat
        angles = tuple(spherical_window_deg)
        if mode == "local_expand":
            angles = expanded_angles(angles, level, expansion)
        r_units = math.inf if mode == "full_radius" else spherical_window_r_m / voxel_m
        self.spherical_windows = SphericalWindows(
            float(angles[0]), float(angles[1]), float(r_units), authors_compat=authors_compat
        )

        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)
        self.relative_position = relative_position
        self.cubic_rpe = self.spherical_rpe = None
        if relative_position:
            if self.cubic_heads:
                self.cubic_rpe = RelativePositionTables(
                    CubicWindows(1.0).table_rows, self.cubic_heads, head_dim, value_position
                )
            self.spherical_rpe = RelativePositionTables(
                self.spherical_windows.table_rows, self.spherical_heads, head_dim, value_position
            )

    def cubic_windows(self, stride: int) -> CubicWindows:
        size = self.cubic_window_units * (stride / 2 if self.cubic_scale_with_stride else 1.0)
        return CubicWindows(float(size), authors_compat=self.authors_compat, voxel_stride=stride)

    def extra_repr(self) -> str:
        w = self.spherical_windows
        scaled = " x stride/2" if self.cubic_scale_with_stride else ""
        return (
            f"channels={self.channels}, level={self.level}, "
            f"heads={self.cubic_heads}+{self.spherical_heads}, mode={self.mode}, "
            f"spherical=({w.theta_deg:.4g} deg, {w.beta_deg:.4g} deg, {w.r:.4g}), "
            f"cubic={self.cubic_window_units:g}{scaled}"
            + (", authors_compat=True" if self.authors_compat else "")
        )

    def plans(self, x: SparseTensor) -> tuple[WindowPlan | None, WindowPlan]:
        """(cubic, spherical) window plans of x's voxels, cached in x.cache."""
        rpe, bucketing = self.relative_position, self.bucketing
        cubic = None
        if self.cubic_heads:
            cubic = cached_plan(x.cache, x.coords, self.cubic_windows(x.stride), bucketing, rpe)
        spherical = cached_plan(x.cache, x.coords, self.spherical_windows, bucketing, rpe)
        return cubic, spherical

    def forward(self, x: SparseTensor) -> Tensor:
        n, c_in = x.feats.shape
        c = self.channels
        if c_in != self.qkv.in_features:  # C, or the lateral conv's input once fused into qkv
            raise ValueError(
                f"LocalSphericalAttention: expected {self.qkv.in_features} channels, got {c_in}"
            )
        if x.coords.shape != (n, 4):
            raise ValueError(f"LocalSphericalAttention: coords {tuple(x.coords.shape)} != ({n}, 4)")
        if n == 0:
            return self.qkv(x.feats).new_zeros((0, c), dtype=torch.float32)
        cubic_plan, spherical_plan = self.plans(x)
        h = self.cubic_heads
        one_token = spherical_plan.singletons or (cubic_plan is not None and cubic_plan.singletons)
        if one_token and not torch.is_grad_enabled():
            return self._singleton_shortcut(x.feats, cubic_plan, spherical_plan)
        qkv = self.qkv(x.feats)  # (N, 3C) under the ambient autocast
        # fp32 island: scores, softmax, RPE gathers and the output projection.
        with torch.autocast(device_type=x.feats.device.type, enabled=False):
            qkv = qkv.float().reshape(n, 3, -1, self.head_dim)  # (N, 3, heads, d)
            outputs = []
            if cubic_plan is not None:
                outputs.append(
                    window_attention(qkv, slice(0, h), self.scale, cubic_plan, self.cubic_rpe)
                )
            spherical = slice(h, h + self.spherical_heads)
            outputs.append(
                window_attention(qkv, spherical, self.scale, spherical_plan, self.spherical_rpe)
            )
            out = torch.cat(outputs, dim=1).reshape(n, c)  # (N, C): [cubic heads | spherical heads]
            return F.linear(out, self.proj.weight.float(), self.proj.bias.float())

    def project_v(self, feats: Tensor) -> Tensor:
        """(N, C) -> (N, C): the v part of ``qkv`` alone (its last C output rows)."""
        c = self.channels
        return F.linear(feats, self.qkv.weight[2 * c :], self.qkv.bias[2 * c :])

    def project_qk(self, feats: Tensor, heads: slice) -> Tensor:
        """(N, C) -> (N, 2 h d): q then k of ``heads`` alone (their rows of ``qkv``)."""
        c, d = self.channels, self.head_dim
        columns = slice(heads.start * d, heads.stop * d)
        weight, bias = self.qkv.weight, self.qkv.bias
        rows = weight.view(3, c, -1)[:2, columns].reshape(-1, weight.shape[1])
        return F.linear(feats, rows, bias.view(3, c)[:2, columns].reshape(-1))

    def _singleton_shortcut(
        self, feats: Tensor, cubic_plan: WindowPlan | None, spherical_plan: WindowPlan
    ) -> Tensor:
        """Inference when a branch's windows all hold one token (the cubic branch from stride 4
        on): its output is v + the zero offset's value rows, so its q and k are not projected.
        Equal to the general path (softmax over one score is 1)."""
        n, c, d = feats.shape[0], self.channels, self.head_dim
        v = self.project_v(feats)  # (N, C) under the ambient autocast
        h = self.cubic_heads
        branches = [(slice(h, h + self.spherical_heads), spherical_plan, self.spherical_rpe)]
        if cubic_plan is not None:
            branches.insert(0, (slice(0, h), cubic_plan, self.cubic_rpe))
        qk = {  # q and k of the branches with windows of several tokens: (N, 2 h d)
            heads.start: self.project_qk(feats, heads)
            for heads, plan, _ in branches
            if not plan.singletons
        }
        with torch.autocast(device_type=feats.device.type, enabled=False):
            v = v.float()
            outputs = []
            for heads, plan, tables in branches:
                columns = slice(heads.start * d, heads.stop * d)
                if plan.singletons:
                    out = v[:, columns].reshape(n, -1, d)  # (N, h, d)
                    if tables is not None and tables.value is not None:
                        out = out + tables.flat(tables.value).index_select(0, plan.rpe_rows).sum(0)
                    outputs.append(out)
                    continue
                qkv = torch.cat([qk[heads.start].float(), v[:, columns]], dim=1)
                qkv = qkv.view(n, 3, -1, d)  # (N, 3, h, d): this branch's q, k, v
                outputs.append(window_attention(qkv, slice(None), self.scale, plan, tables))
            out = torch.cat(outputs, dim=1).reshape(n, c)  # (N, C): [cubic heads | spherical heads]
            return F.linear(out, self.proj.weight.float(), self.proj.bias.float())


def window_attention(
    qkv: Tensor,
    heads: slice,
    scale: float,
    plan: WindowPlan,
    tables: RelativePositionTables | None,
) -> Tensor:
    """(N, 3, H, d) fp32 q, k, v of all heads -> (N, h, d) outputs of ``heads`` in their windows."""
    flat = None
    if tables is not None:  # only the rows this plan uses: (U, h, d) each
        used = plan.rpe_rows
        flat = (
            tables.flat(tables.query).index_select(0, used),
            tables.flat(tables.key).index_select(0, used),
            None if tables.value is None else tables.flat(tables.value).index_select(0, used),
        )
    n, _, _, d = qkv.shape
    # one row gather into window order; index_select on a 2-D view is the fast kernel
    gathered = qkv.reshape(n, -1).index_select(0, plan.tokens).reshape(-1, 3, qkv.shape[2], d)
    gathered = gathered[:, :, heads]  # (sum W S, 3, h, d)
    h = gathered.shape[2]
    parts = []
    for bucket, (start, stop) in zip(plan.buckets, plan.spans, strict=True):
        w, s = bucket.tokens.shape
        block = gathered[start:stop].reshape(w, s, 3, h, d)  # (W, S, 3, h, d)
        block = block.permute(2, 0, 3, 1, 4)  # (3, W, h, S, d)
        q, k, v = block[0] * scale, block[1], block[2]
        if s == 1:
            out = _singleton_windows(q, k, v, bucket, flat)  # (W, h, 1, d)
        else:
            out = _bucket_attention(q, k, v, bucket, flat)  # (W, h, S, d)
        parts.append(out.transpose(1, 2).reshape(w * s, h, d))  # (W S, h, d), window then slot
    return torch.cat(parts).reshape(-1, h * d).index_select(0, plan.gather_back).reshape(-1, h, d)


def _singleton_windows(
    q: Tensor, k: Tensor, v: Tensor, bucket: WindowBucket, flat: tuple[Tensor, ...] | None
) -> Tensor:
    """Windows of one token, (W, h, 1, d) each: softmax over one score is 1, so
    o_i = v_i + sum_a Tv[r_a(i, i), a].

    r(i, i) is the zero offset, the same rows for every window. With gradients on, query, key and
    their table rows still get gradients, exact zeros as through the general path's softmax over one
    score (whose derivative is p (1 - p) = 0), rather than none (Adam's weight decay still sees
    them): from a zero-weighted sum, which costs two reductions instead of forming the scores.
    """
    rows = bucket.rpe[0, 0, 0] if flat is not None else None  # (3,) rows of the zero offset
    out = v
    if flat is not None and flat[2] is not None:
        out = v + flat[2][rows].sum(0)[:, None, :]  # (W, h, 1, d) + (h, 1, d)
    if not (torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or flat is not None)):
        return out
    unused = q.sum() + k.sum()
    if flat is not None:
        unused = unused + flat[0][rows].sum() + flat[1][rows].sum()
    return out + 0.0 * unused  # (W, h, 1, d), the same values as out


def _bucket_attention(
    q: Tensor, k: Tensor, v: Tensor, bucket: WindowBucket, flat: tuple[Tensor, ...] | None
) -> Tensor:
    """Padded attention over a bucket of windows: (W, h, S, d) q, k, v -> (W, h, S, d)."""
    key_mask = bucket.valid[:, None, None, :]  # (W, 1, 1, S); every window has a real key
    if flat is None:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask, scale=1.0)
    if q.shape[2] <= DIRECT_RPE_MAX_WINDOW:
        return _small_windows_rpe(q, k, v, key_mask, bucket.rpe, flat)
    return _large_windows_rpe(q, k, v, key_mask, bucket.rpe, flat)


def _softmax(scores: Tensor) -> Tensor:
    """Softmax over the last (key) axis; for tiny windows three whole-tensor ops beat the fused
    kernel's per-row overhead on CPU (measured 2-3x at S <= 4). Padded keys hold -inf."""
    if scores.shape[-1] > 4:
        return torch.softmax(scores, dim=-1)
    e = (scores - scores.amax(dim=-1, keepdim=True)).exp()
    return e / e.sum(dim=-1, keepdim=True)


def _small_windows_rpe(
    qb: Tensor, kb: Tensor, vb: Tensor, key_mask: Tensor, rpe: Tensor, flat: tuple[Tensor, ...]
) -> Tensor:
    """RPE by gathering each pair's table rows: (W, S, S, h, d) per table, cheap for small S."""

    def pair_rows(table: Tensor) -> Tensor:
        rows = gather_rows(table, rpe)  # (W, S, S, 3, h, d)
        return rows.sum(3).permute(0, 3, 1, 2, 4)  # -> (W, h, i, j, d)

    bias = (qb.unsqueeze(3) * pair_rows(flat[0])).sum(-1)  # q_i . Tq[r(i, j)]: (W, h, i, j)
    bias = bias + (kb.unsqueeze(2) * pair_rows(flat[1])).sum(-1)  # k_j . Tk[r(i, j)]
    if flat[2] is None:
        mask = bias.masked_fill(~key_mask, -math.inf)
        out = F.scaled_dot_product_attention(qb, kb, vb, attn_mask=mask, scale=1.0)
        return out
    scores = (qb @ kb.transpose(-1, -2) + bias).masked_fill(~key_mask, -math.inf)  # (W, h, S, S)
    p = _softmax(scores)
    out = p @ vb + (p.unsqueeze(-1) * pair_rows(flat[2])).sum(3)  # sum_j p_ij (v_j + Tv[r(i, j)])
    return out  # (W, h, S, d)


def _large_windows_rpe(
    qb: Tensor, kb: Tensor, vb: Tensor, key_mask: Tensor, rpe: Tensor, flat: tuple[Tensor, ...]
) -> Tensor:
    """RPE by projecting q and k onto the U used table rows once, then gathering the biases."""
    w, h, s, _ = qb.shape
    rows = rpe.reshape(w, 1, s, s * 3).expand(w, h, s, s * 3)  # (W, h, i, j*3)
    rows_t = rpe.transpose(1, 2).reshape(w, 1, s, s * 3).expand(w, h, s, s * 3)  # (W, h, j, i*3)
    q_table = torch.einsum("whsd,lhd->whsl", qb, flat[0])  # (W, h, S, U)
    k_table = torch.einsum("whsd,lhd->whsl", kb, flat[1])
    bias = q_table.gather(-1, rows).reshape(w, h, s, s, 3).sum(-1)  # (W, h, i, j)
    bias_k = k_table.gather(-1, rows_t).reshape(w, h, s, s, 3).sum(-1)  # (W, h, j, i)
    bias = bias + bias_k.transpose(-1, -2)
    if flat[2] is None:
        mask = bias.masked_fill(~key_mask, -math.inf)
        out = F.scaled_dot_product_attention(qb, kb, vb, attn_mask=mask, scale=1.0)
        return out

    scores = (qb @ kb.transpose(-1, -2) + bias).masked_fill(~key_mask, -math.inf)  # (W, h, S, S)
    p = _softmax(scores)
    out = p @ vb  # (W, h, S, d)
    # value RPE: sum_j p_ij Tv[r(i, j)] = sum_l (sum_{j: r(i, j) = l} p_ij) Tv[l]: bin p, then one
    # product; no (W, h, S, S, d) tensor.
    binned = torch.zeros(w, h, s, flat[2].shape[0], dtype=p.dtype, device=p.device)
    src = p.unsqueeze(-1).expand(w, h, s, s, 3).reshape(w, h, s, s * 3)
    binned = binned.scatter_add(-1, rows, src)  # (W, h, S, U)
    out = out + torch.einsum("whsl,lhd->whsd", binned, flat[2])
    return out  # (W, h, S, d)
