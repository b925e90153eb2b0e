"""authors_compat reproduces the authors' attention function, float32 bin arithmetic included.

The re-statement below follows their code (minwoo0611/HeLiOS ``models/layers/transformer.py``:
``cart2sphere``, ``exponential_split``, ``SparseMultiheadSASphereConcat.forward``; sptr's
``get_indices_params`` with torch_cluster's grid and ``sparse_self_attention``, on CUDA with
PyTorch 1.13) as a list of query-key pairs per window, step for step, written apart from
helios_lpr.model.windows / sptr_arithmetic. Its assumptions about CUDA: a tensor divided by a
Python number is a product with the float32 reciprocal; atan2 and log are correctly rounded.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from _model_helpers import real_benchmark_scans
from helios_lpr.model import sptr_arithmetic as sptr
from helios_lpr.model.attention import LocalSphericalAttention
from helios_lpr.model.convert import build_target, convert_state_dict
from helios_lpr.model.quantize import quantize
from helios_lpr.model.windows import CubicWindows, SphericalWindows

F32 = np.float32


def _div_by_number(t: torch.Tensor, number: float) -> torch.Tensor:
    """CUDA's tensor / Python number: times float32(1 / float32(number))."""
    return t * torch.tensor(F32(1.0) / F32(number))


def _cart2sphere(xyz: torch.Tensor) -> torch.Tensor:
    x, y, z = xyz[:, 0].long(), xyz[:, 1].long(), xyz[:, 2].long()
    atan2 = lambda a, b: torch.atan2(a.double(), b.double()).float()  # noqa: E731
    theta = _div_by_number((atan2(y.float(), x.float()) + F32(np.pi)) * 180, np.pi)
    beta = _div_by_number(atan2(torch.sqrt((x**2 + y**2).float()), z.float()) * 180, np.pi)
    r = torch.sqrt((x**2 + y**2 + z**2).float())
    return torch.stack([theta, beta, r], -1)


