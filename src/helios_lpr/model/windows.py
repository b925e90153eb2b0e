"""Window keys, spherical coordinates and RPE indices of the local spherical transformer.

NETWORK.md 3.2-3.5 and 11.2, with the fixes of section 10: windows are anchored at a fixed origin
(cubic at voxel coordinate 0, spherical at (0 deg, 0 deg, 0)), theta wraps at 360 deg, RPE bins are
clamped in both branches. Everything here works on integer voxel coordinates; nothing needs
gradients.

A `WindowPlan` groups the tokens of one level into windows and the windows into power-of-two size
buckets, so the attention can run as a handful of padded batched products. Plans are cached in
`SparseTensor.cache`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

from helios_lpr.model import sptr_arithmetic as sptr
from helios_lpr.model.sparse import gather_rows

RPE_BINS = 24  # bins per window axis (quant in [0, 23])
CUBIC_TABLE_ROWS = 2 * RPE_BINS - 1  # relative index quant_i - quant_j + 23 in [0, 46]
SPHERICAL_TABLE_ROWS = 2 * RPE_BINS  # the radial axis reaches index 47
RADIAL_RPE_STEP = 0.0125  # a, in voxel units (0.05 x 0.25 in sptr)

Bucketing = Literal["pow2", "global"]

# authors_compat=True in CubicWindows / SphericalWindows reproduces what the authors' sptr op gives
# a scan described alone (their evaluation runs batch 1): windows and RPE bins anchored at the
# scan's own minimum per axis (sptr: the batch minimum, NETWORK.md bug 3), theta not wrapped
# (360 deg stays 360, bug 4), coordinates, windows and bins in their float32 arithmetic
# (sptr_arithmetic, NETWORK.md 3.5). Anchored per scan, it stays independent of the other scans
# of a batch.
authors_spherical_coords = sptr.spherical_coords


def spherical_coords(xyz: Tensor) -> Tensor:
    """(N, 3) voxel coordinates (sensor at the origin) -> (N, 3) float64 [theta_deg, beta_deg, r].

    theta = atan2(y, x) + 180 deg wrapped into [0, 360) (the cut is the -x axis); beta = polar angle
    from +z in [0, 180]; r in the units of ``xyz``.
    """
    p = xyz.to(torch.float64)
    x, y, z = p.unbind(1)
    theta = torch.remainder(torch.rad2deg(torch.atan2(y, x)) + 180.0, 360.0)
    theta = torch.where(theta >= 360.0, theta - 360.0, theta)  # remainder of -tiny rounds up to 360
    beta = torch.rad2deg(torch.atan2(torch.hypot(x, y), z))
    r = torch.linalg.vector_norm(p, dim=1)
    return torch.stack([theta, beta, r], dim=1)


def scan_minimum(values: Tensor, batch: Tensor) -> Tensor:
    """(N, k) values, (N,) scan index -> (N, k): each row's scan minimum per axis."""
    scans = int(batch.max()) + 1 if batch.numel() else 0
    index = batch[:, None].expand_as(values)
    low = values.new_zeros(scans, values.shape[1])
    return low.scatter_reduce(0, index, values, "amin", include_self=False)[batch]


def window_indices(
    values: Tensor, size: tuple[float, float, float], dtype: torch.dtype = torch.float64
) -> Tensor:
    """(N, 3) positions -> (N, 3) int64 window index floor(p / w) per axis (origin 0; inf -> 0).

    ``dtype``: the arithmetic (float32 reproduces the authors' sptr grid on spherical positions).
    """
    w = torch.tensor(size, dtype=dtype, device=values.device)
    return torch.floor(values.to(dtype) / w).to(torch.int64)


def rpe_quant(
    values: Tensor, size: tuple[float, ...], dtype: torch.dtype = torch.float64
) -> Tensor:
    """(N, k) positions -> (N, k) int64 bin of each position inside its window, in [0, 23].

    quant = floor((p mod w) / (w / 24)); the clamp catches (p mod w) / (w / 24) rounding to 24
    (NETWORK.md bug 12).
    """
    w = torch.tensor(size, dtype=dtype, device=values.device)
    offset = torch.remainder(values.to(dtype), w)
    return torch.floor(offset / (w / RPE_BINS)).to(torch.int64).clamp_(0, RPE_BINS - 1)


