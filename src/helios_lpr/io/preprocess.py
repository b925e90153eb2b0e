"""Benchmark preprocessing: crop at 100 m, exactly 8192 points, metres / 100, intensity to [0, 1].

Follows the HeLiPR toolbox steps 2, 3, 5 and 6 of PROTOCOL.md 1.2 (undistortion and keyframing
happen before, on raw records and poses):

- Livox only: `crop_livox_fov` (|azimuth| <= 35.2 deg, elevation in [-25, 38.6] deg);
- crop: keep points with 3-D range <= ``max_range_m``;
- target-size voxel filter: start at v = 1.001 m; while fewer than ``n_points`` voxels, v -= 0.002 m
  (below 0.01 m the cloud is left unfiltered); then while more than ``n_points``, v += 0.002 m. A
  voxel (index ``floor(p / v)``) becomes its xyz centroid with the mean intensity. If the result is
  short, it is padded with original points drawn with replacement from the caller's
  ``np.random.Generator`` (the authors seed with wall-clock time; we make it reproducible);
- normalise: intensity I -> (I - I_min) / (S - I_min), and 1 where I > S, with S = 256 for raw 8-bit
  intensities (the toolbox) or S = 1 for intensities already in [0, 1] (what ``load_scan`` returns);
  xyz / 100.

Differences from the toolbox, on purpose: the output rows are sorted (x, then y, z, intensity)
instead of hash-map order, so the same input and seed give the same file byte for byte.
"""

from __future__ import annotations

import numpy as np

from helios_lpr.geometry import VoxelCounter, voxel_centroids

START_VOXEL_M = 1.001
VOXEL_STEP_M = 0.002
MIN_FILTER_VOXEL_M = 0.01  # below this the toolbox leaves the cloud unfiltered
BISECT_LOOKBACK = 24  # steps re-checked linearly below the bisected crossing
RAW_INTENSITY_FULL_SCALE = 256.0


def crop_range(points: np.ndarray, max_range_m: float = 100.0) -> np.ndarray:
    """(N, C>=3) points -> the rows with 3-D range <= ``max_range_m`` (order kept)."""
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    keep = np.einsum("ij,ij->i", xyz, xyz) <= max_range_m**2
    return points[keep]


def crop_livox_fov(
    points: np.ndarray,
    half_azimuth_deg: float = 35.2,
    min_elevation_deg: float = -25.0,
    max_elevation_deg: float = 38.6,
) -> np.ndarray:
    """Toolbox step 2 (Livox only, ``isInFOV``): keep |atan2(y, x)| <= 35.2 deg and elevation
    atan2(z, hypot(x, y)) in [-25, +38.6] deg. Applied to raw Avia points before
    ``to_benchmark``."""
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    elevation = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    keep = (np.abs(azimuth) <= half_azimuth_deg) & (elevation >= min_elevation_deg)
    return points[keep & (elevation <= max_elevation_deg)]


def normalize_intensity(
    intensity: np.ndarray, full_scale: float = RAW_INTENSITY_FULL_SCALE
) -> np.ndarray:
    """(N,) intensities -> (N,) float64 in [0, 1]: (I - I_min) / (S - I_min), 1 where I > S.

    ``full_scale`` S is 256 for raw 8-bit intensities (toolbox ``normalizePointCloud``) and 1 for
    values already in [0, 1]. When I_min >= S every point is at or above full scale and gets 1.
    """
    values = np.asarray(intensity, dtype=np.float64)
    if len(values) == 0:
        return values.copy()
    i_min = float(values.min())
    if i_min >= full_scale:
        return np.ones_like(values)
    out = (values - i_min) / (full_scale - i_min)
    out[values > full_scale] = 1.0
    return out


def voxel_size_for(xyz: np.ndarray, n_points: int = 8192, search: str = "linear") -> float | None:
    """The toolbox's voxel-size search: the voxel edge in metres, or None when it ends unfiltered.

    Voxel sizes are ``1.001 + 0.002 k`` for integer k (computed from k, not by repeated addition, so
    no rounding drift). Fewer input points than ``n_points`` means the downward search runs out:
    None. ``search="linear"`` walks k one step at a time exactly as the toolbox does (hundreds of
    voxelisations for a dense 100 m cloud). ``search="bisect"`` gallops and bisects to a crossing,
    then re-checks the ``BISECT_LOOKBACK`` sizes below it one by one (~45 voxelisations): the same
    answer unless the count is non-monotonic over a wider span than that (not seen in tests, but
    not provable).
    """
    if search not in ("linear", "bisect"):
        raise ValueError(f"search must be 'linear' or 'bisect', got {search!r}")
    if len(xyz) < n_points:
        return None
    counter = VoxelCounter(xyz)
    counts: dict[int, int] = {}

    def count(k: int) -> int:
        if k not in counts:  # below 0.01 m the toolbox does not filter: every point stays
            counts[k] = len(xyz) if _voxel_m(k) < MIN_FILTER_VOXEL_M else counter.count(_voxel_m(k))
        return counts[k]

    k = 0
    if count(k) < n_points:  # downward: finer voxels until there are enough
        k = _first_crossing(k, -1, lambda j: count(j) >= n_points, search)
    if count(k) > n_points:  # upward: coarser voxels until there are few enough
        k = _first_crossing(k, +1, lambda j: count(j) <= n_points, search)
    voxel_m = _voxel_m(k)
    return None if voxel_m < MIN_FILTER_VOXEL_M else voxel_m


