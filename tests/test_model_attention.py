"""Local spherical window attention: naive-reference equality, invariances, edge cases (NETWORK.md
3, 13)."""

from __future__ import annotations

import math
from collections import defaultdict

import numpy as np
import pytest
import torch

from helios_lpr.model import attention
from helios_lpr.model.attention import LocalSphericalAttention
from helios_lpr.model.sparse import SparseTensor
from helios_lpr.model.windows import spherical_coords


def lidar_like_points(
    rng: np.random.Generator, n: int, fov_deg: float = 360.0, max_range_m: float = 60.0
) -> np.ndarray:
    """(n, 3) metres: 32 rings at 1.8 m height hitting the ground or azimuth-dependent walls."""
    elevation = np.deg2rad(rng.choice(np.linspace(-22.0, 2.0, 32), n))
    azimuth = np.deg2rad(rng.uniform(-fov_deg / 2, fov_deg / 2, n))
    wall_m = 12.0 + (max_range_m - 12.0) * np.abs(np.sin(2.5 * azimuth + 0.3))
    ground_m = np.where(elevation < 0, 1.8 / np.maximum(-np.sin(elevation), 1e-6), np.inf)
    range_m = np.minimum(ground_m, wall_m) + rng.normal(0.0, 0.05, n)
    return np.stack(
        [
            range_m * np.cos(elevation) * np.cos(azimuth),
            range_m * np.cos(elevation) * np.sin(azimuth),
            range_m * np.sin(elevation),
        ],
        axis=1,
    )


def voxel_coords(points_m: np.ndarray, stride: int, batch: int = 0) -> torch.Tensor:
    """1 m voxels, then floor to multiples of ``stride`` (as the k2 s2 convs do) -> (M, 4) int64."""
    voxels = np.floor(points_m).astype(np.int64)
    coarse = np.unique(np.floor_divide(voxels, stride) * stride, axis=0)
    return torch.from_numpy(np.concatenate([np.full((len(coarse), 1), batch), coarse], axis=1))


def sparse(coords: torch.Tensor, channels: int, stride: int, seed: int = 0) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(coords.shape[0], channels, generator=g)
    return SparseTensor(coords, feats, stride, int(coords[:, 0].max()) + 1)