def radial_rpe_index(dr: Tensor, step: float = RADIAL_RPE_STEP) -> Tensor:
    """Delta r = r_i - r_j (query minus key) -> int64 table row in [0, 47], exponential bins.

    For |dr| / a = x in [2^n - 2, 2^(n+1) - 2): bin k = 2n - 2, plus 1 if x >= 3 * 2^(n-1) - 2 (bin
    widths a, a, 2a, 2a, 4a, ...). Row 24 + k for dr >= 0, 23 - k for dr < 0, clamped to the table.
    frexp gives n exactly: x + 2 = mantissa * 2^e with mantissa in [0.5, 1), so n = e - 1 and the
    upper half of the octave is mantissa >= 0.75.
    """
    x = dr.abs().to(torch.float64) / step
    mantissa, exponent = torch.frexp(x + 2.0)
    k = 2 * (exponent.to(torch.int64) - 1) - 2 + (mantissa >= 0.75).to(torch.int64)
    index = torch.where(dr >= 0, RPE_BINS + k, RPE_BINS - 1 - k)
    return index.clamp_(0, SPHERICAL_TABLE_ROWS - 1)


def linear_window_key(batch: Tensor, indices: Tensor) -> Tensor:
    """(N,) batch, (N, k) int64 window indices -> (N,) int64 key, injective per (batch, window)."""
    columns = torch.cat([batch[:, None], indices], dim=1)  # (N, 1 + k)
    if columns.shape[0] == 0:
        return torch.zeros_like(batch)
    lows, highs = (v.tolist() for v in torch.aminmax(columns, dim=0))  # one pass, one sync
    extents = [high - low + 1 for low, high in zip(lows, highs, strict=True)]
    extent_total = 1
    for extent in extents:
        extent_total *= extent
        if extent_total >= 2**62:
            raise ValueError(
                "helios_lpr.model.windows: window indices span too wide a range for an int64 key "
                f"(extent product {extent_total}); are the coordinates in voxel units?"
            )
    # key = sum_c (column_c - low_c) prod_{c' > c} extent_c': Horner's scheme as one product;
    # every term and the sum stay below the extent product (< 2^62)
    strides = [1] * len(extents)
    for c in range(len(extents) - 2, -1, -1):
        strides[c] = strides[c + 1] * extents[c + 1]
    low = torch.tensor(lows, dtype=columns.dtype, device=columns.device)
    weights = torch.tensor(strides, dtype=columns.dtype, device=columns.device)
    return ((columns - low) * weights).sum(dim=1)


@dataclass
class WindowBucket:
    """Windows whose padded capacity is S tokens.

    tokens: (W, S) int64 token rows; padded slots repeat the window's first token (finite values).
    valid: (W, S) bool, False on padded slots (the key-padding mask). rpe: (W, S, S, 3) int64 index
    into ``WindowPlan.rpe_rows`` of the flat table row a * L + r_a(i, j) for query i, key j, axis a
    (None until requested).
    """

    tokens: Tensor
    valid: Tensor
    rpe: Tensor | None = None


@dataclass
class WindowPlan:
    """One window partition of the tokens of one level.

    buckets: size buckets (ascending capacity). tokens: (sum W S,) the buckets' token tables
    flattened and concatenated (one gather brings a level's features into window order); spans:
    (start, stop) of each bucket in it. gather_back: (N,) position of each token's valid slot in it
    (one gather brings the outputs back). window_sizes: (num_windows,) tokens per window. coords:
    the coordinate tensor the plan was built for (identity-checked by the cache).
    """

    buckets: list[WindowBucket]
    tokens: Tensor
    spans: list[tuple[int, int]]
    gather_back: Tensor
    window_sizes: Tensor
    coords: Tensor
    table_rows: int = 0  # L of the RPE tables of this window kind
    rpe_rows: Tensor | None = None  # (U,) flat table rows a * L + r that occur in this plan
    positions: Tensor | None = None  # the positions the windows were cut from (reused by the RPE)
    _rpe_ready: bool = field(default=False, repr=False)

    @property
    def singletons(self) -> bool:
        """Every window holds one token (attention output = v + the zero offset's value rows)."""
        return len(self.buckets) == 1 and self.buckets[0].tokens.shape[1] == 1

    def size_histogram(self) -> dict[int, int]:
        """{window size: number of windows}."""
        sizes, counts = torch.unique(self.window_sizes, return_counts=True)
        return {int(s): int(c) for s, c in zip(sizes.tolist(), counts.tolist(), strict=True)}


