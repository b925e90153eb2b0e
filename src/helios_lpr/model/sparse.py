"""Sparse voxel tensors and sparse convolutions in pure PyTorch (NETWORK.md 11.1).

Coordinates are linearised into int64 keys with fixed bit fields (batch | x | y | z), so a neighbour
query is one addition and one ``searchsorted`` over the sorted keys. Every convolution is described
by a neighbour table ``nbr`` of shape (N_out, K): ``nbr[i, k]`` is the input row feeding output row
i through kernel offset k, or N_in (a zero row) when that neighbour is empty. Tables are cached per
(kind, kernel, stride) in ``SparseTensor.cache``, which all tensors sharing the same coordinates
share.

Algorithms that evaluate a table (``SparseConv.algorithm``):
- ``"gemm"``: gather the dense (N_out, K * C_in) neighbour matrix (zeros for empty neighbours) and
  do one GEMM; fastest when that matrix is small (the stem on 1 channel, coarse levels);
- ``"grouped"``: only the existing pairs, sorted by offset: one gather, one mm per offset on
  contiguous slices, one ``index_add_``; fastest on the fine levels where 60-80 % of the neighbours
  are empty. A submanifold table's centre offset (every voxel feeds itself) is one dense product
  that starts the sum, without gather or scatter;
- ``"auto"`` (default): "gemm" or "grouped" by size;
- ``"naive"``: the reference, one gather + mm + ``index_add`` per kernel offset in plain autograd.
  "gemm" and "grouped" are custom autograd functions that recompute the gather in backward instead
  of storing it. ``benchmarks/inference.py`` measures them against "naive" in the same run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

# Key layout: 15 bits batch | 16 bits x | 16 bits y | 16 bits z (each axis offset by 2^15).
_AXIS_BITS = 16
_AXIS_OFFSET = 1 << (_AXIS_BITS - 1)
_MAX_BATCH = 1 << 15
# Coordinates must stay this far inside the key field so neighbour offsets (|delta| <= 2 x 16 x 2)
# never carry into the next field.
_COORD_LIMIT = _AXIS_OFFSET - 1024

ALGORITHMS = ("auto", "gemm", "grouped", "naive")
# "auto" uses one dense GEMM for few input channels (the k5 stem on the constant feature) or dense
# tables (most neighbours present) and the grouped pairs elsewhere; measured with
# benchmarks/inference.py.
_AUTO_GEMM_MAX_CHANNELS = 4
_AUTO_GEMM_MIN_DENSITY = 0.6
# Not by size: a rule on N_out would pick another algorithm for a scan in another batch, and the
# two sum in another order (measured: 5e-5 in a descriptor of an untrained HeLiOS-S).


@dataclass
class SparseTensor:
    """Voxels of a batch of scans at one tensor stride.

    coords: (N, 4) int64 rows [batch, x, y, z]; x, y, z are integer voxel coordinates on the base
    grid
        (1 unit = 1 base voxel = 1 m for HeLiOS), multiples of ``stride``; the sensor sits at the
        origin.
    feats: (N, C) features aligned with ``coords`` rows.
    stride: tensor stride in base voxels.
    batch_size: number of scans B (some may have no voxel at a coarse stride).
    cache: per-level memo (kernel maps, window keys) shared by the modules working at this stride.
    """

    coords: torch.Tensor
    feats: torch.Tensor
    stride: int
    batch_size: int
    cache: dict[str, Any] = field(default_factory=dict)

    def replace_feats(self, feats: torch.Tensor) -> SparseTensor:
        """Same voxels (and cache) with new features."""
        return SparseTensor(self.coords, feats, self.stride, self.batch_size, self.cache)

    @property
    def batch_index(self) -> torch.Tensor:
        return self.coords[:, 0]


# ------------------------------------------------------------------------------------------------
# Keys and kernel maps


def coords_to_keys(coords: torch.Tensor) -> torch.Tensor:
    """(N, 4) int64 [batch, x, y, z] -> (N,) int64 keys that sort by batch, then x, y, z."""
    if coords.numel():
        low, high = (v.tolist() for v in torch.aminmax(coords, dim=0))  # one pass, one sync
        reach = max(max(-v for v in low[1:]), max(high[1:]))  # max |x|, |y|, |z|
        if reach >= _COORD_LIMIT or low[0] < 0 or high[0] >= _MAX_BATCH:
            raise ValueError(
                f"sparse coordinates out of range: |x|, |y|, |z| must be < {_COORD_LIMIT} voxels "
                f"and the batch index in [0, {_MAX_BATCH}); got max |xyz| {reach}, batch "
                f"[{low[0]}, {high[0]}] (are the points in /100 units?)"
            )
    shifted = coords[:, 1:] + _AXIS_OFFSET  # (N, 3), non-negative
    return (
        (coords[:, 0] << (3 * _AXIS_BITS))
        | (shifted[:, 0] << (2 * _AXIS_BITS))
        | (shifted[:, 1] << _AXIS_BITS)
        | shifted[:, 2]
    )


def keys_to_coords(keys: torch.Tensor) -> torch.Tensor:
    """Inverse of ``coords_to_keys``: (N,) int64 -> (N, 4) int64."""
    mask = (1 << _AXIS_BITS) - 1
    batch = keys >> (3 * _AXIS_BITS)
    x = ((keys >> (2 * _AXIS_BITS)) & mask) - _AXIS_OFFSET
    y = ((keys >> _AXIS_BITS) & mask) - _AXIS_OFFSET
    z = (keys & mask) - _AXIS_OFFSET
    return torch.stack([batch, x, y, z], dim=1)


# torch's CPU sort costs about 6x more per element above 4096 elements (torch 2.13 on this
# project's 2-core EPYC: torch.unique of 8192 int64 keys 0.5 ms against 0.05 ms through NumPy's
# sort; docs/BENCHMARKS.md), and every scan quantises 8192 points.
_NUMPY_SORT_MIN_KEYS = 4096


def sorted_unique(keys: torch.Tensor) -> torch.Tensor:
    """``torch.unique(keys, sorted=True)`` of (N,) int64 keys, the same values: through NumPy's
    sort for CPU tensors above ``_NUMPY_SORT_MIN_KEYS`` keys. (With ``return_inverse`` the NumPy
    route measured slower from 16k keys on, so ``down_map`` keeps torch.unique.)"""
    if keys.device.type != "cpu" or keys.numel() <= _NUMPY_SORT_MIN_KEYS:
        return torch.unique(keys, sorted=True)
    return torch.unique_consecutive(torch.from_numpy(np.sort(keys.numpy())))


def gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """table[index] for an integer index of any shape -> (*index.shape, *table.shape[1:]).

    One index_select on a flat (rows, row width) view, 1-D for rows of one element: on CPU about
    2x faster than table[index] (aten::index), 3-5x for one-element rows (measured,
    docs/BENCHMARKS.md). It also exports as ONNX Gather, where table[index] exports as GatherND,
    which onnxruntime runs several times slower on CPU (the dense core, deploy/core.py).
    """
    width = math.prod(table.shape[1:])
    flat = table.reshape(-1) if width == 1 else table.reshape(table.shape[0], width)
    return flat.index_select(0, index.reshape(-1)).reshape(*index.shape, *table.shape[1:])


def _offset_keys(offsets: torch.Tensor) -> torch.Tensor:
    """(K, 3) int64 xyz offsets -> (K,) key increments (valid while no field over/underflows)."""
    return (offsets[:, 0] << (2 * _AXIS_BITS)) + (offsets[:, 1] << _AXIS_BITS) + offsets[:, 2]


def _sorted_keys(x: SparseTensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sorted keys of x's voxels and the permutation into row order (cached)."""
    if "keys" not in x.cache:
        keys = coords_to_keys(x.coords)
        order = torch.argsort(keys, stable=True)
        x.cache["keys"] = (keys[order], order)
    return x.cache["keys"]


