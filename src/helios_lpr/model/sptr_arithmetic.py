"""The authors' float32 window and RPE-bin arithmetic, for weights converted from their checkpoints.

Their attention (``models/layers/transformer.py`` of minwoo0611/HeLiOS and sptr's
``sparse_self_attention``, PyTorch 1.13 on CUDA) computes the spherical coordinates, the windows
and the relative-position bins in float32, not in real numbers (NETWORK.md 3.5). This module
restates that arithmetic on any device:

- spherical coordinates from the integer voxel coordinates: ``atan2`` and ``sqrt`` in float32,
  then ``(theta + pi) * 180 / pi``; a division by a Python number runs on CUDA as a product with
  the float32 reciprocal of the float32 divisor (``cuda_scalar_div``), which differs from a
  rounded division by one ulp for about 15 % of the values;
- windows: ``trunc(float32(p - p_min) / float32(w))`` (torch_cluster's grid), integers for the
  cubic branch (their coordinates are int32, so the cubic grid divides integers);
- bins: ``torch.div((p - p_min) mod w, q, rounding_mode="floor")``, the exact floor of the real
  quotient of the two float32 values, with q = float32(4) / 24 in float32 for the cubic branch
  (0.16666667 > 1/6: offsets 1, 2, 3 fall in bins 5, 11, 17) and q = float32(float64 w / 24) for
  the spherical angles (one ulp away from float32(w) / 24 at levels 0, 1 and 3); no clamp of the
  bins, the spherical rows (all three axes) are clamped to [0, 47] after the radial split;
- radial rows from the raw r_i - r_j (not shifted by the minimum) with a float32 log.

Transcendentals (atan2, log) are taken as correctly rounded float32 values (computed in float64 and
rounded), so the result does not depend on the CPU's vector math library; CUDA's own atan2f and
logf are within 1-2 ulp of that and can still differ on a value within an ulp of a bin edge.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

RPE_BINS = 24
RADIAL_STEP = 0.05 * 0.25  # sptr's a, in voxel units
SPHERICAL_ROWS = 2 * RPE_BINS  # rows of the spherical tables; rows are clamped to [0, 47]


def f32(value: float, device: torch.device | None = None) -> Tensor:
    """A 0-d float32 tensor of ``value`` (rounded once from the float64 number)."""
    return torch.tensor(value, dtype=torch.float32, device=device)


def cuda_scalar_div(values: Tensor, divisor: float) -> Tensor:
    """float32 ``values / divisor`` as PyTorch's CUDA kernel computes it for a Python-number
    divisor: ``values * float32(1 / float32(divisor))``."""
    one = f32(1.0, values.device)
    return values * (one / f32(divisor, values.device))


def _atan2(y: Tensor, x: Tensor) -> Tensor:
    """Correctly rounded float32 atan2 of float32 inputs."""
    return torch.atan2(y.double(), x.double()).float()


def _log(values: Tensor) -> Tensor:
    """Correctly rounded float32 natural log of float32 inputs."""
    return torch.log(values.double()).float()


def spherical_coords(xyz: Tensor) -> Tensor:
    """(N, 3) integer voxel coordinates -> (N, 3) float32 [theta_deg, beta_deg, r] as their
    ``cart2sphere``: theta = (atan2(y, x) + pi) * 180 / pi in [0, 360] (not wrapped), beta the
    polar angle from +z, r = sqrt(x^2 + y^2 + z^2); squares summed in integers."""
    p = xyz.to(torch.int64)
    x, y, z = p.unbind(1)
    xf, yf, zf = x.float(), y.float(), z.float()
    pi = f32(math.pi, xyz.device)
    theta = cuda_scalar_div((_atan2(yf, xf) + pi) * 180.0, math.pi)
    rho = torch.sqrt((x * x + y * y).float())
    beta = cuda_scalar_div(_atan2(rho, zf) * 180.0, math.pi)
    r = torch.sqrt((x * x + y * y + z * z).float())
    return torch.stack([theta, beta, r], dim=1)


def window_indices(offsets: Tensor, window: Tensor) -> Tensor:
    """(N, k) non-negative float32 offsets from the minimum, (k,) float32 window -> (N, k) int64
    trunc(offset / w) with a rounded float32 division (torch_cluster's grid)."""
    return torch.trunc(offsets / window).to(torch.int64)


def spherical_window(size: tuple[float, ...], device: torch.device | None = None) -> Tensor:
    """(k,) float32 window sizes: float32 of the float64 sizes (their ``from_numpy(w).float()``)."""
    return torch.tensor(size, dtype=torch.float64, device=device).float()


def spherical_quantum(size: tuple[float, ...], device: torch.device | None = None) -> Tensor:
    """(k,) float32 bin widths float32(float64 w / 24) (their ``window_size_sphere / 24``)."""
    return torch.tensor(size, dtype=torch.float64, device=device).div(RPE_BINS).float()


def cubic_quantum(window: Tensor) -> Tensor:
    """Cubic bin widths: float32 window / 24 in float32 (their float32 ``window_size / 24``)."""
    return window / RPE_BINS


def rpe_bins(offsets: Tensor, window: Tensor, quantum: Tensor) -> Tensor:
    """(N, k) float32 offsets from the minimum -> (N, k) int64 bins floor((o mod w) / q), the
    exact floor division of float32 values, unclamped (may reach 24 where 24 q < w)."""
    inside = torch.remainder(offsets, window)
    return torch.div(inside, quantum, rounding_mode="floor").to(torch.int64)


def radial_rows(dr: Tensor, step: float = RADIAL_STEP) -> Tensor:
    """float32 Delta r = r_i - r_j (raw radii) -> int64 spherical table row of the r axis, as their
    ``exponential_split`` computes it in float32, clamped to [0, 47]."""
    magnitude = dr.abs()
    ratio = cuda_scalar_div(magnitude + f32(2 * step, dr.device), step)
    octave = torch.floor(cuda_scalar_div(_log(ratio), math.log(2)))
    idx = 2 * octave - 2  # 2n - 2
    upper = (3 * torch.pow(2.0, torch.trunc(idx * 0.5)) - 2) * f32(step, dr.device)
    idx = idx + (upper <= magnitude).float()
    idx = torch.where(dr >= 0, idx, -idx - 1)
    return (idx.to(torch.int64) + RPE_BINS).clamp_(0, SPHERICAL_ROWS - 1)
