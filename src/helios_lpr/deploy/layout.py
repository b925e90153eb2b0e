"""Maps layout v1: one scan's maps as named int64 / bool arrays, the inputs of the ONNX core.

docs/EXPORT.md is the reference (what a C++ port of the map builder must produce). Per level
l = 0..3 (strides 2, 4, 8, 16) and the stride-1 voxels:

- ``voxel_feats`` (N0, 1) float32 ones: the constant input feature of the stride-1 voxels;
- ``stem`` (N0, 125), ``subm{l}`` (N_{l+1}, 27): submanifold neighbour rows (the k5 stem, the k3
  convs of level l), offsets z fastest; a missing neighbour is the row count N of the input;
- ``down{l}`` (N_{l+1}, 8): children of each parent voxel (offset 4 dx + 2 dy + dz), N_l if absent;
- ``up{i}`` (N_fine, 8), i = 0, 1 (onto strides 8, then 4): row i holds fine voxel i's parent at
  its offset, N_coarse elsewhere;
- ``{cubic,spherical}_keys{l}`` (N_{l+1}, S) token rows of each query's window (padded with the
  window's first token), ``..._mask{l}`` (N_{l+1}, S) bool real keys, ``..._rows{l}``
  (N_{l+1}, S, 3) flat RPE rows a L + r_a(i, j) into a table viewed as (3 L, heads, 16), 0 on
  padded slots.
"""

from __future__ import annotations

import numpy as np
import torch

from helios_lpr.deploy.numpy_maps import LEVELS, TOP_DOWN
from helios_lpr.model.maps import Maps
from helios_lpr.model.windows import WindowPlan


def _level_caches(maps: Maps) -> list[dict]:
    """The caches of strides 1, 2, 4, 8, 16 (stride 1 first)."""
    caches = [maps.voxels.cache]
    for _ in range(LEVELS):
        caches.append(caches[-1]["parent_cache"])
    return caches


def _plan(cache: dict, kind: str) -> WindowPlan:
    found = [v for k, v in cache.items() if k.startswith(f"attention/{kind}/")]
    if len(found) != 1:
        raise ValueError(f"maps layout: {len(found)} {kind} window plans at a level, not 1")
    return found[0]


def query_tables(plan: WindowPlan, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A window plan -> per-query (N, S) keys, (N, S) mask, (N, S, 3) flat RPE rows."""
    width = int(plan.window_sizes.max())  # the largest window: no slot beyond it is real
    keys = np.zeros((n, width), dtype=np.int64)
    mask = np.zeros((n, width), dtype=bool)
    rows = np.zeros((n, width, 3), dtype=np.int64)
    used = plan.rpe_rows
    for bucket in plan.buckets:
        tokens, valid = bucket.tokens.numpy(), bucket.valid.numpy()  # (W, S) each
        s = tokens.shape[1]
        flat = used[bucket.rpe].numpy()  # (W, S, S, 3) rows of the full flat table
        window, slot = np.nonzero(valid)  # real queries
        query = tokens[window, slot]
        s = min(s, width)  # a bucket's capacity may exceed the largest window
        keys[query, :s] = tokens[window, :s]
        keys[query, s:] = tokens[window, :1]
        mask[query, :s] = valid[window, :s]
        rows[query, :s] = flat[window, slot, :s]
    rows[~mask] = 0  # padded slots (masked out)
    return keys, mask, rows


def maps_arrays(maps: Maps) -> dict[str, np.ndarray]:
    """A one-scan Maps (from ``build_maps``) -> the named arrays of layout v1."""
    if maps.batch_size != 1:
        raise ValueError(f"maps layout v1 holds one scan, got a batch of {maps.batch_size}")
    caches = _level_caches(maps)
    arrays: dict[str, np.ndarray] = {
        "voxel_feats": maps.voxels.feats.numpy().astype(np.float32),
        "stem": caches[0]["subm5"].numpy(),
    }
    for level in range(LEVELS):
        arrays[f"down{level}"] = caches[level]["down"].nbr.numpy()
        arrays[f"subm{level}"] = caches[level + 1]["subm3"].numpy()
    for i in range(TOP_DOWN):
        fine = caches[LEVELS - 1 - i]  # strides 8, then 4
        arrays[f"up{i}"] = fine["up"][1].numpy()
    for level in range(LEVELS):
        cache = caches[level + 1]
        n = arrays[f"subm{level}"].shape[0]  # voxels at this level
        for kind in ("cubic", "spherical"):
            keys, mask, rows = query_tables(_plan(cache, kind), n)
            arrays[f"{kind}_keys{level}"] = keys
            arrays[f"{kind}_mask{level}"] = mask
            arrays[f"{kind}_rows{level}"] = rows
    return arrays


def input_names() -> list[str]:
    """The ONNX core's input names, in order."""
    names = ["voxel_feats", "stem"]
    names += [f"down{level}" for level in range(LEVELS)]
    names += [f"subm{level}" for level in range(LEVELS)]
    names += [f"up{i}" for i in range(TOP_DOWN)]
    for level in range(LEVELS):
        for kind in ("cubic", "spherical"):
            names += [f"{kind}_keys{level}", f"{kind}_mask{level}", f"{kind}_rows{level}"]
    return names


def as_tensors(arrays: dict[str, np.ndarray]) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(arrays[name]) for name in input_names())