def group_windows(key: Tensor, coords: Tensor, bucketing: Bucketing = "pow2") -> WindowPlan:
    """(N,) window keys -> WindowPlan: one stable sort by key, bucket by capacity.

    "pow2": capacity = next power of two >= window size; "global": every window padded to the
    largest one (the reference the benchmark compares against).
    """
    n = key.shape[0]
    device = key.device
    # Gathers are index_select and writes index_copy_ / index_fill_ (every index here is 1-D and
    # the written positions distinct): about 2x faster on CPU than t[i] and t[i] = v (measured).
    take = torch.index_select
    # one stable sort: tokens grouped by window (ascending key), row order kept inside a window
    order = torch.argsort(key, stable=True)
    # window id of each sorted token (ascending key) and the tokens per window
    _, window_of_sorted, counts = torch.unique_consecutive(
        take(key, 0, order), return_inverse=True, return_counts=True
    )
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(n, device=device) - take(start, 0, window_of_sorted)  # place in window
    if bucketing == "pow2":
        capacity = torch.pow(2, torch.ceil(torch.log2(counts.to(torch.float64)))).to(torch.int64)
    elif bucketing == "global":
        capacity = torch.full_like(counts, int(counts.max()))
    else:
        raise ValueError(
            f"helios_lpr.model.windows: unknown bucketing {bucketing!r} (pow2 | global)"
        )

    # Layout: buckets by ascending capacity, windows by id inside a bucket, S slots per window; one
    # flat position per token, computed for all buckets at once.
    caps, bucket_of_window = torch.unique(capacity, sorted=True, return_inverse=True)
    windows_per_bucket = torch.bincount(bucket_of_window, minlength=caps.shape[0])
    by_bucket = torch.argsort(bucket_of_window, stable=True)  # windows in (bucket, id) order
    first_window = torch.cumsum(windows_per_bucket, 0) - windows_per_bucket
    within = torch.arange(counts.shape[0], device=device) - take(
        first_window, 0, take(bucket_of_window, 0, by_bucket)
    )
    rank = torch.empty_like(counts).index_copy_(0, by_bucket, within)  # rank inside the bucket
    slots_per_bucket = windows_per_bucket * caps
    bucket_offset = torch.cumsum(slots_per_bucket, 0) - slots_per_bucket
    # first slot of each window, then the flat slot of each sorted token
    window_offset = take(bucket_offset, 0, bucket_of_window) + rank * capacity
    position = take(window_offset, 0, window_of_sorted) + slot  # (N,)
    # padded slots repeat the window's first token (finite values, masked as keys)
    first_token = take(order, 0, take(start, 0, by_bucket))
    flat_tokens = torch.repeat_interleave(first_token, take(capacity, 0, by_bucket))
    flat_tokens.index_copy_(0, position, order)
    flat_valid = torch.zeros(flat_tokens.shape[0], dtype=torch.bool, device=device)
    flat_valid.index_fill_(0, position, True)
    gather_back = torch.empty(n, dtype=torch.int64, device=device).index_copy_(0, order, position)

    buckets, spans, offset = [], [], 0
    for s, w in zip(caps.tolist(), windows_per_bucket.tolist(), strict=True):
        span = (offset, offset + s * w)
        tokens = flat_tokens[span[0] : span[1]].view(w, s)  # (W, S)
        buckets.append(WindowBucket(tokens, flat_valid[span[0] : span[1]].view(w, s)))
        spans.append(span)
        offset = span[1]
    return WindowPlan(buckets, flat_tokens, spans, gather_back, counts, coords)


def singleton_plan(coords: Tensor) -> WindowPlan:
    """The plan of windows that hold one token each, in row order (no sort: none is needed)."""
    n = coords.shape[0]
    rows = torch.arange(n, device=coords.device)
    bucket = WindowBucket(rows.view(n, 1), torch.ones((n, 1), dtype=torch.bool, device=rows.device))
    return WindowPlan([bucket], rows, [(0, n)], rows, torch.ones_like(rows), coords)


def _pair_tokens(plan: WindowPlan) -> tuple[Tensor, Tensor]:
    """Query and key token of every (window, i, j) slot of the plan's buckets, bucket after
    bucket: (P,) each, P = sum W S^2 (one pass of the RPE arithmetic then serves every bucket)."""
    queries, keys = [], []
    for bucket in plan.buckets:
        w, s = bucket.tokens.shape
        queries.append(bucket.tokens[:, :, None].expand(w, s, s).reshape(-1))
        keys.append(bucket.tokens[:, None, :].expand(w, s, s).reshape(-1))
    return torch.cat(queries), torch.cat(keys)


