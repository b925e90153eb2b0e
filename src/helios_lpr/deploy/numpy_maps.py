"""A NumPy map builder: one scan's maps layout v1 (docs/EXPORT.md) without torch.

``build_arrays(points, authors_compat)`` restates ``helios_lpr.model.maps.build_maps`` +
``layout.maps_arrays`` for the HeLiOS presets with NumPy alone, in both arithmetics (ours:
float64, origin 0, theta wrapped, clamped bins; the authors': float32 as
``model/sptr_arithmetic.py``). It is the reference a C++ port can follow line by line; tests
compare it with the PyTorch builder array by array.
"""

from __future__ import annotations

import math

import numpy as np

MAPS_LAYOUT = "helios-lpr-maps/1"  # the version of the layout (docs/EXPORT.md)
LEVELS = 4
TOP_DOWN = 2  # top-down levels (onto strides 8, then 4)
BINS = 24
CUBIC_ROWS, SPHERICAL_ROWS = 2 * BINS - 1, 2 * BINS
STEP = 0.01  # /100 units -> 1 m voxels
CUBIC_M = 4.0
SPHERICAL_DEG, SPHERICAL_R, EXPANSION = 1.8, 10.0, 1.5
RADIAL_STEP = 0.0125
_OFF = 1 << 15
F32 = np.float32


def _keys(xyz: np.ndarray) -> np.ndarray:
    """(N, 3) int64 -> (N,) keys that sort as (x, y, z)."""
    s = xyz + _OFF
    return (s[:, 0] << 32) | (s[:, 1] << 16) | s[:, 2]


def _coords(keys: np.ndarray) -> np.ndarray:
    """Inverse of ``_keys``."""
    mask = (1 << 16) - 1
    return np.stack([(keys >> 32) - _OFF, ((keys >> 16) & mask) - _OFF, (keys & mask) - _OFF], 1)