def _exponential_split(r: torch.Tensor, i: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    a = 0.05 * 0.25
    rel = r[i] - r[j]
    mag = rel.abs()
    flag = (rel >= 0).float()
    idx = 2 * torch.floor(_div_by_number(torch.log(_div_by_number(mag + F32(2 * a), a).double())
                                         .float(), np.log(2))) - 2
    idx = idx + ((3 * (2 ** torch.div(idx, 2, rounding_mode="trunc")) - 2) * F32(a) <= mag).float()
    idx = idx * (2 * flag - 1) + (flag - 1)
    return idx.long() + 24


def _grid(pos: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """torch_cluster grid at batch 1: cell id of trunc((p - min) / size), then unique inverse."""
    offset = pos - pos.min(0).values
    if offset.is_floating_point():
        cell = (offset / size).to(torch.int64)
    else:  # their cubic coordinates and window are int32: C integer division
        cell = torch.div(offset, size, rounding_mode="trunc").to(torch.int64)
    return torch.unique(cell, dim=0, return_inverse=True)[1]


def _pairs(window: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """All (query, key) pairs of tokens sharing a window, sorted by query."""
    same = window[:, None] == window[None, :]
    i, j = same.nonzero(as_tuple=True)
    return i, j


def _sparse_self_attention(q, k, v, xyz, window, window_size, quant_size, tables, split):
    """One branch: (N, h, d) q (scaled), k, v; xyz (N, 3) float32 -> (N, h, d)."""
    i, j = _pairs(window)
    length = tables[0].shape[0] // 2 + (tables[0].shape[0] % 2)  # 24 for 47 or 48 rows
    quant = torch.remainder(xyz - xyz.min(0).values, window_size)
    quant = torch.div(quant, quant_size, rounding_mode="floor")
    rel = quant[i] - quant[j] + length - 1  # (M, 3) float
    if split:
        rel = rel.clone()
        rel[:, 2] = _exponential_split(xyz[:, 2], i, j).float()
        rel = torch.clamp(rel, 0, 2 * length - 1)
    rel = rel.int().long()
    tq, tk, tv = (sum(t[rel[:, a], a] for a in range(3)) for t in tables)  # (M, h, d)
    score = (q[i] * k[j]).sum(-1) + (q[i] * tq).sum(-1) + (k[j] * tk).sum(-1)  # (M, h)
    top = torch.full((q.shape[0], q.shape[1]), -math.inf)
    top = top.scatter_reduce(0, i[:, None].expand_as(score), score, "amax")
    e = (score - top[i]).exp()
    p = e / torch.zeros_like(top).index_add(0, i, e)[i]
    return torch.zeros_like(q).index_add(0, i, p[..., None] * (v[j] + tv))


def authors_attention(module: LocalSphericalAttention, feats: torch.Tensor, coords: torch.Tensor,
                      level: int) -> torch.Tensor:
    """SparseMultiheadSASphereConcat.forward on one scan with ``module``'s parameters."""
    n, c = feats.shape
    heads, h1 = c // 16, (c // 16) // 2
    qkv = F.linear(feats, module.qkv.weight, module.qkv.bias).reshape(n, 3, heads, 16)
    q, k, v = qkv[:, 0] * 16**-0.5, qkv[:, 1], qkv[:, 2]
    xyz = coords[:, 1:].to(torch.int32)
    sphere = _cart2sphere(xyz)
    ws_sphere = np.array([1.8, 1.8, 10.0]) * np.array([1.5**level, 1.5**level, 1])  # float64
    ws_cubic = np.array([4.0, 4.0, 4.0]).astype(np.float32)
    out = []
    if h1:
        window = _grid(xyz, torch.from_numpy(ws_cubic).to(torch.int32))
        rpe = module.cubic_rpe
        out.append(_sparse_self_attention(
            q[:, :h1], k[:, :h1], v[:, :h1], xyz.float(), window,
            torch.from_numpy(ws_cubic).float(), torch.from_numpy(ws_cubic / 24).float(),
            (rpe.query, rpe.key, rpe.value), split=False))
    window = _grid(sphere, torch.from_numpy(ws_sphere).float())
    rpe = module.spherical_rpe
    out.append(_sparse_self_attention(
        q[:, h1:], k[:, h1:], v[:, h1:], sphere, window,
        torch.from_numpy(ws_sphere).float(), torch.from_numpy(ws_sphere / 24).float(),
        (rpe.query, rpe.key, rpe.value), split=True))
    return F.linear(torch.cat(out, 1).reshape(n, c), module.proj.weight, module.proj.bias)


def _exact_floor(a: np.float32, b: np.float32) -> int:
    return math.floor(Fraction(float(a)) / Fraction(float(b)))


# ------------------------------------------------------------------------------------------------
# bins and windows on their edges


def test_cubic_integer_offsets_fall_in_bins_0_5_11_17():
    window = torch.full((3,), 4.0)
    offsets = torch.arange(8.0)[:, None].expand(8, 3).contiguous()
    bins = sptr.rpe_bins(offsets, window, sptr.cubic_quantum(window))[:, 0]
    assert bins.tolist() == [0, 5, 11, 17, 0, 5, 11, 17]


def test_stride_2_cubic_pairs_use_rows_12_and_34():
    # two voxels 2 units apart inside one 4-unit window, the scan's minimum at the first
    coords = torch.tensor([[0, 10, 20, 30], [0, 12, 20, 30]])
    windows = CubicWindows(4.0, authors_compat=True)
    plan = windows.plan(coords, "pow2")
    windows.add_rpe(plan)
    (bucket,) = plan.buckets
    rows = plan.rpe_rows[bucket.rpe] if plan.rpe_rows is not None else bucket.rpe
    per_axis = rows[0] - torch.arange(3) * 47  # (S, S, 3) rows of each axis
    assert per_axis[0, 1].tolist() == [12, 23, 23] and per_axis[1, 0].tolist() == [34, 23, 23]
    clean = CubicWindows(4.0)
    plan = clean.plan(coords - torch.tensor([0, 10, 20, 30]), "pow2")
    clean.add_rpe(plan)
    rows = plan.rpe_rows[plan.buckets[0].rpe]
    assert (rows[0] - torch.arange(3) * 47)[0, 1].tolist() == [11, 23, 23]


@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_spherical_quanta_are_float32_of_the_float64_quotient(level):
    w = 1.8 * 1.5**level
    quantum = sptr.spherical_quantum((w, w))
    assert quantum[0].item() == F32(w / 24)
    one_ulp_off = F32(w / 24) != F32(w) / F32(24)
    assert one_ulp_off == (level in (0, 1, 3))


@pytest.mark.parametrize("level", [0, 1, 3])
def test_angular_offsets_on_bin_edges_bin_by_the_exact_floor(level):
    w = 1.8 * 1.5**level
    window, quantum = sptr.spherical_window((w,)), sptr.spherical_quantum((w,))
    q = F32(quantum.item())
    # the float32 multiples k q and their float32 neighbours: on and next to every bin edge
    edges = np.array([F32(kk) * q for kk in range(25)], dtype=F32)
    offsets = np.concatenate([edges, np.nextafter(edges, F32(0)), np.nextafter(edges, F32(9))])
    offsets = offsets[(offsets >= 0) & (offsets < F32(window.item()))]
    got = sptr.rpe_bins(torch.from_numpy(offsets)[:, None], window, quantum)[:, 0]
    assert got.tolist() == [_exact_floor(o, q) for o in offsets]
    # the old quantum float32(w) / 24 bins some of these edges differently
    old = torch.floor(torch.from_numpy(offsets) / (window / 24)).long()
    assert (old != got).any()


def test_an_offset_of_exactly_one_window_starts_the_next_window_at_bin_0():
    window = sptr.spherical_window((2.7, 2.7, 10.0))
    offsets = window[None, :].clone()
    assert sptr.window_indices(offsets, window).tolist() == [[1, 1, 1]]
    bins = sptr.rpe_bins(offsets, window, sptr.spherical_quantum((2.7, 2.7, 10.0)))
    assert bins.tolist() == [[0, 0, 0]]


def test_radial_rows_match_the_worked_values_and_octave_edges():
    a = F32(0.0125)
    dr = torch.tensor([0.0, 1.0, 10.0, -1.0, -10.0], dtype=torch.float32)
    assert sptr.radial_rows(dr).tolist() == [24, 34, 41, 13, 6]
    # |dr| just below / at the octave and half-octave edges (2^n - 2) a, (3 2^(n-1) - 2) a
    edges = [F32(m) * a for m in (1, 2, 4, 6, 10, 14, 30)]
    below = [np.nextafter(e, F32(0)) for e in edges]
    values = torch.tensor(np.array(edges + below, dtype=F32))
    i = torch.arange(values.shape[0])
    reference = _exponential_split(torch.cat([values, torch.zeros(1)]), i,
                                   torch.full_like(i, values.shape[0]))
    assert sptr.radial_rows(values).tolist() == reference.clamp(0, 47).tolist()
    assert sptr.radial_rows(-values).tolist() == _exponential_split(
        torch.cat([torch.zeros(1), values]), torch.zeros_like(i), i + 1).clamp(0, 47).tolist()


def test_theta_on_the_negative_x_axis_is_360_not_0():
    sph = sptr.spherical_coords(torch.tensor([[-5, 0, 0], [5, 0, 0], [0, 7, 0]]))
    assert sph[:, 0].tolist() == _cart2sphere(torch.tensor([[-5, 0, 0], [5, 0, 0], [0, 7, 0]]))[
        :, 0].tolist()
    assert sph[0, 0].item() == pytest.approx(360.0, abs=1e-4) and sph[1, 0].item() == 180.0


# ------------------------------------------------------------------------------------------------
# the whole attention function: re-statement against our module


def _axis_voxels(rng: np.random.Generator, stride: int) -> torch.Tensor:
    """Voxels on the axes and diagonals (theta, beta on window edges) plus random ones."""
    line = np.arange(-20, 21) * stride
    zero = np.zeros_like(line)
    special = np.concatenate([np.stack(c, 1) for c in (
        (line, zero, zero), (zero, line, zero), (zero, zero, line), (line, line, zero),
        (line, -line, line))])
    random = rng.integers(-40, 40, size=(600, 3)) * stride
    xyz = np.unique(np.concatenate([special, random]), axis=0)
    return torch.from_numpy(np.concatenate([np.zeros((len(xyz), 1), int), xyz], 1))


def _module(channels: int, level: int, seed: int) -> LocalSphericalAttention:
    torch.manual_seed(seed)
    module = LocalSphericalAttention(channels, level, authors_compat=True)
    with torch.no_grad():  # RPE tables as large as the features, so a wrong row shows
        for table in (*module.cubic_rpe.parameters(), *module.spherical_rpe.parameters()):
            table.normal_(0, 0.5)
    return module.eval()


def _relative_error(ours: torch.Tensor, theirs: torch.Tensor) -> float:
    return ((ours - theirs).abs().max() / theirs.abs().max()).item()


@pytest.mark.parametrize(("channels", "level"), [(64, 0), (128, 1), (64, 2), (32, 3), (256, 1)])
def test_attention_equals_the_restated_authors_function_on_edge_voxels(rng, channels, level):
    from helios_lpr.model.sparse import SparseTensor

    coords = _axis_voxels(rng, 2**(level + 1))
    gen = torch.Generator().manual_seed(level)
    feats = torch.randn(coords.shape[0], channels, generator=gen)
    module = _module(channels, level, seed=level)
    with torch.no_grad():
        ours = module(SparseTensor(coords, feats, 2**(level + 1), 1))
        theirs = authors_attention(module, feats, coords, level)
    assert _relative_error(ours, theirs) < 1e-5


def _attention_modules(model) -> list[LocalSphericalAttention]:
    return [m for m in model.modules() if isinstance(m, LocalSphericalAttention)]


@pytest.mark.parametrize("name", ["helios", "helios-s"])
def test_converted_network_equals_the_restated_authors_attention_on_real_scans(real_file, name):
    import test_model_convert as layout

    scans = real_benchmark_scans(real_file)
    model, _ = build_target(name)
    convert_state_dict(layout.authors_state(name, seed=7), model)
    model.eval()
    modules = _attention_modules(model)
    assert len(modules) == 6
    errors: list[float] = []

    def restated(module):
        def forward(x):
            ours = LocalSphericalAttention.forward(module, x)
            theirs = authors_attention(module, x.feats, x.coords, module.level)
            errors.append(_relative_error(ours, theirs))
            return theirs
        return forward

    for scan in scans:
        with torch.no_grad():
            ours = model([scan])
            for module in modules:
                module.forward = restated(module)
            theirs = model([scan])
            for module in modules:
                del module.forward
        cosine = F.cosine_similarity(ours, theirs).item()
        assert cosine >= 0.999999, cosine
    assert len(errors) == 6 * len(scans)
    assert max(errors) < 1e-5, errors


def test_authors_windows_quantise_the_real_scans_with_zero_points_kept(real_file):
    scans = real_benchmark_scans(real_file)
    voxels = quantize(scans[:1], keep_zero_points=True)
    plan = SphericalWindows(1.8, 1.8, 10.0, authors_compat=True).plan(voxels.coords, "pow2")
    assert int(plan.window_sizes.sum()) == voxels.coords.shape[0]