def _separable_rows(quant: Tensor, queries: Tensor, keys: Tensor) -> Tensor:
    """(N, k) bins, (P,) query and key tokens -> (P, k) rows quant_i - quant_j + 23 in [0, 46]."""
    return quant.index_select(0, queries) - quant.index_select(0, keys) + (RPE_BINS - 1)


def _assign_rpe(plan: WindowPlan, rows: Tensor, table_rows: int) -> None:
    """(P, 3) per-axis rows r_a of the slots of ``_pair_tokens`` -> each bucket's (W, S, S, 3)
    index into the U flat table rows a * L + r_a that occur (few at coarse strides: the cubic
    branch at stride 2 uses 9 of 141, so the attention projects onto U rows, not 3 L)."""
    flat = rows + torch.arange(3, device=rows.device) * table_rows  # (P, 3)
    present = torch.zeros(3 * table_rows, dtype=torch.bool, device=rows.device)
    present.index_fill_(0, flat.reshape(-1), True)  # a presence mask, not a sort: rows come sorted
    used = present.nonzero().squeeze(1)  # (U,)
    rank = torch.cumsum(present, 0) - 1
    compact = gather_rows(rank, flat)  # (P, 3) rank among the used rows
    sizes = [b.tokens.shape[0] * b.tokens.shape[1] ** 2 for b in plan.buckets]
    for bucket, part in zip(plan.buckets, compact.split(sizes), strict=True):
        w, s = bucket.tokens.shape
        bucket.rpe = part.view(w, s, s, 3)
    plan.rpe_rows = used


@dataclass(frozen=True)
class CubicWindows:
    """Cubic windows of edge ``size`` voxel units, anchored at coordinate 0 (authors_compat: at
    each scan's minimum voxel coordinate per axis).

    voxel_stride: the spacing of the coordinates the windows cut (a level's stride: every
    coordinate, and every position relative to a scan minimum, is a multiple of it). A window no
    wider than it holds one voxel, so the plan needs no sort (HeLiOS's 4 m windows from stride 4
    on, NETWORK.md bug 5).
    """

    size: float
    authors_compat: bool = False
    voxel_stride: int = 1

    @property
    def table_rows(self) -> int:
        return CUBIC_TABLE_ROWS

    def cache_key(self, bucketing: Bucketing) -> str:
        compat = "/authors" if self.authors_compat else ""
        return f"attention/cubic/{self.size!r}/{bucketing}{compat}"

    def positions(self, coords: Tensor) -> Tensor:
        """(N, 4) coords -> (N, 3) int64 positions relative to the window origin."""
        xyz = coords[:, 1:]
        return xyz - scan_minimum(xyz, coords[:, 0]) if self.authors_compat else xyz

    @property
    def one_voxel_each(self) -> bool:
        """Whether every window holds one voxel by construction (no wider than the stride)."""
        return self.size <= self.voxel_stride

    def plan(self, coords: Tensor, bucketing: Bucketing) -> WindowPlan:
        if self.one_voxel_each:
            return singleton_plan(coords)
        w = (self.size,) * 3
        key = linear_window_key(coords[:, 0], window_indices(self.positions(coords), w))
        return group_windows(key, coords, bucketing)

    def add_rpe(self, plan: WindowPlan) -> None:
        if plan.singletons:  # q_i - q_i + 23 on every axis, whatever the arithmetic of the bins
            n = plan.buckets[0].tokens.shape[0]
            zero = torch.full((1, 3), RPE_BINS - 1, device=plan.coords.device)
            _assign_rpe(plan, zero.expand(n, 3), CUBIC_TABLE_ROWS)
            return
        positions = self.positions(plan.coords)
        if self.authors_compat:  # float32 bins: offsets 0, 1, 2, 3 of 4 units -> 0, 5, 11, 17
            window = torch.full((3,), self.size, dtype=torch.float32, device=positions.device)
            quant = sptr.rpe_bins(positions.float(), window, sptr.cubic_quantum(window))
        else:
            quant = rpe_quant(positions, (self.size,) * 3)
        _assign_rpe(plan, _separable_rows(quant, *_pair_tokens(plan)), CUBIC_TABLE_ROWS)