def _lookup(x: SparseTensor, query_keys: torch.Tensor) -> torch.Tensor:
    """Row of x holding each query key, or N (the zero-row sentinel) when absent; any shape."""
    sorted_keys, order = _sorted_keys(x)
    n = sorted_keys.numel()
    if n == 0:
        return torch.full_like(query_keys, 0)
    pos = torch.searchsorted(sorted_keys, query_keys).clamp_(max=n - 1)
    found = sorted_keys[pos] == query_keys
    return torch.where(found, order[pos], torch.full_like(pos, n))


def cube_offsets(kernel_size: int) -> torch.Tensor:
    """(k^3, 3) int64 offsets in {-(k-1)/2 .. (k-1)/2}^3, x-major: ((dx+r) k + (dy+r)) k + dz+r."""
    if kernel_size % 2 != 1:
        raise ValueError(f"submanifold kernels must be odd, got {kernel_size}")
    r = kernel_size // 2
    axis = torch.arange(-r, r + 1, dtype=torch.int64)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1)  # (k, k, k, 3)
    return grid.reshape(-1, 3)


# Dense lookup grids replace the sorted-key search: one gather per query instead of a binary
# search. Every scan gets a slab the size of the largest scan's padded bounding box; scans are
# processed in groups whose slabs together hold at most this many cells (int32, 32 MB).
_DENSE_GRID_MAX_CELLS = 1 << 23


