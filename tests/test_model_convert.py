"""Converting the authors' checkpoints (minwoo0611/HeLiOS) onto our network, and the
authors-compat inference option. The authors' layout below is written from their model code
(docs/CONVERT_WEIGHTS.md), independently of helios_lpr.model.convert's name rules."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from helios_lpr.model import build_model
from helios_lpr.model.convert import (
    CheckpointMismatch,
    build_target,
    convert_checkpoint,
    convert_state_dict,
    extract_state_dict,
    load_authors_checkpoint,
    me_to_ours_kernel,
)
from helios_lpr.model.quantize import quantize
from helios_lpr.model.sparse import cube_offsets
from helios_lpr.model.windows import (
    CubicWindows,
    SphericalWindows,
    authors_spherical_coords,
    spherical_coords,
)

PRESETS = {"helios": (64, 128), "helios-s": (8, 32)}  # (m, l)


def authors_layout(
    clusters: int, cluster_dim: int, planes=(64, 128, 64, 32), feature: int = 256
) -> dict[str, tuple[int, ...]]:
    """Key -> shape of the authors' HeLiOS state dict (MinkowskiEngine kernels (K, C_in, C_out),
    1x1 kernels (C_in, C_out); MinkowskiBatchNorm wraps BatchNorm1d as `.bn`)."""
    shapes: dict[str, tuple[int, ...]] = {}

    def conv(name: str, k: int, c_in: int, c_out: int) -> None:
        shapes[f"{name}.kernel"] = (k**3, c_in, c_out) if k > 1 else (c_in, c_out)

    def bn(name: str, c: int) -> None:
        for p in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{name}.bn.{p}"] = (c,)
        shapes[f"{name}.bn.num_batches_tracked"] = ()

    def attention(name: str, c: int) -> None:
        heads = c // 16
        cubic, spherical = heads // 2, heads - heads // 2
        shapes.update({f"{name}.qkv.weight": (3 * c, c), f"{name}.qkv.bias": (3 * c,)})
        shapes.update({f"{name}.proj.weight": (c, c), f"{name}.proj.bias": (c,)})
        for kind in ("query", "key", "value"):
            shapes[f"{name}.relative_pos_{kind}_table"] = (47, 3, cubic, 16)
            shapes[f"{name}.relative_pos_{kind}_table_sphere"] = (48, 3, spherical, 16)

    conv("backbone.conv0", 5, 1, planes[0])
    bn("backbone.bn0", planes[0])
    inplanes = planes[0]
    for i, plane in enumerate(planes):
        conv(f"backbone.convs.{i}", 2, inplanes, inplanes)
        bn(f"backbone.bn.{i}", inplanes)
        block = f"backbone.blocks.{i}.0"
        conv(f"{block}.conv1", 3, inplanes, plane)
        bn(f"{block}.norm1", plane)
        conv(f"{block}.conv2", 3, plane, plane)
        bn(f"{block}.norm2", plane)
        if inplanes != plane:
            conv(f"{block}.downsample.0", 1, inplanes, plane)
            bn(f"{block}.downsample.1", plane)
        attention(f"{block}.atten.attn", plane)
        inplanes = plane
    for i, source in enumerate((planes[-1], planes[-2], planes[-3])):
        conv(f"backbone.conv1x1.{i}", 1, source, feature)
    for i in range(2):
        conv(f"backbone.tconvs.{i}", 2, feature, feature)
        attention(f"backbone.attentions.{i}.attn", feature)
    shapes["pooling.p"] = (1,)
    for layer, (c_out, c_in) in (("0", (512, feature)), ("2", (feature, 512))):
        shapes[f"agg.token_features.{layer}.weight"] = (c_out, c_in)
        shapes[f"agg.token_features.{layer}.bias"] = (c_out,)
    for head, out in (("cluster_features", cluster_dim), ("score", clusters)):
        shapes[f"agg.{head}.0.weight"] = (512, feature, 1)
        shapes[f"agg.{head}.0.bias"] = (512,)
        shapes[f"agg.{head}.3.weight"] = (out, 512, 1)
        shapes[f"agg.{head}.3.bias"] = (out,)
    shapes["agg.dust_bin"] = ()
    return shapes


def authors_state(name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """A state dict with exactly the authors' names and shapes, seeded random values."""
    gen = torch.Generator().manual_seed(seed)
    state = {}
    for key, shape in authors_layout(*PRESETS[name]).items():
        if key.endswith("num_batches_tracked"):
            state[key] = torch.tensor(1000, dtype=torch.int64)
        elif key.endswith("running_var"):
            state[key] = 0.5 + torch.rand(shape, generator=gen)
        elif key.endswith(".bn.weight"):
            state[key] = 1.0 + 0.1 * torch.randn(shape, generator=gen)
        elif key == "pooling.p":
            state[key] = torch.tensor([3.0])
        elif key.endswith("kernel"):
            fan_in = shape[1] * shape[0] if len(shape) == 3 else shape[0]
            state[key] = torch.randn(shape, generator=gen) / fan_in**0.5
        else:
            state[key] = 0.05 * torch.randn(shape, generator=gen)
    return state