def _lookup(sorted_keys: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Rows of ``queries`` (any shape) in ``sorted_keys``, len(sorted_keys) where absent."""
    n = sorted_keys.shape[0]
    pos = np.minimum(np.searchsorted(sorted_keys, queries), n - 1)
    return np.where(sorted_keys[pos] == queries, pos, n)


def voxels(points: np.ndarray, keep_zero_points: bool) -> np.ndarray:
    """(N, 3) float32 /100 units -> (N1, 3) int64 voxels sorted by (x, y, z)."""
    xyz = np.asarray(points, dtype=F32)[:, :3]
    if not keep_zero_points:
        xyz = xyz[(xyz != 0).any(axis=1)]
    return _coords(np.unique(_keys(np.floor(xyz / F32(STEP)).astype(np.int64))))


def submanifold(coords: np.ndarray, stride: int, kernel: int) -> np.ndarray:
    """(N, k^3) rows at c + stride (dx, dy, dz), offsets z fastest, N where absent."""
    r = kernel // 2
    axis = np.arange(-r, r + 1)
    offsets = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3) * stride
    keys = _keys(coords)
    return _lookup(keys, keys[:, None] + _keys(offsets)[None, :] - _keys(np.zeros((1, 3), int)))


def down(coords: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """-> (parent coords sorted, (Np, 8) child rows, parent row and offset of each child)."""
    parent = np.floor_divide(coords, 2 * stride) * (2 * stride)
    parent_keys, inverse = np.unique(_keys(parent), return_inverse=True)
    parents, inverse = _coords(parent_keys), inverse.reshape(-1)
    bits = (coords - parent) // stride
    offset = bits[:, 0] * 4 + bits[:, 1] * 2 + bits[:, 2]
    n = coords.shape[0]
    nbr = np.full((parents.shape[0], 8), n, dtype=np.int64)
    nbr[inverse, offset] = np.arange(n)
    return parents, nbr, inverse, offset


def _spherical_ours(c: np.ndarray) -> np.ndarray:
    p = c.astype(np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    theta = np.remainder(np.degrees(np.arctan2(y, x)) + 180.0, 360.0)
    theta = np.where(theta >= 360.0, theta - 360.0, theta)
    beta = np.degrees(np.arctan2(np.hypot(x, y), z))
    return np.stack([theta, beta, np.sqrt((p * p).sum(1))], 1)


def _div_number(values: np.ndarray, number: float) -> np.ndarray:
    """float32 values / number as CUDA: times float32(1 / float32(number))."""
    return values * (F32(1.0) / F32(number))


def _spherical_authors(c: np.ndarray) -> np.ndarray:
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    atan2 = lambda a, b: np.arctan2(a.astype(np.float64), b.astype(np.float64)).astype(F32)  # noqa: E731
    theta = _div_number((atan2(y.astype(F32), x.astype(F32)) + F32(math.pi)) * F32(180), math.pi)
    rho = np.sqrt((x * x + y * y).astype(F32))
    beta = _div_number(atan2(rho, z.astype(F32)) * F32(180), math.pi)
    r = np.sqrt((x * x + y * y + z * z).astype(F32))
    return np.stack([theta, beta, r], 1).astype(F32)


def _radial_ours(dr: np.ndarray) -> np.ndarray:
    mantissa, exponent = np.frexp(np.abs(dr).astype(np.float64) / RADIAL_STEP + 2.0)
    k = 2 * (exponent.astype(np.int64) - 1) - 2 + (mantissa >= 0.75)
    return np.clip(np.where(dr >= 0, BINS + k, BINS - 1 - k), 0, SPHERICAL_ROWS - 1)


def _radial_authors(dr: np.ndarray) -> np.ndarray:
    magnitude = np.abs(dr).astype(F32)
    ratio = _div_number(magnitude + F32(2 * RADIAL_STEP), RADIAL_STEP)
    log = np.log(ratio.astype(np.float64)).astype(F32)
    idx = F32(2) * np.floor(_div_number(log, math.log(2))) - F32(2)
    upper = (F32(3) * np.power(F32(2), np.trunc(idx * F32(0.5))) - F32(2)) * F32(RADIAL_STEP)
    idx = idx + (upper <= magnitude).astype(F32)
    idx = np.where(dr >= 0, idx, -idx - F32(1))
    return np.clip(idx.astype(np.int64) + BINS, 0, SPHERICAL_ROWS - 1)


def _windows(indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, k) window indices -> (N, S) token rows of each token's window (row order, padded with
    the window's first row) and (N, S) mask."""
    low = indices.min(0)
    extent = indices.max(0) - low + 1
    key = np.zeros(indices.shape[0], dtype=np.int64)
    for axis in range(indices.shape[1]):  # linearised window index (extents are small)
        key = key * extent[axis] + (indices[:, axis] - low[axis])
    _, window = np.unique(key, return_inverse=True)
    window = window.reshape(-1)
    order = np.argsort(window, kind="stable")
    counts = np.bincount(window)
    start = np.cumsum(counts) - counts
    slot = np.arange(order.shape[0]) - start[window[order]]
    table = np.repeat(order[start][:, None], counts.max(), axis=1)  # (W, S) first row padding
    table[window[order], slot] = order
    mask = np.arange(counts.max())[None, :] < counts[:, None]
    return table[window], mask[window]


def _rows(keys: np.ndarray, quant: np.ndarray, rows: int, clamp: tuple[int, int] | None):
    """(N, S) keys, (N, k) bins -> (N, S, k) flat rows a L + (q_i - q_j + 23)."""
    rel = quant[:, None, :] - quant[keys] + (BINS - 1)
    if clamp is not None:
        rel = np.clip(rel, *clamp)
    return rel + np.arange(quant.shape[1]) * rows


def cubic_tables(c: np.ndarray, authors: bool) -> tuple[np.ndarray, ...]:
    if authors:
        p = (c - c.min(0)).astype(F32)
        w = F32(CUBIC_M)
        keys, mask = _windows(np.floor_divide(c - c.min(0), int(CUBIC_M)))
        quant = np.floor_divide(np.remainder(p, w), w / F32(BINS)).astype(np.int64)
    else:
        keys, mask = _windows(np.floor(c / CUBIC_M).astype(np.int64))
        quant = np.floor(np.remainder(c.astype(np.float64), CUBIC_M) / (CUBIC_M / BINS))
        quant = np.clip(quant.astype(np.int64), 0, BINS - 1)
    return keys, mask, _rows(keys, quant, CUBIC_ROWS, None)


def spherical_tables(c: np.ndarray, level: int, authors: bool) -> tuple[np.ndarray, ...]:
    angle = SPHERICAL_DEG * EXPANSION**level
    size = np.array([angle, angle, SPHERICAL_R])
    if authors:
        raw = _spherical_authors(c)
        sph = raw - raw.min(0)
        w32 = size.astype(F32)
        keys, mask = _windows(np.trunc(sph / w32).astype(np.int64))
        quantum = (size[:2] / BINS).astype(F32)
        quant = np.floor_divide(np.remainder(sph[:, :2], w32[:2]), quantum).astype(np.int64)
        angular = _rows(keys, quant, 0, (0, SPHERICAL_ROWS - 1))
        r = raw[:, 2]
        radial = _radial_authors(r[:, None] - r[keys])
    else:
        sph = _spherical_ours(c)
        keys, mask = _windows(np.floor(sph / size).astype(np.int64))
        quant = np.floor(np.remainder(sph[:, :2], size[:2]) / (size[:2] / BINS))
        angular = _rows(keys, np.clip(quant.astype(np.int64), 0, BINS - 1), 0, None)
        r = sph[:, 2]
        radial = _radial_ours(r[:, None] - r[keys])
    rows = np.concatenate([angular, radial[..., None]], -1) + np.arange(3) * SPHERICAL_ROWS
    return keys, mask, rows


def build_arrays(points: np.ndarray, authors_compat: bool = False) -> dict[str, np.ndarray]:
    """(N, 3) float32 points in /100 units of one scan -> maps layout v1 arrays."""
    coords = [voxels(points, keep_zero_points=authors_compat)]
    arrays = {"voxel_feats": np.ones((coords[0].shape[0], 1), F32),
              "stem": submanifold(coords[0], 1, 5)}  # fmt: skip
    parents = []
    for level in range(LEVELS):
        stride = 2**level
        coarse, nbr, inverse, offset = down(coords[-1], stride)
        parents.append((inverse, offset))
        coords.append(coarse)
        arrays[f"down{level}"] = nbr
        arrays[f"subm{level}"] = submanifold(coarse, 2 * stride, 3)
    for i in range(2):  # onto strides 8, then 4
        fine = LEVELS - 1 - i
        inverse, offset = parents[fine]
        nbr = np.full((coords[fine].shape[0], 8), coords[fine + 1].shape[0], dtype=np.int64)
        nbr[np.arange(inverse.shape[0]), offset] = inverse
        arrays[f"up{i}"] = nbr
    for level in range(LEVELS):
        c = coords[level + 1]
        for kind, (keys, mask, rows) in (("cubic", cubic_tables(c, authors_compat)),
                                         ("spherical", spherical_tables(c, level, authors_compat))):
            rows[~mask] = 0  # padded slots: row 0 (masked out)
            arrays.update({f"{kind}_keys{level}": keys, f"{kind}_mask{level}": mask,
                           f"{kind}_rows{level}": rows})  # fmt: skip
    return arrays