def _scan_boxes(x: SparseTensor, reach: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-scan low corners (B, 3), padded by ``reach``, and the common slab size (3,) in cells."""
    xyz, batch = x.coords[:, 1:], x.coords[:, 0]
    if x.batch_size == 1 and xyz.shape[0]:  # one scan (inference): one reduction
        low, high = torch.aminmax(xyz, dim=0)  # (3,) each
        return (low - reach)[None], (high - low + 2 * reach) // x.stride + 1
    index = batch[:, None].expand(-1, 3)
    big = torch.iinfo(torch.int64).max
    low = torch.full((x.batch_size, 3), big, dtype=torch.int64, device=xyz.device)
    high = torch.full((x.batch_size, 3), -big, dtype=torch.int64, device=xyz.device)
    low = low.scatter_reduce(0, index, xyz, "amin")
    high = high.scatter_reduce(0, index, xyz, "amax")
    present = torch.bincount(batch, minlength=x.batch_size) > 0  # (B,)
    extent = torch.where(present[:, None], high - low, torch.zeros_like(low))  # (B, 3)
    dims = (extent.max(dim=0).values + 2 * reach) // x.stride + 1  # (3,) cells per axis
    return low - reach, dims


def _dense_grid_neighbours(x: SparseTensor, offsets: torch.Tensor) -> torch.Tensor | None:
    """(N, K) rows at coord + offset through per-scan dense slabs, or None if one scan's slab
    alone exceeds ``_DENSE_GRID_MAX_CELLS``."""
    reach = int(offsets.abs().max())
    low, dims = _scan_boxes(x, reach)
    slab = int(dims.prod())
    if slab > _DENSE_GRID_MAX_CELLS:
        return None
    n, device = x.coords.shape[0], x.coords.device
    batch = x.coords[:, 0]
    cell = (x.coords[:, 1:] - low.index_select(0, batch)) // x.stride  # (N, 3) in its slab
    local = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]  # (N,)
    step = offsets // x.stride  # (K, 3)
    delta = (step[:, 0] * dims[1] + step[:, 1]) * dims[2] + step[:, 2]  # (K,) linear offsets
    per_group = max(1, _DENSE_GRID_MAX_CELLS // slab)  # scans per grid
    if per_group >= x.batch_size:  # one grid for the batch: int32 cells (< 2^23), no row groups
        linear = (batch * slab + local).to(torch.int32)  # (N,)
        grid = torch.full((x.batch_size * slab,), n, dtype=torch.int32, device=device)
        grid[linear] = torch.arange(n, dtype=torch.int32, device=device)
        query = (linear[:, None] + delta.to(torch.int32)[None, :]).view(-1)
        return grid.index_select(0, query).view(n, -1).to(torch.int64)
    table = torch.empty((n, offsets.shape[0]), dtype=torch.int64, device=device)
    for first in range(0, x.batch_size, per_group):
        rows = ((batch >= first) & (batch < first + per_group)).nonzero().squeeze(1)
        if rows.numel() == 0:
            continue
        linear = (batch[rows] - first) * slab + local[rows]  # (n_g,)
        scans = min(per_group, x.batch_size - first)
        grid = torch.full((scans * slab,), n, dtype=torch.int32, device=device)
        grid[linear] = rows.to(torch.int32)
        query = (linear[:, None] + delta[None, :]).view(-1)  # the padding keeps it in-slab
        table[rows] = grid.index_select(0, query).view(rows.numel(), -1).to(torch.int64)
    return table


def submanifold_map(x: SparseTensor, kernel_size: int) -> torch.Tensor:
    """(N, k^3) neighbour table of a stride-1 conv: input row at coord_i + delta x stride."""
    name = f"subm{kernel_size}"
    if name not in x.cache:
        offsets = cube_offsets(kernel_size).to(x.coords.device) * x.stride  # (K, 3)
        table = _dense_grid_neighbours(x, offsets) if x.coords.shape[0] else None
        if table is None:  # sorted keys + searchsorted
            keys = coords_to_keys(x.coords)  # (N,)
            queries = keys[:, None] + _offset_keys(offsets)[None, :]  # (N, K)
            table = _lookup(x, queries)
        x.cache[name] = table
    return x.cache[name]


@dataclass
class DownMap:
    """How the voxels at stride s feed their parents at stride 2s (k2 s2 conv)."""

    parent_coords: torch.Tensor  # (Np, 4) int64, sorted by key
    nbr: torch.Tensor  # (Np, 8) child row per offset, N_child where absent
    child_parent: torch.Tensor  # (N,) parent row of every child
    child_offset: torch.Tensor  # (N,) offset index 4 dx + 2 dy + dz in 0..7


def down_map(x: SparseTensor) -> DownMap:
    """Parents floor(c / 2s) x 2s of x's voxels (floor, not truncation), cached on x."""
    if "down" not in x.cache:
        s = x.stride
        parent_xyz = torch.div(x.coords[:, 1:], 2 * s, rounding_mode="floor") * (2 * s)  # (N, 3)
        parent = torch.cat([x.coords[:, :1], parent_xyz], dim=1)  # (N, 4)
        parent_keys, child_parent = torch.unique(
            coords_to_keys(parent), sorted=True, return_inverse=True
        )
        bits = torch.div(x.coords[:, 1:] - parent_xyz, s, rounding_mode="floor")  # (N, 3) in {0, 1}
        child_offset = bits[:, 0] * 4 + bits[:, 1] * 2 + bits[:, 2]
        n = x.coords.shape[0]
        nbr = torch.full((parent_keys.numel(), 8), n, dtype=torch.int64, device=x.coords.device)
        nbr[child_parent, child_offset] = torch.arange(n, device=x.coords.device)
        x.cache["down"] = DownMap(keys_to_coords(parent_keys), nbr, child_parent, child_offset)
    return x.cache["down"]


def up_map(coarse: SparseTensor, fine: SparseTensor) -> torch.Tensor:
    """(N_fine, 8) table of the transposed conv: row i has fine voxel i's parent at its offset."""
    parent, offset = _parents_in(coarse, fine)
    n_coarse = coarse.coords.shape[0]
    nbr = torch.full((fine.coords.shape[0], 8), n_coarse, dtype=torch.int64, device=parent.device)
    nbr[torch.arange(parent.numel(), device=parent.device), offset] = parent
    return nbr


def cached_up_map(
    coarse: SparseTensor, fine: SparseTensor, with_pairs: bool
) -> tuple[torch.Tensor, Pairs | None]:
    """``up_map(coarse, fine)`` and (``with_pairs``) its offset-sorted pairs, kept in fine's
    cache while the coarse voxels are the same coordinate tensor."""
    entry = fine.cache.get("up")
    if entry is None or entry[0] is not coarse.coords:
        entry = [coarse.coords, up_map(coarse, fine), None]
        fine.cache["up"] = entry
    if with_pairs and entry[2] is None:
        entry[2] = _pairs(entry[1], coarse.coords.shape[0])
    return entry[1], entry[2] if with_pairs else None


def _parents_in(coarse: SparseTensor, fine: SparseTensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(parent row in coarse, offset index) of every fine voxel."""
    if coarse.stride != 2 * fine.stride:
        raise ValueError(f"transposed conv needs stride {2 * fine.stride}, got {coarse.stride}")
    dmap = down_map(fine)
    same = dmap.parent_coords is coarse.coords  # the usual case: coarse came from fine's down map
    if not same and (
        dmap.parent_coords.shape != coarse.coords.shape
        or not torch.equal(dmap.parent_coords, coarse.coords)
    ):
        # The coarse tensor was not made from `fine` by a down conv: look the parents up by key.
        parent_rows = _lookup(coarse, coords_to_keys(dmap.parent_coords))
        if bool((parent_rows == coarse.coords.shape[0]).any()):
            raise ValueError(
                "transposed conv: some fine voxels have no parent in the coarse tensor"
            )
        return parent_rows[dmap.child_parent], dmap.child_offset
    return dmap.child_parent, dmap.child_offset


def _nbytes(obj: Any, seen: set[int] | None = None) -> int:
    """Bytes of the tensors inside a cache (dicts, lists, tuples, dataclass-like objects)."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return 0
    seen.add(id(obj))
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, dict):
        return sum(_nbytes(v, seen) for v in obj.values())
    if isinstance(obj, list | tuple):
        return sum(_nbytes(v, seen) for v in obj)
    if hasattr(obj, "__dict__"):
        return _nbytes(vars(obj), seen)
    return 0


class KernelMapStore:
    """Level caches (kernel maps, pairs, window plans) of voxel sets kept between forward passes.

    Multistage backprop embeds each chunk twice (stage 1 without a graph, stage 3 with one); the
    second pass finds the first pass's cache by exact coordinates (``torch.equal``) and takes it
    out of the store (each chunk is re-forwarded once). Caches are kept while their total stays
    under ``max_bytes``; a chunk over the budget is rebuilt in stage 3 as before. The tables depend
    on the coordinates only, so descriptors and gradients are the same with or without the store.
    """

    def __init__(self, max_bytes: int = 1 << 30) -> None:
        self.max_bytes = int(max_bytes)
        self.held_bytes = 0
        self.hits = 0
        self.recording = True  # register new caches for ``keep`` (stage 1); off in stage 3
        self._entries: list[tuple[torch.Tensor, dict[str, Any], int]] = []  # (coords, cache, bytes)
        self._pending: list[tuple[torch.Tensor, dict[str, Any]]] = []

    def attach(self, x: SparseTensor) -> SparseTensor:
        """x with a stored cache of the same voxels (taken out of the store), or x itself with
        its cache registered for ``keep`` while ``recording``."""
        for i, (coords, cache, size) in enumerate(self._entries):
            if coords.shape == x.coords.shape and torch.equal(coords, x.coords):
                del self._entries[i]
                self.held_bytes -= size
                self.hits += 1
                return SparseTensor(coords, x.feats, x.stride, x.batch_size, cache)
        if self.recording:
            self._pending.append((x.coords, x.cache))
        return x

    def keep(self) -> None:
        """After a forward pass: keep the caches it built while they fit the byte budget."""
        for coords, cache in self._pending:
            size = _nbytes(cache) + _nbytes(coords)
            if self.held_bytes + size <= self.max_bytes:
                self._entries.append((coords, cache, size))
                self.held_bytes += size
        self._pending.clear()

    def clear(self) -> None:
        self._entries.clear()
        self._pending.clear()
        self.held_bytes = 0


# ------------------------------------------------------------------------------------------------
# Evaluating a neighbour table

# Rows are processed in chunks of at most ~32 MB of gathered fp32.
_GEMM_CHUNK_ELEMENTS = 1 << 23


def _row_chunks(n_rows: int, row_elements: int) -> list[slice]:
    step = max(1, _GEMM_CHUNK_ELEMENTS // max(1, row_elements))
    return [slice(i, min(i + step, n_rows)) for i in range(0, n_rows, step)] or [slice(0, 0)]


def _accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """Sums over many terms (scatter-adds, weight gradients) run in fp32 for half-precision
    inputs."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def compute_dtype(feats: torch.Tensor, weight: torch.Tensor) -> torch.dtype:
    """The dtype a sparse conv multiplies in: autocast's (bf16/fp16) when autocast is on for the
    features' device, else the promoted dtype of features and weight (fp32 for fp32 weights)."""
    device_type = feats.device.type
    if torch.is_autocast_enabled(device_type):
        return torch.get_autocast_dtype(device_type)
    return torch.promote_types(feats.dtype, weight.dtype)


class _GatherGemm(torch.autograd.Function):
    """out = gather(feats, nbr) (N_out, K C_in) @ W (K C_in, C_out); the gather is recomputed in
    backward.

    Products run in ``dtype`` (inputs are cast inside, so the fp32 weight keeps an fp32 gradient);
    the output has ``dtype``, the gradients the dtypes of the inputs.
    """

    @staticmethod
    def forward(ctx, feats, weight, nbr, dtype: torch.dtype) -> torch.Tensor:
        n_out, k = nbr.shape
        c_in, c_out = weight.shape[1], weight.shape[2]
        f = feats.to(dtype)
        padded = torch.cat([f, f.new_zeros(1, c_in)])  # (N_in + 1, C_in)
        w2d = weight.to(dtype).reshape(k * c_in, c_out)
        out = f.new_empty(n_out, c_out)
        for rows in _row_chunks(n_out, k * c_in):
            cols = gather_rows(padded, nbr[rows]).view(-1, k * c_in)  # (n, K C_in)
            torch.mm(cols, w2d, out=out[rows])
        ctx.save_for_backward(feats, weight, nbr)
        ctx.dtype = dtype
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        feats, weight, nbr = ctx.saved_tensors
        dtype = ctx.dtype
        n_out, k = nbr.shape
        c_in, c_out = weight.shape[1], weight.shape[2]
        w2d = weight.to(dtype).reshape(k * c_in, c_out)
        grad_out = grad_out.to(dtype).contiguous()
        grad_feats = grad_weight = grad_padded = None
        f = feats.to(dtype)
        padded = torch.cat([f, f.new_zeros(1, c_in)])  # (N_in + 1, C_in)
        accumulate = _accumulation_dtype(dtype)
        if ctx.needs_input_grad[1]:
            grad_weight = torch.zeros(w2d.shape, dtype=accumulate, device=w2d.device)
        if ctx.needs_input_grad[0]:
            grad_padded = torch.zeros(padded.shape, dtype=accumulate, device=padded.device)
        for rows in _row_chunks(n_out, k * c_in):
            index = nbr[rows].reshape(-1)
            if grad_weight is not None:
                cols = padded.index_select(0, index).view(-1, k * c_in)  # (n, K C_in)
                grad_weight.add_(torch.mm(cols.t(), grad_out[rows]))
            if grad_padded is not None:
                grad_cols = torch.mm(grad_out[rows], w2d.t()).view(-1, c_in)  # (n K, C_in)
                grad_padded.index_add_(0, index, grad_cols.to(accumulate))
        if grad_padded is not None:
            grad_feats = grad_padded[:-1].to(feats.dtype)
        if grad_weight is not None:
            grad_weight = grad_weight.view(k, c_in, c_out).to(weight.dtype)
        return grad_feats, grad_weight, None, None


class Pairs(NamedTuple):
    """A neighbour table as its existing (input, output) pairs, sorted by kernel offset.

    in_rows, out_rows: (P,) int64; counts[k]: the pairs of offset k (contiguous, in order).
    identity: the offset whose pairs are (i, i) for every row (a submanifold conv's centre), left
    out of the lists (count 0) and applied as one dense product; None where there is none.
    """

    in_rows: torch.Tensor
    out_rows: torch.Tensor
    counts: list[int]
    identity: int | None = None


class _GroupedPairs(torch.autograd.Function):
    """Only the existing (input, output) pairs: one gather, one mm per offset on slices, one
    scatter-add.

    Pairs are sorted by kernel offset (``counts[k]`` pairs each), so each offset's rows are a
    contiguous slice of the gathered matrix. The identity offset (``Pairs.identity``) needs neither
    gather nor scatter: its product over all rows starts the sum. The gather is recomputed in
    backward instead of being stored. Products run in ``dtype``, the scatter-adds in fp32 for
    half-precision ``dtype``.
    """

    @staticmethod
    def forward(ctx, feats, weight, in_rows, out_rows, counts, identity, n_out: int, dtype):
        w = weight.to(dtype)
        f = feats.to(dtype)
        gathered = f.index_select(0, in_rows)  # (P, C_in)
        products = gathered.new_empty(in_rows.numel(), weight.shape[2])  # (P, C_out)
        # the offsets' row blocks as views made in one call each (a Python slice per offset
        # costs more than the small products at coarse strides)
        for rows, w_k, out_rows_k in zip(
            gathered.split(counts), w.unbind(0), products.split(counts), strict=True
        ):
            if rows.shape[0]:
                torch.mm(rows, w_k, out=out_rows_k)
        accumulate = _accumulation_dtype(dtype)
        if identity is None:
            out = products.new_zeros(n_out, weight.shape[2], dtype=accumulate)
        else:  # every row feeds itself: (N, C_in) @ (C_in, C_out), no gather, no scatter
            out = torch.mm(f, w[identity]).to(accumulate)
        out = out.index_add_(0, out_rows, products.to(accumulate)).to(dtype)  # (N_out, C_out)
        ctx.save_for_backward(feats, weight, in_rows, out_rows)
        ctx.counts, ctx.identity, ctx.dtype = counts, identity, dtype
        return out

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight, in_rows, out_rows = ctx.saved_tensors
        dtype, identity = ctx.dtype, ctx.identity
        w = weight.to(dtype)
        grad_out = grad_out.to(dtype)
        grad_products = grad_out.index_select(0, out_rows)  # (P, C_out)
        need_feats, need_weight = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        f = feats.to(dtype) if need_weight else None  # only the weight gradients read it
        gathered = f.index_select(0, in_rows) if need_weight else None  # (P, C_in)
        grad_gathered = (
            grad_products.new_empty(in_rows.numel(), weight.shape[1]) if need_feats else None
        )
        grad_weight = torch.zeros_like(weight) if need_weight else None
        counts = ctx.counts
        blocks = grad_products.split(counts)  # (count_k, C_out) per offset
        if gathered is not None:
            for k, (rows, grad_rows) in enumerate(zip(gathered.split(counts), blocks, strict=True)):
                if rows.shape[0]:
                    grad_weight[k] = torch.mm(rows.t(), grad_rows)
            if identity is not None:
                grad_weight[identity] = torch.mm(f.t(), grad_out)
        if grad_gathered is not None:
            for grad_rows, w_k, out in zip(
                blocks, w.unbind(0), grad_gathered.split(counts), strict=True
            ):
                if grad_rows.shape[0]:
                    torch.mm(grad_rows, w_k.t(), out=out)
        grad_feats = None
        if grad_gathered is not None:
            accumulate = _accumulation_dtype(dtype)
            if identity is None:
                grad_feats = torch.zeros(feats.shape, dtype=accumulate, device=feats.device)
            else:
                grad_feats = torch.mm(grad_out, w[identity].t()).to(accumulate)
            grad_feats = grad_feats.index_add_(0, in_rows, grad_gathered.to(accumulate))
            grad_feats = grad_feats.to(feats.dtype)
        return grad_feats, grad_weight, None, None, None, None, None, None


def _pairs(nbr: torch.Tensor, n_in: int, identity: int | None = None) -> Pairs:
    """(N_out, K) table -> its existing pairs sorted by offset (then output row).

    ``identity``: an offset that may map every row onto itself (a submanifold table's centre,
    ``n_in`` = N_out); checked once here, and left out of the lists when it does.
    """
    if identity is not None:
        rows = torch.arange(nbr.shape[0], device=nbr.device)
        if nbr.shape[0] != n_in or not torch.equal(nbr[:, identity], rows):
            identity = None
    valid = nbr < n_in  # (N_out, K)
    if identity is not None:
        valid[:, identity] = False
    valid_t = valid.t()  # (K, N_out)
    offset, out_rows = valid_t.nonzero(
        as_tuple=True
    )  # row-major: sorted by offset, then output row
    in_rows = nbr.reshape(-1).index_select(0, out_rows * nbr.shape[1] + offset)  # nbr[o, k]
    counts = valid_t.sum(dim=1).tolist()
    return Pairs(in_rows, out_rows, counts, identity)


def apply_kernel_map(
    feats: torch.Tensor,
    weight: torch.Tensor,
    nbr: torch.Tensor,
    algorithm: str = "auto",
    pairs: Pairs | None = None,
) -> torch.Tensor:
    """(N_in, C_in) features, (K, C_in, C_out) weights, (N_out, K) table -> (N_out, C_out).

    ``pairs`` (from ``_pairs``) may be passed in to reuse a cached conversion for "grouped".
    Under autocast the products run in autocast's dtype (bf16 features meet fp32 weights there),
    otherwise in the promoted dtype of ``feats`` and ``weight``; see ``compute_dtype``.
    """
    dtype = compute_dtype(feats, weight)
    if algorithm == "auto":
        if feats.shape[1] <= _AUTO_GEMM_MAX_CHANNELS:
            algorithm = "gemm"
        else:
            pairs = _pairs(nbr, feats.shape[0]) if pairs is None else pairs
            present = pairs.in_rows.numel() + (0 if pairs.identity is None else nbr.shape[0])
            dense = present >= _AUTO_GEMM_MIN_DENSITY * nbr.numel()
            algorithm = "gemm" if dense else "grouped"
    if algorithm == "gemm":
        return _GatherGemm.apply(feats, weight, nbr, dtype)
    if algorithm == "grouped":
        p = _pairs(nbr, feats.shape[0]) if pairs is None else pairs
        return _GroupedPairs.apply(
            feats, weight, p.in_rows, p.out_rows, p.counts, p.identity, nbr.shape[0], dtype
        )
    if algorithm == "naive":
        return _naive_kernel_map(feats.to(dtype), weight.to(dtype), nbr)
    raise ValueError(f"unknown sparse conv algorithm {algorithm!r}; choose one of {ALGORITHMS}")


def _naive_kernel_map(feats: torch.Tensor, weight: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
    """The reference: one gather + mm + index_add per offset in plain autograd (sums in fp32)."""
    n_in = feats.shape[0]
    accumulate = _accumulation_dtype(feats.dtype)
    out = feats.new_zeros(nbr.shape[0], weight.shape[2], dtype=accumulate)
    for k in range(nbr.shape[1]):
        out_rows = (nbr[:, k] < n_in).nonzero().squeeze(1)
        if out_rows.numel():
            product = torch.mm(feats.index_select(0, nbr[out_rows, k]), weight[k])
            out = out.index_add(0, out_rows, product.to(accumulate))
    return out.to(feats.dtype)


# ------------------------------------------------------------------------------------------------
# Modules


def _kaiming_fan_out(weight: torch.Tensor) -> None:
    """Kaiming-normal, fan_out = K x C_out, ReLU gain (ME's init of MinkowskiConvolution)."""
    k, _, c_out = weight.shape
    with torch.no_grad():
        weight.normal_(0.0, math.sqrt(2.0 / (k * c_out)))


class SparseConv(nn.Module):
    """Sparse 3-D convolution, without bias as the paper's network.

    kernel_size odd, stride 1: submanifold (output on the input voxels). kernel_size 2, stride 2:
    strided conv onto the parent voxels floor(c / 2s) x 2s. kernel_size 1: per-voxel linear map.
    ``bias`` is None; ``model.fuse.fuse_for_inference`` sets a (C_out,) one where it folds the
    BatchNorm that follows into the conv.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1
    ) -> None:
        super().__init__()
        if stride == 2 and kernel_size != 2:
            raise ValueError("strided sparse conv supports only kernel_size 2 (k2 s2)")
        if stride == 1 and kernel_size % 2 != 1:
            raise ValueError(f"stride-1 sparse conv needs an odd kernel, got {kernel_size}")
        if stride not in (1, 2):
            raise ValueError(f"stride must be 1 or 2, got {stride}")
        self.in_channels, self.out_channels = in_channels, out_channels
        self.kernel_size, self.stride = kernel_size, stride
        self.algorithm = "auto"
        volume = kernel_size**3
        self.weight = nn.Parameter(
            torch.empty(volume, in_channels, out_channels)
        )  # (K, C_in, C_out)
        _kaiming_fan_out(self.weight)
        self.register_parameter("bias", None)

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self._convolve(x)
        if self.bias is None:
            return out
        return out.replace_feats(out.feats + self.bias.to(out.feats.dtype))

    def _convolve(self, x: SparseTensor) -> SparseTensor:
        if x.feats.shape[1] != self.in_channels:
            raise ValueError(f"expected {self.in_channels} input channels, got {x.feats.shape[1]}")
        if self.kernel_size == 1:
            dtype = compute_dtype(x.feats, self.weight)
            return x.replace_feats(x.feats.to(dtype) @ self.weight[0].to(dtype))
        if self.algorithm == "spconv":
            from helios_lpr.model.spconv_backend import conv_forward

            return conv_forward(self, x)
        if self.stride == 1:
            name = f"subm{self.kernel_size}"
            nbr = submanifold_map(x, self.kernel_size)
            feats = apply_kernel_map(
                x.feats, self.weight, nbr, self.algorithm, pairs=self._pairs(x, name, nbr)
            )
            return x.replace_feats(feats)
        dmap = down_map(x)
        pairs = self._pairs(x, "down", dmap.nbr)
        feats = apply_kernel_map(x.feats, self.weight, dmap.nbr, self.algorithm, pairs=pairs)
        # The parents' cache hangs off x's, so a reused stride-1 cache (KernelMapStore) reuses
        # every coarser level too.
        parent_cache = x.cache.setdefault("parent_cache", {})
        return SparseTensor(dmap.parent_coords, feats, 2 * x.stride, x.batch_size, parent_cache)

    def _pairs(self, x: SparseTensor, name: str, nbr: torch.Tensor):
        """The table as offset-sorted pairs (cached) when the grouped algorithm may run."""
        if self.algorithm not in ("auto", "grouped"):
            return None
        if self.algorithm == "auto" and self.in_channels <= _AUTO_GEMM_MAX_CHANNELS:
            return None  # "auto" takes the dense GEMM here and needs no pairs
        if f"{name}_pairs" not in x.cache:
            # a submanifold table's centre offset maps every voxel onto itself
            centre = nbr.shape[1] // 2 if self.stride == 1 else None
            x.cache[f"{name}_pairs"] = _pairs(nbr, x.coords.shape[0], centre)
        return x.cache[f"{name}_pairs"]

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, algorithm={self.algorithm!r}"
        )


class SparseConvTranspose(nn.Module):
    """k2 s2 transposed conv from stride 2s back onto the existing voxels of a stride-s tensor.

    Every fine voxel receives its parent's features through the weight of its offset (ME's
    transposed conv with ``expand_coordinates=False``), so the sums are exact and no new voxels
    appear.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.algorithm = "auto"
        self.weight = nn.Parameter(torch.empty(8, in_channels, out_channels))  # (K, C_in, C_out)
        bound = 1.0 / math.sqrt(out_channels * 8)  # ME's default init for transposed convs
        with torch.no_grad():
            self.weight.uniform_(-bound, bound)

    def forward(self, coarse: SparseTensor, fine: SparseTensor) -> SparseTensor:
        if coarse.feats.shape[1] != self.in_channels:
            raise ValueError(
                f"expected {self.in_channels} input channels, got {coarse.feats.shape[1]}"
            )
        nbr, pairs = cached_up_map(coarse, fine, self.algorithm in ("auto", "grouped"))
        feats = apply_kernel_map(coarse.feats, self.weight, nbr, self.algorithm, pairs=pairs)
        return SparseTensor(fine.coords, feats, fine.stride, fine.batch_size, fine.cache)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, algorithm={self.algorithm!r}"


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over all voxels of the batch (MinkowskiBatchNorm)."""

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace_feats(super().forward(x.feats))


class SparseScanNorm(nn.Module):
    """Normalisation over each scan's own voxels (an instance norm): per scan and channel, mean 0
    and variance 1, then BN's affine weight and bias. No running statistics, so training and
    evaluation compute one function, independent of the other scans of the batch; a scan's
    density statistics (which differ by sensor) are normalised away. Not the paper's network
    (``norm="scan"``; docs/RESULTS.md 9)."""

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: SparseTensor) -> SparseTensor:
        feats, batch = x.feats, x.batch_index
        mean = segment_mean(feats, batch, x.batch_size)  # (B, C)
        centred = feats - mean[batch]
        var = segment_mean(centred * centred, batch, x.batch_size)  # (B, C), biased as BN's
        normed = centred * torch.rsqrt(var[batch] + self.eps)
        return x.replace_feats(normed * self.weight + self.bias)


def use_scan_norm(module: nn.Module) -> nn.Module:
    """Replace every SparseBatchNorm inside ``module`` by a SparseScanNorm (fresh affine)."""
    for name, child in module.named_children():
        if isinstance(child, SparseBatchNorm):
            setattr(module, name, SparseScanNorm(child.num_features, child.eps))
        else:
            use_scan_norm(child)
    return module


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace_feats(torch.relu(x.feats))


def segment_mean(feats: torch.Tensor, batch: torch.Tensor, batch_size: int) -> torch.Tensor:
    """(N, C) features, (N,) scan index -> (B, C) per-scan means (0 for scans without voxels)."""
    sums = feats.new_zeros(batch_size, feats.shape[1]).index_add(0, batch, feats)  # (B, C)
    counts = torch.bincount(batch, minlength=batch_size).clamp_(min=1).to(feats.dtype)
    return sums / counts[:, None]


def eca_kernel_size(channels: int, gamma: float = 2.0, beta: float = 1.0) -> int:
    """ECA-Net's adaptive kernel: floor((log2 C + b) / gamma), odd (3 for 32/64, 5 for 128)."""
    t = int(abs((math.log2(channels) + beta) / gamma))
    return t if t % 2 else t + 1


class SparseECA(nn.Module):
    """Efficient channel attention per scan: mean pool, Conv1d over channels, sigmoid, rescale."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        k = eca_kernel_size(channels)
        self.conv = nn.Conv1d(1, 1, kernel_size=k, padding=(k - 1) // 2, bias=False)

    def forward(self, x: SparseTensor) -> SparseTensor:
        pooled = segment_mean(x.feats, x.batch_index, x.batch_size)  # (B, C)
        gate = torch.sigmoid(self.conv(pooled[:, None, :]))[:, 0, :]  # (B, C)
        return x.replace_feats(x.feats * gate[x.batch_index])


def set_conv_algorithm(module: nn.Module, algorithm: str) -> None:
    """Switch every SparseConv and SparseConvTranspose inside ``module`` to ``algorithm`` (one of
    ``ALGORITHMS``)."""
    if (
        algorithm == "spconv"
    ):  # optional CUDA backend for SparseConv; transposed convs stay on "auto"
        from helios_lpr.model.spconv_backend import available

        if not available():
            raise RuntimeError("sparse conv algorithm 'spconv' needs CUDA and the spconv package")
    elif algorithm not in ALGORITHMS:
        raise ValueError(
            f"unknown sparse conv algorithm {algorithm!r}; choose one of {ALGORITHMS} or 'spconv'"
        )
    for m in module.modules():
        if isinstance(m, SparseConv):
            m.algorithm = algorithm
        elif isinstance(m, SparseConvTranspose):
            m.algorithm = "auto" if algorithm == "spconv" else algorithm