@dataclass(frozen=True)
class SphericalWindows:
    """Spherical windows (theta_deg, beta_deg, r units) anchored at (0, 0, 0); r = inf: wedges.

    authors_compat: anchored at each scan's minimum (theta, beta, r), theta not wrapped, float32
    arithmetic (the authors' code at batch 1).
    """

    theta_deg: float
    beta_deg: float
    r: float
    radial_step: float = RADIAL_RPE_STEP
    authors_compat: bool = False

    @property
    def table_rows(self) -> int:
        return SPHERICAL_TABLE_ROWS

    @property
    def dtype(self) -> torch.dtype:
        return torch.float32 if self.authors_compat else torch.float64

    def cache_key(self, bucketing: Bucketing) -> str:
        compat = "/authors" if self.authors_compat else ""
        size = f"{self.theta_deg!r},{self.beta_deg!r},{self.r!r}"
        return f"attention/spherical/{size}/{bucketing}{compat}"

    def positions(self, coords: Tensor) -> Tensor:
        """(N, 4) coords -> (N, 3) [theta, beta, r] relative to the window origin."""
        if not self.authors_compat:
            return spherical_coords(coords[:, 1:])
        sph = sptr.spherical_coords(coords[:, 1:])
        return sph - scan_minimum(sph, coords[:, 0])

    @property
    def size(self) -> tuple[float, float, float]:
        return (self.theta_deg, self.beta_deg, self.r)

    def plan(self, coords: Tensor, bucketing: Bucketing) -> WindowPlan:
        sph = self.positions(coords)
        if self.authors_compat:
            indices = sptr.window_indices(sph, sptr.spherical_window(self.size, sph.device))
        else:
            indices = window_indices(sph, self.size, self.dtype)
        plan = group_windows(linear_window_key(coords[:, 0], indices), coords, bucketing)
        plan.positions = sph
        return plan

    def add_rpe(self, plan: WindowPlan) -> None:
        sph = plan.positions if plan.positions is not None else self.positions(plan.coords)
        # angles: bins inside the window; r: exponential bins of the pair's difference
        if self.authors_compat:
            angles = self.size[:2]
            window = sptr.spherical_window(angles, sph.device)
            quant = sptr.rpe_bins(sph[:, :2], window, sptr.spherical_quantum(angles, sph.device))
            r = sptr.spherical_coords(plan.coords[:, 1:])[:, 2]  # raw r, not shifted
        else:
            quant = rpe_quant(sph[:, :2], self.size[:2], self.dtype)
            r = sph[:, 2]
        queries, keys = _pair_tokens(plan)
        angular = _separable_rows(quant, queries, keys)  # (P, 2)
        dr = r.index_select(0, queries) - r.index_select(0, keys)  # (P,) query minus key
        if self.authors_compat:  # unclamped bins may reach row 47; rows clamped to the table
            angular = angular.clamp(0, SPHERICAL_TABLE_ROWS - 1)
            radial = sptr.radial_rows(dr, self.radial_step)
        else:
            radial = radial_rpe_index(dr, self.radial_step)
        rows = torch.cat([angular, radial.unsqueeze(-1)], dim=-1)  # (P, 3)
        _assign_rpe(plan, rows, SPHERICAL_TABLE_ROWS)


Windows = CubicWindows | SphericalWindows


def cached_plan(
    cache: dict, coords: Tensor, windows: Windows, bucketing: Bucketing = "pow2", rpe: bool = False
) -> WindowPlan:
    """The plan of ``windows`` over ``coords``, built once per level and kept in ``cache``.

    A cached plan is reused only for the very same coordinate tensor (the SparseTensor's coords).
    """
    key = windows.cache_key(bucketing)
    plan = cache.get(key)
    if plan is None or plan.coords is not coords:
        plan = windows.plan(coords, bucketing)
        plan.table_rows = windows.table_rows
        cache[key] = plan
    if rpe and not plan._rpe_ready:
        windows.add_rpe(plan)
        plan._rpe_ready = True
    return plan


def expanded_angles(
    angles_deg: tuple[float, float], level: int, expansion: float
) -> tuple[float, float]:
    """Spherical window angles at ``level``: x expansion^level (r is never expanded)."""
    factor = expansion**level
    return (angles_deg[0] * factor, angles_deg[1] * factor)