def _first_crossing(k: int, step: int, done, search: str) -> int:
    """First j = k + step, k + 2 step, ... with done(j); done(k) is False."""
    if search == "linear":
        j = k + step
        while not done(j):
            j += step
        return j
    # gallop: k + step, k + 2 step, k + 4 step, ... until done, then bisect the last bracket
    last_false, stride = k, 1
    while not done(k + step * stride):
        last_false = k + step * stride
        stride *= 2
    first_true = k + step * stride
    while abs(first_true - last_false) > 1:
        middle = (first_true + last_false) // 2
        if done(middle):
            first_true = middle
        else:
            last_false = middle
    # counts wobble near the crossing: look back a few steps for an earlier one (never before k)
    window = [first_true - step * i for i in range(BISECT_LOOKBACK, 0, -1)]
    earlier = [j for j in window if (j - k) * step > 0 and done(j)]
    return earlier[0] if earlier else first_true


def _voxel_m(k: int) -> float:
    return START_VOXEL_M + VOXEL_STEP_M * k


def downsample_to_size(
    points: np.ndarray, rng: np.random.Generator, n_points: int = 8192, search: str = "linear"
) -> np.ndarray:
    """(N, 4) points -> (n_points, 4) float64: toolbox voxel search, then padding with original
    points.

    Raises ValueError for an empty cloud (nothing to pad with). Rows are sorted by x, y, z,
    intensity.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"expected (N, 4) points, got shape {points.shape}")
    if len(points) == 0:
        raise ValueError("cannot downsample an empty cloud to a fixed size")
    voxel_m = voxel_size_for(points[:, :3], n_points, search)
    sampled = points if voxel_m is None else voxel_centroids(points, voxel_m)
    if len(sampled) < n_points:  # short: append original points chosen with replacement
        extra = rng.integers(0, len(points), size=n_points - len(sampled))
        sampled = np.concatenate([sampled, points[extra]], axis=0)
    return sampled[np.lexsort(sampled.T[::-1])]  # lexsort's last key is primary: x, y, z, intensity


def to_benchmark(
    points_m: np.ndarray,
    rng: np.random.Generator,
    max_range_m: float = 100.0,
    n_points: int = 8192,
    scale_m: float = 100.0,
    intensity_full_scale: float = RAW_INTENSITY_FULL_SCALE,
    source: str | None = None,
    search: str = "linear",
) -> np.ndarray:
    """(N, 3|4) sensor-frame points in metres -> (n_points, 4) float32 benchmark scan.

    Steps: crop at ``max_range_m``, toolbox target-size downsampling (padding short clouds with
    original points drawn from ``rng``), intensity normalisation, xyz / ``scale_m``. Without an
    intensity column every intensity is 0. ``intensity_full_scale``: 256 for raw 8-bit intensities
    (the toolbox), 1.0 for intensities in [0, 1] such as ``load_scan`` output. ``search``:
    "linear" (the toolbox's step-by-step voxel-size search, the default) or "bisect" (1.5-8x faster
    on the real sample scans, same result there; see `voxel_size_for` and docs/BENCHMARKS.md).

    Raises ValueError (naming ``source`` when given) for non-finite values or when no point lies
    within ``max_range_m``. A cloud with fewer than ``n_points`` points after the crop is padded, as
    the toolbox does, never dropped.
    """
    where = f"{source}: " if source else ""
    points = np.asarray(points_m)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(
            f"{where}expected (N, 3) or (N, 4) points in metres, got shape {points.shape}"
        )
    points = points.astype(np.float64)
    if points.shape[1] == 3:
        points = np.concatenate([points, np.zeros((len(points), 1))], axis=1)  # (N, 4)
    if not np.isfinite(points).all():
        bad = int(np.count_nonzero(~np.isfinite(points).all(axis=1)))
        raise ValueError(f"{where}{bad} of {len(points)} points have NaN/inf values")
    cropped = crop_range(points, max_range_m)
    if len(cropped) == 0:
        raise ValueError(f"{where}no point within {max_range_m} m (of {len(points)} points)")
    sampled = downsample_to_size(cropped, rng, n_points, search)
    sampled[:, 3] = normalize_intensity(sampled[:, 3], intensity_full_scale)
    sampled[:, :3] /= scale_m
    return sampled.astype(np.float32)