def small_scans(rng: np.random.Generator, sizes=(400, 250, 500)) -> list[torch.Tensor]:
    """Clouds in /100 units spread over about +-30 m, so every level keeps voxels."""
    scans = []
    for n in sizes:
        xyz = rng.uniform(-0.3, 0.3, size=(n, 3)) * np.array([1.0, 1.0, 0.15])
        scans.append(torch.from_numpy(xyz.astype(np.float32)))
    return scans


@pytest.mark.parametrize("name", ["helios", "helios-s"])
def test_authors_layout_converts_with_no_missing_or_unexpected_keys(name):
    model, _ = build_target(name)
    converted, report = convert_state_dict(authors_state(name), model)
    assert set(converted) == set(model.state_dict())
    assert report.converted == len(model.state_dict())
    token = ["agg.token_features.0.bias", "agg.token_features.0.weight",
             "agg.token_features.2.bias", "agg.token_features.2.weight", "pooling.p"]
    assert report.dropped == ([] if name == "helios" else token)


def test_every_authors_tensor_lands_unchanged_up_to_layout():
    state = authors_state("helios", seed=3)
    model, _ = build_target("helios")
    converted, _ = convert_state_dict(state, model)
    ours = model.state_dict()
    # BatchNorm statistics, attention, SALAD and GeM keep their values
    assert torch.equal(ours["backbone.blocks.1.0.norm2.running_var"],
                       state["backbone.blocks.1.0.norm2.bn.running_var"])
    assert int(ours["backbone.stem.1.num_batches_tracked"]) == 1000
    assert torch.equal(ours["backbone.laterals.1.1.attention.spherical_rpe.value"],
                       state["backbone.attentions.1.attn.relative_pos_value_table_sphere"])
    assert torch.equal(ours["backbone.blocks.3.0.mixer.attention.qkv.weight"],
                       state["backbone.blocks.3.0.atten.attn.qkv.weight"])
    assert torch.equal(ours["aggregator.score.3.weight"], state["agg.score.3.weight"][..., 0])
    assert torch.equal(ours["aggregator.dustbin"], state["agg.dust_bin"])
    assert torch.equal(ours["aggregator.gem.p"], state["pooling.p"])
    # lateral i is the authors' conv1x1[i + 1]; their conv1x1[0] is our top conv
    assert torch.equal(ours["backbone.top.weight"][0], state["backbone.conv1x1.0.kernel"])
    assert torch.equal(ours["backbone.laterals.0.0.weight"][0], state["backbone.conv1x1.1.kernel"])
    assert torch.equal(ours["backbone.laterals.1.0.weight"][0], state["backbone.conv1x1.2.kernel"])