def randomize_tables(module: torch.nn.Module, seed: int = 1) -> None:
    """Larger RPE tables than the 0.02 init, so the encoding visibly changes the output."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "rpe" in name:
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)


# --- naive reference: per window, per query, straight from NETWORK.md 3 ---------------------------


def _radial_row(dr: float, a: float = 0.0125) -> int:
    x, n = abs(dr) / a, 1
    while not (2**n - 2 <= x < 2 ** (n + 1) - 2):
        n += 1
    k = 2 * n - 2 + int(x >= 3 * 2 ** (n - 1) - 2)
    return min(max(24 + k if dr >= 0 else 23 - k, 0), 47)


def _quant(p: float, w: float) -> int:
    return min(max(math.floor((p % w) / (w / 24)), 0), 23)


def _naive_branch(q, k, v, windows_of, positions, sizes, radial, tables):
    """q, k, v (N, h, d) float64 arrays; windows_of: token -> window key; positions (N, 3)."""
    members = defaultdict(list)
    for i, key in enumerate(windows_of):
        members[key].append(i)
    out = np.zeros_like(v)
    for tokens in members.values():
        for i in tokens:
            scores, values = [], []
            for j in tokens:
                s = (q[i] * k[j]).sum(-1)  # (h,)
                value = v[j].copy()
                if tables is not None:
                    tq, tk, tv = tables
                    for a in range(3):
                        if a == 2 and radial:
                            row = _radial_row(positions[i][2] - positions[j][2])
                        else:
                            row = (
                                _quant(positions[i][a], sizes[a])
                                - _quant(positions[j][a], sizes[a])
                                + 23
                            )
                        s = s + (q[i] * tq[row, a]).sum(-1) + (k[j] * tk[row, a]).sum(-1)
                        if tv is not None:
                            value = value + tv[row, a]
                scores.append(s)
                values.append(value)
            e = np.exp(np.stack(scores) - np.max(scores, axis=0))  # (n_w, h)
            out[i] = (e[:, :, None] * np.stack(values)).sum(0) / e.sum(0)[:, None]
    return out


def naive_attention(module: LocalSphericalAttention, x: SparseTensor) -> torch.Tensor:
    d, hc = module.head_dim, module.cubic_heads
    w_qkv = module.qkv.weight.detach().double()
    qkv = (
        (x.feats.double() @ w_qkv.T + module.qkv.bias.detach().double())
        .reshape(len(x.feats), 3, -1, d)
        .numpy()
    )
    q, k, v = qkv[:, 0] * d**-0.5, qkv[:, 1], qkv[:, 2]
    coords = x.coords.tolist()

    def tables(rpe):
        if rpe is None:
            return None
        return tuple(
            None if t is None else t.detach().double().numpy()
            for t in (rpe.query, rpe.key, rpe.value)
        )

    outputs = []
    if hc:
        w = module.cubic_windows(x.stride).size
        keys = [(c[0], *(math.floor(p / w) for p in c[1:])) for c in coords]
        positions = [[float(p) for p in c[1:]] for c in coords]
        outputs.append(
            _naive_branch(
                q[:, :hc],
                k[:, :hc],
                v[:, :hc],
                keys,
                positions,
                (w, w, w),
                False,
                tables(module.cubic_rpe),
            )
        )
    sw = module.spherical_windows
    sph = spherical_coords(x.coords[:, 1:]).tolist()
    sizes = (sw.theta_deg, sw.beta_deg, sw.r)
    keys = [
        (c[0], *(math.floor(p / s) for p, s in zip(t, sizes, strict=True)))
        for c, t in zip(coords, sph, strict=True)
    ]
    outputs.append(
        _naive_branch(
            q[:, hc:], k[:, hc:], v[:, hc:], keys, sph, sizes, True, tables(module.spherical_rpe)
        )
    )
    out = torch.from_numpy(np.concatenate(outputs, axis=1).reshape(len(x.feats), -1))
    return out @ module.proj.weight.detach().double().T + module.proj.bias.detach().double()


def dense_cluster_coords(rng: np.random.Generator, stride: int, batch: int = 0) -> torch.Tensor:
    """Voxels of a compact blob 10-20 m from the sensor: windows of up to tens of tokens."""
    points = rng.normal([14.0, -3.0, 0.5], [2.0, 1.5, 0.7], size=(250, 3))
    return voxel_coords(points, stride, batch)


CONFIGS = [
    dict(),  # explicit path with Tq, Tk, Tv
    dict(relative_position=False),  # SDPA, boolean key mask
    dict(value_position=False),  # SDPA, float mask = RPE bias
    dict(bucketing="global"),
    dict(mode="full_radius"),
    dict(mode="local", cubic_scale_with_stride=True),
]


CASES = [(config, "pairs") for config in CONFIGS] + [
    (dict(), "projected"),
    (dict(value_position=False), "projected"),
    (dict(bucketing="global"), "projected"),
]


def _case_id(case) -> str:
    config, path = case
    return ",".join(f"{k}={v}" for k, v in config.items()) + f"[{path}]"


@pytest.mark.parametrize("case", CASES, ids=[_case_id(c) for c in CASES])
def test_window_attention_equals_naive_reference(case, rng, monkeypatch):
    """Both RPE paths: pair gathers (small windows) and table projections (large windows)."""
    config, path = case
    threshold = 1 if path == "projected" else 1 << 20
    monkeypatch.setattr(attention, "DIRECT_RPE_MAX_WINDOW", threshold)
    torch.manual_seed(0)
    coords = torch.cat(
        [dense_cluster_coords(rng, 1, 0), voxel_coords(lidar_like_points(rng, 500), 2, 1)]
    )
    x = sparse(coords, 48, 2)  # 3 heads: 1 cubic + 2 spherical
    module = LocalSphericalAttention(48, level=1, **config)
    randomize_tables(module)
    sizes = module.plans(x)[1].window_sizes
    assert int(sizes.max()) >= 3  # buckets of capacity 1, 2 and 4 at least: real attention
    out = module(x)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), naive_attention(module, x), atol=1e-5, rtol=1e-5)


def test_output_permutes_with_the_tokens(rng):
    torch.manual_seed(0)
    coords = torch.cat(
        [dense_cluster_coords(rng, 1, 0), voxel_coords(lidar_like_points(rng, 2000), 2, 1)]
    )
    x = sparse(coords, 64, 2)
    module = LocalSphericalAttention(64, level=0)
    randomize_tables(module)
    perm = torch.from_numpy(rng.permutation(len(coords)))
    shuffled = SparseTensor(coords[perm], x.feats[perm], 2, x.batch_size)
    torch.testing.assert_close(module(shuffled), module(x)[perm], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("stride", "level"), [(2, 0), (4, 1), (8, 2), (16, 3)])
def test_scan_output_is_the_same_alone_or_in_a_batch(stride, level, rng):
    """Fixed window origin: a narrow-FOV scan gets the same windows with or without a wide one
    (with other extents) beside it."""
    torch.manual_seed(0)
    narrow = voxel_coords(lidar_like_points(rng, 3000, fov_deg=70.0), stride, 0)
    wide = voxel_coords(lidar_like_points(rng, 3000) - [40.0, 35.0, 3.0], stride, 0)
    module = LocalSphericalAttention(64, level=level)
    randomize_tables(module)
    alone = sparse(narrow, 64, stride, seed=3)
    other = sparse(wide, 64, stride, seed=4)
    batched = SparseTensor(
        torch.cat([other.coords, alone.coords + torch.tensor([1, 0, 0, 0])]),
        torch.cat([other.feats, alone.feats]),
        stride,
        2,
    )
    out = module(batched)[len(wide) :]
    torch.testing.assert_close(out, module(alone), atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize(
    "config", [dict(), dict(value_position=False), dict(relative_position=False)]
)
def test_one_token_scan_and_singleton_windows_are_finite_with_gradients(config):
    coords = torch.tensor([[0, 16, -32, 0], [1, 48, 16, -16], [1, -64, 0, 16]])
    feats = torch.randn(3, 32, requires_grad=True)
    module = LocalSphericalAttention(32, level=3, **config)  # 2 heads: 1 cubic, 1 spherical
    out = module(SparseTensor(coords, feats, 16, 2))
    assert out.shape == (3, 32) and torch.isfinite(out).all()
    out.square().sum().backward()
    assert torch.isfinite(feats.grad).all() and feats.grad.abs().sum() > 0
    for name, p in module.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    # one token per window: softmax over one key is 1, the output is v + the zero-offset value rows
    if module.spherical_rpe is not None and module.spherical_rpe.value is not None:
        with torch.no_grad():
            v = module.qkv(feats)[:, 64:].reshape(3, 2, 16)
            rpe_c, rpe_s = module.cubic_rpe, module.spherical_rpe
            expected = torch.cat(
                [
                    v[:, :1] + rpe_c.value[23, 0] + rpe_c.value[23, 1] + rpe_c.value[23, 2],
                    v[:, 1:] + rpe_s.value[23, 0] + rpe_s.value[23, 1] + rpe_s.value[24, 2],
                ],
                dim=1,
            ).reshape(3, 32)
            torch.testing.assert_close(out, module.proj(expected), atol=1e-6, rtol=1e-6)


def test_plans_are_cached_per_level_and_rebuilt_for_new_coordinates(rng):
    x = sparse(voxel_coords(lidar_like_points(rng, 2000), 4), 128, 4)
    first = LocalSphericalAttention(128, level=1)
    second = LocalSphericalAttention(128, level=1, relative_position=False)
    first(x)
    cached = dict(x.cache)
    assert len(cached) == 2  # one cubic and one spherical plan
    second(x.replace_feats(x.feats * 2))  # same coords, same cache: reused
    assert all(x.cache[key] is plan for key, plan in cached.items())
    # a stale cache handed over with other coordinates
    other = SparseTensor(x.coords.clone(), x.feats, 4, 1, x.cache)
    first(other)
    assert all(other.cache[key] is not plan for key, plan in cached.items())


def test_window_sizes_follow_the_level_and_mode():
    angles = [LocalSphericalAttention(64, level).spherical_windows for level in range(4)]
    assert [round(w.theta_deg, 6) for w in angles] == [1.8, 2.7, 4.05, 6.075]
    assert all(w.beta_deg == w.theta_deg and w.r == 10.0 for w in angles)
    local = LocalSphericalAttention(64, 3, mode="local").spherical_windows
    assert (local.theta_deg, local.beta_deg, local.r) == (1.8, 1.8, 10.0)
    assert math.isinf(LocalSphericalAttention(64, 2, mode="full_radius").spherical_windows.r)
    default = LocalSphericalAttention(64, 2)
    scaled = LocalSphericalAttention(64, 2, cubic_scale_with_stride=True)
    assert default.cubic_windows(8).size == 4.0 and scaled.cubic_windows(8).size == 16.0
    assert LocalSphericalAttention(256, 1).cubic_heads == 8
    odd = LocalSphericalAttention(48, 0)
    assert (odd.cubic_heads, odd.spherical_heads) == (1, 2)
    with pytest.raises(ValueError, match="multiple of head_dim"):
        LocalSphericalAttention(40, 0)
    with pytest.raises(ValueError, match="mode"):
        LocalSphericalAttention(64, 0, mode="none")


def test_cubic_windows_hold_one_voxel_from_stride_4_unless_scaled(rng):
    """NETWORK.md bug 5: a 4-unit cube at stride >= 4 holds one voxel; scaled windows hold more."""
    x = sparse(voxel_coords(lidar_like_points(rng, 4000), 8), 64, 8)
    cubic, _ = LocalSphericalAttention(64, 2).plans(x)
    assert int(cubic.window_sizes.max()) == 1
    scaled, _ = LocalSphericalAttention(64, 2, cubic_scale_with_stride=True).plans(x)
    assert int(scaled.window_sizes.max()) > 1


def test_outputs_are_fp32_under_autocast(rng):
    x = sparse(voxel_coords(lidar_like_points(rng, 2000), 2), 64, 2)
    module = LocalSphericalAttention(64, 0)
    reference = module(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = module(x)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, reference, atol=0.05, rtol=0.05)  # only qkv ran in bf16


@pytest.mark.gpu
def test_cuda_matches_cpu(rng):
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    torch.manual_seed(0)
    coords = torch.cat(
        [dense_cluster_coords(rng, 1, 0), voxel_coords(lidar_like_points(rng, 3000), 2, 1)]
    )
    x = sparse(coords, 64, 2)
    module = LocalSphericalAttention(64, level=0)
    randomize_tables(module)
    reference = module(x)
    cuda = SparseTensor(x.coords.cuda(), x.feats.cuda(), 2, x.batch_size)
    torch.testing.assert_close(module.cuda()(cuda).cpu(), reference, atol=1e-4, rtol=1e-4)


def test_real_narrow_and_wide_scans_are_batch_independent(real_file):
    """Real Avia (70 deg FOV) and KITTI scans, benchmark preprocessing, stride 2 (L1)."""
    from helios_lpr.io import load_scan
    from helios_lpr.io.preprocess import to_benchmark

    rng = np.random.default_rng(0)
    scans = [
        to_benchmark(load_scan(real_file(name), fmt), rng)[:, :3] * 100.0
        for name, fmt in [("helipr_avia/000000.bin", "avia"), ("kitti/hdl64_000000.bin", "kitti")]
    ]
    torch.manual_seed(0)
    module = LocalSphericalAttention(64, level=0)
    alone = [sparse(voxel_coords(s, 2), 64, 2, seed=i) for i, s in enumerate(scans)]
    outputs = [module(x) for x in alone]
    batched = SparseTensor(
        torch.cat([alone[1].coords + torch.tensor([1, 0, 0, 0]), alone[0].coords]),
        torch.cat([alone[1].feats, alone[0].feats]),
        2,
        2,
    )
    out = module(batched)
    n_kitti = len(alone[1].coords)
    assert all(torch.isfinite(o).all() for o in outputs)
    torch.testing.assert_close(out[n_kitti:], outputs[0], atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(out[:n_kitti], outputs[1], atol=1e-6, rtol=1e-6)
    _, spherical = module.plans(alone[0])
    assert int(spherical.window_sizes.max()) > 1  # real attention on the real scan


def test_singleton_windows_match_the_softmax_over_one_score_values_and_gradients():
    """One-token windows skip forming the scores: the same outputs and the same (exactly zero)
    query, key and table gradients as the softmax over one score."""
    from helios_lpr.model.windows import WindowBucket

    w, h, d, u = 5, 2, 4, 6
    bucket = WindowBucket(torch.zeros(w, 1, dtype=torch.int64), torch.ones(w, 1, dtype=torch.bool),
                          torch.tensor([1, 3, 4]).expand(w, 1, 1, 3))  # fmt: skip
    results = []
    for formula in ("skip", "softmax"):
        q, k, v = (torch.randn(w, h, 1, d, generator=torch.Generator().manual_seed(i))
                   .requires_grad_(True) for i in range(3))  # fmt: skip
        torch.manual_seed(5)
        flat = tuple(torch.randn(u, h, d).requires_grad_(True) for _ in range(3))
        if formula == "skip":
            out = attention._singleton_windows(q, k, v, bucket, flat)
        else:  # the direct formula: softmax over the single score times (v + value rows)
            rows = bucket.rpe[0, 0, 0]
            tq, tk = flat[0][rows].sum(0)[:, None, :], flat[1][rows].sum(0)[:, None, :]
            score = (q * k).sum(-1, keepdim=True) + (q * tq).sum(-1, keepdim=True)
            score = score + (k * tk).sum(-1, keepdim=True)
            out = torch.softmax(score, dim=-1) * (v + flat[2][rows].sum(0)[:, None, :])
        out.square().sum().backward()
        results.append((out.detach(), [t.grad for t in (q, k, v, *flat)]))
    torch.testing.assert_close(results[0][0], results[1][0], rtol=0, atol=0)
    for a, b in zip(results[0][1], results[1][1], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not results[0][1][0].any() and results[0][1][2].any()  # q: zero, v: learns


@pytest.mark.parametrize("isolated", [False, True])
def test_inference_shortcut_for_one_token_windows_equals_the_general_path(rng, isolated):
    # stride 4: the 4 m cubic windows hold one voxel each; isolated voxels (10 deg apart on a
    # 20 m circle) hold one spherical window each too, so both branches take the shortcut
    if isolated:
        azimuth = np.deg2rad(np.arange(0.0, 360.0, 10.0))
        points = np.stack([20 * np.cos(azimuth), 20 * np.sin(azimuth), 0 * azimuth], axis=1)
    else:
        points = rng.normal([14.0, -3.0, 0.5], [2.0, 1.5, 0.7], size=(300, 3))
    x = sparse(voxel_coords(points, 4), 64, 4)
    torch.manual_seed(0)  # the module's initial weights
    module = LocalSphericalAttention(64, level=1)
    randomize_tables(module)
    cubic, spherical = module.plans(x)
    assert cubic.singletons and spherical.singletons == isolated
    with torch.enable_grad():
        general = module(x)  # with gradients on: every branch through window_attention
    with torch.no_grad():
        shortcut = module(x)
    torch.testing.assert_close(shortcut, general.detach(), rtol=1e-6, atol=1e-6)