@pytest.mark.parametrize("kernel_size", [2, 3, 5])
def test_kernels_are_permuted_from_x_fastest_to_z_fastest(kernel_size):
    gen = torch.Generator().manual_seed(kernel_size)
    me = torch.randn(kernel_size**3, 2, 3, generator=gen)
    ours = me_to_ours_kernel(me, kernel_size)
    if kernel_size == 2:
        offsets = torch.tensor([[dx, dy, dz] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
        low = 0
    else:
        offsets, low = cube_offsets(kernel_size), -(kernel_size // 2)
    for our_index, (dx, dy, dz) in enumerate((offsets - low).tolist()):
        me_index = dx + kernel_size * dy + kernel_size**2 * dz  # MinkowskiEngine: x fastest
        assert torch.equal(ours[our_index], me[me_index])


def test_mismatch_names_missing_unexpected_and_misshaped_keys():
    state = authors_state("helios-s")
    del state["backbone.blocks.2.0.norm1.bn.running_mean"]
    state["backbone.extra.kernel"] = torch.zeros(3)
    state["agg.score.3.weight"] = torch.zeros(9, 512, 1)
    model, _ = build_target("helios-s")
    with pytest.raises(CheckpointMismatch) as info:
        convert_state_dict(state, model, "checkpoint HeLiOS-S.pth")
    message = str(info.value)
    assert "checkpoint HeLiOS-S.pth" in message
    assert "1 missing: backbone.blocks.2.0.norm1.bn.running_mean" in message
    assert "1 unexpected: backbone.extra.kernel (3,)" in message
    assert "1 mis-shaped: agg.score.3.weight (9, 512, 1)" in message


def test_keep_token_maps_the_authors_token_onto_helios_s():
    model, overrides = build_target("helios-s", keep_token=True)
    _, report = convert_state_dict(authors_state("helios-s"), model)
    assert report.dropped == [] and overrides["token_dim"] == 256
    assert model.descriptor_dim == 256 + 8 * 32


def test_nested_and_dataparallel_checkpoints_are_found(tmp_path):
    state = authors_state("helios-s")
    path = tmp_path / "nested.pth"
    torch.save({"epoch": 80, "model": {f"module.{k}": v for k, v in state.items()}}, path)
    loaded = load_authors_checkpoint(path)
    assert set(loaded) == set(state)
    with pytest.raises(ValueError, match="no state dict found"):
        extract_state_dict({"epoch": 80}, "checkpoint x.pth")


def test_unreadable_checkpoint_error_names_the_file(tmp_path):
    path = tmp_path / "broken.pth"
    path.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="broken.pth"):
        load_authors_checkpoint(path)


def test_converted_descriptors_are_finite_and_batch_independent(rng):
    model, _ = build_target("helios-s")
    convert_state_dict(authors_state("helios-s", seed=1), model)
    model.eval()
    scans = small_scans(rng)
    with torch.no_grad():
        batched = model(scans)
        alone = torch.cat([model([scan]) for scan in scans])
    assert batched.shape == (3, 256)
    assert torch.isfinite(batched).all()
    torch.testing.assert_close(batched, alone, atol=1e-5, rtol=1e-5)


def test_convert_checkpoint_writes_a_checkpoint_load_model_reads(tmp_path, rng):
    from helios_lpr.training.checkpoint import load_model, read_checkpoint

    source = tmp_path / "HeLiOS-S.pth"
    torch.save(authors_state("helios-s", seed=2), source)
    out = tmp_path / "helios_s.safetensors"
    report = convert_checkpoint(source, "helios-s", out)
    assert report.converted > 0 and out.is_file()
    model = load_model(out)
    _, config, state = read_checkpoint(out)
    assert config.model.name == "helios-s"
    assert config.model.overrides == {"authors_compat": True}
    assert state["converted_from"] == "HeLiOS-S.pth" and len(state["sha256"]) == 64
    reference, _ = build_target("helios-s")
    convert_state_dict(authors_state("helios-s", seed=2), reference)
    scans = small_scans(rng, sizes=(300,))
    with torch.no_grad():
        torch.testing.assert_close(model(scans), reference.eval()(scans))


def test_cli_convert_weights_writes_the_file_and_rejects_bad_input(tmp_path):
    from typer.testing import CliRunner

    from helios_lpr.cli import app

    source = tmp_path / "HeLiOS-S.pth"
    torch.save(authors_state("helios-s"), source)
    out = tmp_path / "w.safetensors"
    runner = CliRunner()
    result = runner.invoke(app, ["convert-weights", str(source), "--model", "helios-s",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.is_file()
    result = runner.invoke(app, ["convert-weights", str(source), "--model", "helios",
                                 "--out", str(tmp_path / "x.safetensors")])
    assert result.exit_code == 2
    assert "mis-shaped" in result.output and "agg.score.3.weight" in result.output


# ------------------------------------------------------------------------------------------------
# authors_compat: the authors' window arithmetic for a scan described alone


def _partition(plan) -> set[frozenset[int]]:
    """The windows of a plan as sets of token rows."""
    return {
        frozenset(tokens[valid].tolist())
        for bucket in plan.buckets
        for tokens, valid in zip(bucket.tokens, bucket.valid, strict=True)
    }


def _coords(rng: np.random.Generator, n: int, batch: int = 0, spread: int = 40) -> torch.Tensor:
    xyz = np.unique(rng.integers(-spread, spread, size=(n, 3)), axis=0)
    return torch.from_numpy(np.concatenate([np.full((len(xyz), 1), batch), xyz], axis=1))


def test_authors_cubic_windows_start_at_the_scans_minimum(rng):
    coords = _coords(rng, 300)
    plan = CubicWindows(4.0, authors_compat=True).plan(coords, "pow2")
    low = coords[:, 1:].min(dim=0).values
    naive = torch.div(coords[:, 1:] - low, 4, rounding_mode="floor")  # sptr's grid at batch 1
    expected: dict[tuple, set[int]] = {}
    for row, key in enumerate(map(tuple, naive.tolist())):
        expected.setdefault(key, set()).add(row)
    assert _partition(plan) == {frozenset(g) for g in expected.values()}
    shifted = coords + torch.tensor([0, 1, 2, 3])  # moving the scan moves its windows along
    assert _partition(CubicWindows(4.0, authors_compat=True).plan(shifted, "pow2")) == _partition(
        plan
    )
    assert _partition(CubicWindows(4.0).plan(shifted, "pow2")) != _partition(
        CubicWindows(4.0).plan(coords, "pow2")
    )


def test_authors_windows_of_a_scan_do_not_depend_on_its_batch(rng):
    first, second = _coords(rng, 200), _coords(rng, 250, batch=1, spread=90)
    for windows in (CubicWindows(4.0, authors_compat=True),
                    SphericalWindows(2.7, 2.7, 10.0, authors_compat=True)):
        alone = _partition(windows.plan(first, "pow2"))
        batched = _partition(windows.plan(torch.cat([first, second]), "pow2"))
        assert alone <= batched


def test_authors_theta_is_not_wrapped():
    xyz = torch.tensor([[-5, 0, 0], [5, 0, 0]])
    assert authors_spherical_coords(xyz)[0, 0].item() == 360.0
    assert spherical_coords(xyz)[0, 0].item() == 0.0


def test_authors_compat_changes_the_descriptor_and_keeps_zero_points(rng):
    scans = small_scans(rng, sizes=(400,))
    scans[0][:5] = 0.0
    assert quantize(scans, keep_zero_points=True).coords.shape[0] == (
        quantize(scans).coords.shape[0] + 1
    )
    state = authors_state("helios-s", seed=4)
    compat, _ = build_target("helios-s", authors_compat=True)
    ours = build_model("helios-s")
    convert_state_dict(state, compat)
    convert_state_dict(state, ours)
    with torch.no_grad():
        a, b = compat.eval()(scans), ours.eval()(scans)
    assert torch.isfinite(a).all() and not torch.allclose(a, b, atol=1e-4)


# ------------------------------------------------------------------------------------------------
# MinkowskiEngine's kernel semantics without MinkowskiEngine: its kernel_region.hpp reads kernel
# index n as offsets (n % k, n // k % k, n // k^2) (x fastest), centred for odd k, 0..k-1 times the
# tensor stride for even k. A dense conv3d with the kernel laid out that way is the oracle.


def _me_dense_weight(kernel: torch.Tensor, k: int, transposed: bool = False) -> torch.Tensor:
    """(K, C_in, C_out) ME kernel -> conv3d (C_out, C_in, k, k, k) / conv_transpose3d (C_in, C_out,
    k, k, k) weight, axis order (x, y, z)."""
    dense = kernel.reshape(k, k, k, *kernel.shape[1:])  # (iz, iy, ix, C_in, C_out)
    dense = dense.permute(2, 1, 0, 3, 4)  # (ix, iy, iz, C_in, C_out)
    order = (3, 4, 0, 1, 2) if transposed else (4, 3, 0, 1, 2)
    return dense.permute(*order).contiguous()


def _grid_voxels(rng: np.random.Generator, size: int = 10, n: int = 300) -> torch.Tensor:
    xyz = np.unique(rng.integers(0, size, size=(n, 3)), axis=0)
    return torch.from_numpy(np.concatenate([np.zeros((len(xyz), 1), int), xyz], axis=1))


def _dense(coords: torch.Tensor, feats: torch.Tensor, size: int, stride: int = 1) -> torch.Tensor:
    grid = torch.zeros(1, feats.shape[1], size, size, size)
    c = coords[:, 1:] // stride
    grid[0, :, c[:, 0], c[:, 1], c[:, 2]] = feats.t()
    return grid


@pytest.mark.parametrize("kernel_size", [3, 5])
def test_submanifold_conv_with_converted_kernel_equals_me_semantics(rng, kernel_size):
    import torch.nn.functional as F

    from helios_lpr.model.sparse import SparseConv, SparseTensor

    coords = _grid_voxels(rng)
    feats = torch.from_numpy(rng.standard_normal((coords.shape[0], 3)).astype(np.float32))
    me_kernel = torch.from_numpy(rng.standard_normal((kernel_size**3, 3, 4)).astype(np.float32))
    conv = SparseConv(3, 4, kernel_size)
    with torch.no_grad():
        conv.weight.copy_(me_to_ours_kernel(me_kernel, kernel_size))
        got = conv(SparseTensor(coords, feats, 1, 1)).feats
        dense = F.conv3d(
            _dense(coords, feats, 10), _me_dense_weight(me_kernel, kernel_size),
            padding=kernel_size // 2,
        )
    c = coords[:, 1:]
    torch.testing.assert_close(got, dense[0, :, c[:, 0], c[:, 1], c[:, 2]].t())


def test_strided_and_transposed_conv_with_converted_kernels_equal_me_semantics(rng):
    import torch.nn.functional as F

    from helios_lpr.model.sparse import SparseConv, SparseConvTranspose, SparseTensor

    coords = _grid_voxels(rng)
    feats = torch.from_numpy(rng.standard_normal((coords.shape[0], 3)).astype(np.float32))
    down_kernel = torch.from_numpy(rng.standard_normal((8, 3, 4)).astype(np.float32))
    up_kernel = torch.from_numpy(rng.standard_normal((8, 4, 2)).astype(np.float32))
    down, up = SparseConv(3, 4, 2, 2), SparseConvTranspose(4, 2)
    with torch.no_grad():
        down.weight.copy_(me_to_ours_kernel(down_kernel, 2))
        up.weight.copy_(me_to_ours_kernel(up_kernel, 2))
        fine = SparseTensor(coords, feats, 1, 1)
        coarse = down(fine)
        dense_in = _dense(coords, feats, 10)
        dense_coarse = F.conv3d(dense_in, _me_dense_weight(down_kernel, 2), stride=2)
        p = coarse.coords[:, 1:] // 2
        torch.testing.assert_close(coarse.feats, dense_coarse[0, :, p[:, 0], p[:, 1], p[:, 2]].t())
        dense_fine = F.conv_transpose3d(
            _dense(coarse.coords, coarse.feats, 5, stride=2),
            _me_dense_weight(up_kernel, 2, transposed=True),
            stride=2,
        )
        c = coords[:, 1:]
        torch.testing.assert_close(
            up(coarse, fine).feats, dense_fine[0, :, c[:, 0], c[:, 1], c[:, 2]].t()
        )


def _authors_salad_alone(salad, feats: torch.Tensor) -> torch.Tensor:
    """The authors' SALAD for one scan without a token (NETWORK.md 4): heads on the n columns,
    zero-padded to m columns when n < m, log-domain Sinkhorn with log(n - m) for the dustbin."""
    m = salad.clusters
    f, p = salad.cluster_features(feats).t(), salad.score(feats).t()  # (l, n), (m, n)
    if f.shape[1] < m:
        f = torch.nn.functional.pad(f, (0, m - f.shape[1]))
        p = torch.nn.functional.pad(p, (0, m - p.shape[1]))
    n = p.shape[1]
    z = torch.cat([p, salad.dustbin.expand(1, n)])  # (m + 1, n)
    norm = -torch.log(torch.tensor(float(m + n)))
    log_mu = torch.cat([norm.expand(m), (torch.log(torch.tensor(float(n - m))) + norm)[None]])
    log_nu = norm.expand(n)
    u, v = torch.zeros(m + 1), torch.zeros(n)
    for _ in range(10):
        u = log_mu - torch.logsumexp(z + v[None, :], dim=1)
        v = log_nu - torch.logsumexp(z + u[:, None], dim=0)
    plan = (z + u[:, None] + v[None, :] - norm).exp()[:m]  # (m, n)
    clusters = torch.nn.functional.normalize(f @ plan.t(), dim=0)  # (l, m), each cluster unit
    return torch.nn.functional.normalize(clusters.reshape(-1), dim=0)


@pytest.mark.parametrize("voxels", [3, 8, 40])
def test_authors_compat_salad_pads_small_scans_as_the_authors_do(voxels):
    from helios_lpr.model.aggregation import SALAD

    gen = torch.Generator().manual_seed(voxels)
    compat = SALAD(256, 8, 32, token_dim=0, authors_compat=True).eval()
    ours = SALAD(256, 8, 32, token_dim=0).eval()
    ours.load_state_dict(compat.state_dict())
    small = torch.randn(voxels, 256, generator=gen)
    large = torch.randn(60, 256, generator=gen)
    with torch.no_grad():
        expected = _authors_salad_alone(compat, small)
        batch = torch.cat([torch.zeros(voxels), torch.ones(60)]).long()
        got = compat(torch.cat([small, large]), batch, 2)
        default = ours(small, torch.zeros(voxels, dtype=torch.long), 1)[0]
    torch.testing.assert_close(got[0], expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got[1], _authors_salad_alone(compat, large), atol=1e-5, rtol=1e-5)
    assert torch.allclose(default, expected, atol=1e-5) == (voxels > 8)


# ------------------------------------------------------------------------------------------------
# convert-weights refuses bad inputs with one line naming the file, exit 2, nothing written


def _bad_pth(kind: str, path):
    """Write an authors'-layout checkpoint spoiled in one way (or another kind of file)."""
    state = authors_state("helios-s", seed=8)
    weight = "backbone.blocks.0.0.conv1.kernel"
    if kind == "text":
        path.write_text("epoch 80\nthis is no checkpoint\n")
        return
    if kind == "safetensors":
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in state.items()}, str(path))
        return
    if kind in ("nan", "inf", "huge"):
        value = {"nan": float("nan"), "inf": float("inf"), "huge": 1e38}[kind]
        state[weight] = state[weight].clone()
        state[weight][3, 1, 2] = value
    elif kind == "int64":
        state[weight] = torch.ones(state[weight].shape, dtype=torch.int64)
    elif kind == "complex":
        state[weight] = state[weight].to(torch.complex64)
    elif kind == "meta":
        state[weight] = torch.empty(state[weight].shape, device="meta")
    elif kind == "sparse":
        state[weight] = state[weight].to_sparse()
    torch.save(state, path)


BAD_KINDS = ["nan", "inf", "huge", "int64", "complex", "text", "meta", "sparse", "safetensors"]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_convert_weights_refuses_a_bad_file_in_one_line_and_writes_nothing(tmp_path, kind):
    from typer.testing import CliRunner

    from helios_lpr.cli import app

    source = tmp_path / f"bad-{kind}.pth"
    _bad_pth(kind, source)
    out = tmp_path / "w.safetensors"
    result = CliRunner().invoke(app, ["convert-weights", str(source), "--model", "helios-s",
                                      "--out", str(out)])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and str(source) in lines[0], result.output
    assert "Traceback" not in result.output
    assert not out.exists() and list(tmp_path.iterdir()) == [source]


def test_float64_and_int32_tensors_of_the_right_kind_still_convert():
    state = authors_state("helios-s", seed=9)
    state["backbone.conv0.kernel"] = state["backbone.conv0.kernel"].double()
    state["backbone.bn0.bn.num_batches_tracked"] = torch.tensor(7, dtype=torch.int32)
    model, _ = build_target("helios-s")
    converted, _ = convert_state_dict(state, model)
    assert converted["backbone.stem.0.weight"].dtype == torch.float32
    assert converted["backbone.stem.1.num_batches_tracked"].dtype == torch.int64


def test_converting_loading_and_serving_never_import_the_training_package(tmp_path):
    import subprocess
    import sys

    source = tmp_path / "HeLiOS-S.pth"
    torch.save(authors_state("helios-s", seed=10), source)
    script = f"""
import sys
from helios_lpr.model.convert import convert_checkpoint
from helios_lpr.model.checkpoint import load_model, export_weights
from helios_lpr.model import build_model
from helios_lpr.places.methods import load_method
out = {str(tmp_path / "c.safetensors")!r}
convert_checkpoint({str(source)!r}, "helios-s", out)
load_model(out)
build_model("helios-s", weights=export_weights(out, {str(tmp_path / "w.safetensors")!r}))
load_method("helios-s", out)
print(sorted(m for m in sys.modules if m.startswith("helios_lpr.training")))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"


def test_old_checkpoint_import_paths_still_work():
    from helios_lpr.model import checkpoint
    from helios_lpr.training import checkpoint as old
    from helios_lpr.training import export as old_export

    assert old.load_model is checkpoint.load_model
    assert old.save_checkpoint is checkpoint.save_checkpoint
    assert old_export.export_weights is checkpoint.export_weights
    assert callable(old.restore_training)
