"""Sparse convolutions against dense conv3d, kernel maps, quantisation, both algorithms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from helios_lpr.model.quantize import quantize
from helios_lpr.model.sparse import (
    SparseConv,
    SparseConvTranspose,
    SparseECA,
    SparseTensor,
    apply_kernel_map,
    coords_to_keys,
    cube_offsets,
    down_map,
    keys_to_coords,
    segment_mean,
    sorted_unique,
    submanifold_map,
)

GRID = 8  # dense test grid edge (voxels)


def _random_sparse(
    gen: torch.Generator, n: int, channels: int, batch_size: int = 2, low: int = -4, stride: int = 1
) -> SparseTensor:
    """Unique random voxels in [low, low + GRID)^3 (multiples of stride) for each scan."""
    cells = GRID // stride
    flat = torch.randperm(batch_size * cells**3, generator=gen)[:n]
    b, rest = flat // cells**3, flat % cells**3
    xyz = (
        torch.stack([rest // cells**2, (rest // cells) % cells, rest % cells], dim=1) * stride + low
    )
    coords = keys_to_coords(torch.sort(coords_to_keys(torch.cat([b[:, None], xyz], dim=1))).values)
    feats = torch.randn(coords.shape[0], channels, generator=gen, dtype=torch.float64)
    return SparseTensor(coords, feats, stride=stride, batch_size=batch_size)


def _to_dense(x: SparseTensor, low: int, size: int = GRID) -> torch.Tensor:
    """(B, C, X, Y, Z) float64 grid with voxel (x, y, z) at index (x - low) / stride."""
    dense = torch.zeros(x.batch_size, x.feats.shape[1], size, size, size, dtype=x.feats.dtype)
    idx = (x.coords[:, 1:] - low) // x.stride
    dense[x.coords[:, 0], :, idx[:, 0], idx[:, 1], idx[:, 2]] = x.feats
    return dense


def _dense_at(dense: torch.Tensor, x: SparseTensor, low: int, stride: int) -> torch.Tensor:
    idx = (x.coords[:, 1:] - low) // stride
    return dense[x.coords[:, 0], :, idx[:, 0], idx[:, 1], idx[:, 2]]


def _conv3d_weight(conv: SparseConv | SparseConvTranspose, k: int) -> torch.Tensor:
    """(K, C_in, C_out) sparse weight -> (C_out, C_in, k, k, k) dense weight (offsets x-major)."""
    w = conv.weight.detach()
    return w.permute(2, 1, 0).reshape(w.shape[2], w.shape[1], k, k, k)


def test_keys_round_trip_and_sort_by_batch_then_xyz():
    coords = torch.tensor([[1, -3, 2, 0], [0, 5, -7, 9], [0, -5, 0, 0], [1, -3, 1, 100]])
    keys = coords_to_keys(coords)
    assert torch.equal(keys_to_coords(keys), coords)
    order = torch.argsort(keys)
    assert order.tolist() == [2, 1, 3, 0]


def test_keys_reject_out_of_range_coordinates():
    with pytest.raises(ValueError, match="out of range"):
        coords_to_keys(torch.tensor([[0, 40000, 0, 0]]))


@pytest.mark.parametrize("algorithm", ["gemm", "grouped", "auto", "naive"])
@pytest.mark.parametrize("kernel_size", [3, 5])
def test_submanifold_conv_equals_masked_dense_conv3d(algorithm, kernel_size):
    gen = torch.Generator().manual_seed(kernel_size)
    x = _random_sparse(gen, n=150, channels=3)
    conv = SparseConv(3, 5, kernel_size).double()
    conv.algorithm = algorithm
    out = conv(x)
    assert torch.equal(out.coords, x.coords) and out.stride == 1
    dense = F.conv3d(_to_dense(x, -4), _conv3d_weight(conv, kernel_size), padding=kernel_size // 2)
    torch.testing.assert_close(out.feats, _dense_at(dense, x, -4, 1), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("algorithm", ["gemm", "grouped", "auto", "naive"])
@pytest.mark.parametrize("stride", [1, 2])
def test_strided_conv_equals_dense_conv3d_k2_s2(algorithm, stride):
    # low = -4 is a multiple of 2 x stride, so the dense grid is aligned with the parents at 0.
    gen = torch.Generator().manual_seed(10 + stride)
    x = _random_sparse(gen, n=120 // stride**2, channels=4, stride=stride)
    conv = SparseConv(4, 6, kernel_size=2, stride=2).double()
    conv.algorithm = algorithm
    out = conv(x)
    assert out.stride == 2 * stride
    assert bool((out.coords[:, 1:] % (2 * stride) == 0).all())
    dense = F.conv3d(_to_dense(x, -4, GRID // stride), _conv3d_weight(conv, 2), stride=2)
    # Every parent occupied in the sparse output is a non-empty 2x2x2 block of the dense grid and
    # v.v.
    occupied = F.max_pool3d(_to_dense(x, -4, GRID // stride).abs().sum(1, keepdim=True), 2) > 0
    assert int(occupied.sum()) == out.coords.shape[0]
    torch.testing.assert_close(
        out.feats, _dense_at(dense, out, -4, 2 * stride), rtol=1e-10, atol=1e-10
    )


def test_parent_of_negative_coordinate_uses_floor():
    x = SparseTensor(torch.tensor([[0, -1, -3, 2], [0, -2, -4, 3]]), torch.ones(2, 1), 1, 1)
    dmap = down_map(x)
    assert dmap.parent_coords.tolist() == [[0, -2, -4, 2]]
    assert dmap.child_offset.tolist() == [4 + 2 + 0, 0 + 0 + 1]


@pytest.mark.parametrize("algorithm", ["gemm", "grouped", "auto", "naive"])
def test_transposed_conv_equals_dense_conv_transpose3d_on_existing_voxels(algorithm):
    gen = torch.Generator().manual_seed(3)
    fine = _random_sparse(gen, n=140, channels=4)
    coarse = SparseConv(4, 3, 2, 2).double()(fine)
    tconv = SparseConvTranspose(3, 5).double()
    tconv.algorithm = algorithm
    out = tconv(coarse, fine)
    assert torch.equal(out.coords, fine.coords) and out.stride == 1
    w = tconv.weight.detach().permute(1, 2, 0).reshape(3, 5, 2, 2, 2)  # (C_in, C_out, 2, 2, 2)
    dense = F.conv_transpose3d(_to_dense(coarse, -4, GRID // 2), w, stride=2)
    torch.testing.assert_close(out.feats, _dense_at(dense, fine, -4, 1), rtol=1e-10, atol=1e-10)


def test_gemm_and_naive_agree_in_forward_and_backward():
    gen = torch.Generator().manual_seed(4)
    x = _random_sparse(gen, n=200, channels=6)
    grads = {}
    for algorithm in ("gemm", "grouped", "naive"):
        torch.manual_seed(0)
        conv = SparseConv(6, 7, 3).double()
        conv.algorithm = algorithm
        feats = x.feats.clone().requires_grad_(True)
        out = conv(x.replace_feats(feats))
        (out.feats * torch.arange(7, dtype=torch.float64)).sum().backward()
        grads[algorithm] = (out.feats.detach(), feats.grad, conv.weight.grad)
    for fast in ("gemm", "grouped"):
        for a, b in zip(grads[fast], grads["naive"], strict=True):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("algorithm", ["gemm", "grouped"])
def test_custom_autograd_conv_passes_gradcheck(algorithm):
    gen = torch.Generator().manual_seed(5)
    x = _random_sparse(gen, n=25, channels=2)
    conv = SparseConv(2, 2, 3).double()
    feats = x.feats.clone().requires_grad_(True)

    def f(feats, weight):
        return apply_kernel_map(feats, weight, submanifold_map(x, 3), algorithm)

    assert torch.autograd.gradcheck(f, (feats, conv.weight))


def test_submanifold_pairs_apply_the_centre_offset_as_one_dense_product():
    from helios_lpr.model.sparse import _pairs

    gen = torch.Generator().manual_seed(15)
    x = _random_sparse(gen, n=60, channels=3)
    nbr = submanifold_map(x, 3)
    pairs = _pairs(nbr, x.coords.shape[0], identity=13)
    full = _pairs(nbr, x.coords.shape[0])
    assert pairs.identity == 13 and full.identity is None
    assert pairs.counts[13] == 0 and full.counts[13] == x.coords.shape[0]
    assert pairs.in_rows.numel() == full.in_rows.numel() - x.coords.shape[0]
    conv = SparseConv(3, 4, 3).double()
    feats = x.feats.clone().requires_grad_(True)

    def f(feats, weight):
        return apply_kernel_map(feats, weight, nbr, "grouped", pairs=pairs)

    assert torch.autograd.gradcheck(f, (feats, conv.weight))
    reference = apply_kernel_map(x.feats, conv.weight, nbr, "naive")
    torch.testing.assert_close(f(x.feats, conv.weight), reference, rtol=1e-12, atol=1e-12)


def test_pairs_keep_an_offset_that_does_not_map_every_row_onto_itself():
    from helios_lpr.model.sparse import _pairs

    gen = torch.Generator().manual_seed(16)
    x = _random_sparse(gen, n=40, channels=2)
    nbr = submanifold_map(x, 3).clone()
    nbr[5, 13] = x.coords.shape[0]  # one row without its centre: not an identity offset
    pairs = _pairs(nbr, x.coords.shape[0], identity=13)
    assert pairs.identity is None and pairs.counts[13] == x.coords.shape[0] - 1
    weight = torch.randn(27, 2, 3, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(
        apply_kernel_map(x.feats, weight, nbr, "grouped", pairs=pairs),
        apply_kernel_map(x.feats, weight, nbr, "naive"),
        rtol=1e-12,
        atol=1e-12,
    )


def test_gemm_conv_in_chunks_matches_one_chunk(monkeypatch):
    import helios_lpr.model.sparse as sparse

    gen = torch.Generator().manual_seed(6)
    x = _random_sparse(gen, n=150, channels=4)
    conv = SparseConv(4, 4, 3).double()
    conv.algorithm = "gemm"
    full = conv(x).feats
    monkeypatch.setattr(sparse, "_GEMM_CHUNK_ELEMENTS", 27 * 4 * 7)  # 7 rows per chunk
    x.cache.clear()
    torch.testing.assert_close(conv(x).feats, full, rtol=1e-12, atol=1e-12)


def test_kernel_maps_are_cached_and_shared_by_replace_feats():
    gen = torch.Generator().manual_seed(7)
    x = _random_sparse(gen, n=50, channels=1)
    conv = SparseConv(1, 2, 3).double()
    y = conv(x)
    assert "subm3" in x.cache and y.cache is x.cache
    assert x.cache["subm3"].shape == (x.coords.shape[0], 27)
    assert cube_offsets(3)[13].tolist() == [0, 0, 0]
    # The centre offset of a submanifold map points at the voxel itself.
    assert torch.equal(x.cache["subm3"][:, 13], torch.arange(x.coords.shape[0]))


def test_eca_is_per_scan_and_matches_formula():
    gen = torch.Generator().manual_seed(8)
    x = _random_sparse(gen, n=60, channels=64, batch_size=3).replace_feats(torch.randn(60, 64))
    eca = SparseECA(64)
    assert eca.conv.kernel_size == (3,)
    out = eca(x)
    for b in range(3):
        rows = x.coords[:, 0] == b
        pooled = x.feats[rows].mean(0)
        gate = torch.sigmoid(eca.conv(pooled[None, None]))[0, 0]
        torch.testing.assert_close(out.feats[rows], x.feats[rows] * gate)
    assert SparseECA(128).conv.kernel_size == (5,)


def test_segment_mean_handles_empty_scans():
    means = segment_mean(torch.tensor([[1.0], [3.0]]), torch.tensor([0, 0]), 2)
    assert means.tolist() == [[2.0], [0.0]]


def test_quantize_merges_duplicates_drops_zeros_and_ignores_point_order(rng):
    pts = rng.uniform(-1, 1, size=(500, 3)).astype(np.float32)
    pts[:10] = 0.0  # zeroed (augmentation-removed) points
    a = quantize([torch.from_numpy(pts)])
    b = quantize([torch.from_numpy(pts[rng.permutation(500)])])
    assert torch.equal(a.coords, b.coords)
    expected = np.unique(np.floor(pts[10:] / 0.01).astype(np.int64), axis=0)
    assert a.coords[:, 1:].tolist() == expected.tolist()
    assert a.feats.shape == (len(expected), 1) and bool((a.feats == 1).all())


def test_quantize_batches_scans_in_order_and_rejects_empty_scans():
    one = torch.tensor([[0.015, -0.005, 0.0]])
    two = torch.tensor([[0.5, 0.5, 0.5], [0.501, 0.502, 0.503]])
    x = quantize([two, one])
    assert x.coords.tolist() == [[0, 50, 50, 50], [1, 1, -1, 0]]
    assert x.batch_size == 2
    with pytest.raises(ValueError, match="scan 1: no non-zero points"):
        quantize([one, torch.zeros(5, 3)])


def test_dense_grid_and_sorted_search_give_the_same_kernel_map(monkeypatch):
    import helios_lpr.model.sparse as sparse

    gen = torch.Generator().manual_seed(9)
    for stride in (1, 2):
        x = _random_sparse(gen, n=100 // stride, channels=1, batch_size=3, stride=stride)
        dense = submanifold_map(x, 5).clone()
        monkeypatch.setattr(sparse, "_DENSE_GRID_MAX_CELLS", 0)
        x.cache.clear()
        torch.testing.assert_close(submanifold_map(x, 5), dense, rtol=0, atol=0)
        monkeypatch.undo()


def test_grid_chunked_one_scan_at_a_time_matches_the_sorted_search(monkeypatch):
    import helios_lpr.model.sparse as sparse

    gen = torch.Generator().manual_seed(4)
    x = _random_sparse(gen, n=300, channels=1, batch_size=5)
    x.coords[:, 1:] += torch.tensor([[0, 40, -70]])  # scans far from the origin in y and z
    # Rows in no particular batch order (the grid groups select their rows by batch index).
    x = SparseTensor(x.coords[torch.randperm(300, generator=gen)], x.feats, 1, 5)
    _, dims = sparse._scan_boxes(x, reach=2)
    monkeypatch.setattr(sparse, "_DENSE_GRID_MAX_CELLS", int(dims.prod()))  # one scan per grid
    offsets = sparse.cube_offsets(5)
    assert sparse._dense_grid_neighbours(x, offsets) is not None  # the batch's grid would not fit
    chunked = submanifold_map(x, 5).clone()
    monkeypatch.setattr(sparse, "_DENSE_GRID_MAX_CELLS", 0)  # sorted keys + searchsorted
    x.cache.clear()
    torch.testing.assert_close(submanifold_map(x, 5), chunked, rtol=0, atol=0)


def test_transposed_conv_onto_a_tensor_not_made_by_its_down_conv():
    # Coarse voxels given independently (a superset of the parents, in another order): looked up by
    # key.
    fine = SparseTensor(torch.tensor([[0, 1, 0, 0], [0, 3, 2, 0]]), torch.zeros(2, 1), 1, 1)
    coarse = SparseTensor(
        torch.tensor([[0, 2, 2, 0], [0, 4, 4, 4], [0, 0, 0, 0]]),
        torch.tensor([[1.0], [5.0], [2.0]]),
        2,
        1,
    )
    tconv = SparseConvTranspose(1, 1)
    with torch.no_grad():
        tconv.weight.copy_(torch.arange(8.0).view(8, 1, 1))
    out = tconv(coarse, fine)
    # (1, 0, 0) is offset 4 of parent (0, 0, 0) (feature 2); (3, 2, 0) is offset 4 of (2, 2, 0)
    # (feature 1).
    assert out.feats[:, 0].tolist() == [8.0, 4.0]
    with pytest.raises(ValueError, match="no parent"):
        tconv(SparseTensor(coarse.coords[1:2], coarse.feats[1:2], 2, 1), fine)


def test_scan_norm_normalises_each_scan_by_its_own_voxels_in_training_and_evaluation():
    from helios_lpr.model import build_model
    from helios_lpr.model.sparse import SparseScanNorm, SparseTensor

    rng = np.random.default_rng(0)
    coords = torch.from_numpy(np.concatenate([np.zeros((5, 1)), rng.integers(0, 9, (5, 3))], 1))
    coords = torch.cat([coords, torch.from_numpy(
        np.concatenate([np.ones((7, 1)), rng.integers(0, 9, (7, 3))], 1))]).long()
    feats = torch.from_numpy(rng.normal(3.0, 2.0, (12, 4)).astype(np.float32))
    out = SparseScanNorm(4)(SparseTensor(coords, feats, 1, 2)).feats
    for scan in (slice(0, 5), slice(5, 12)):
        assert torch.allclose(out[scan].mean(0), torch.zeros(4), atol=1e-5)
        assert torch.allclose(out[scan].var(0, unbiased=False), torch.ones(4), atol=1e-3)
    torch.manual_seed(0)
    model = build_model("helios-s", norm="scan")
    model.train()
    for m in model.modules():  # dropout off: only the normalisation could couple the scans
        if isinstance(m, torch.nn.Dropout):
            m.eval()
    a = torch.from_numpy(rng.normal(0, 0.2, (2000, 3)).astype(np.float32))
    b = torch.from_numpy(rng.normal(0, 0.3, (1500, 3)).astype(np.float32))
    with torch.no_grad():
        alone, together = model([a]), model([a, b])[:1]
        model.eval()
        evaluated = model([a])
    assert torch.allclose(alone, together, atol=1e-5)
    assert torch.allclose(alone, evaluated, atol=1e-5)
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in model.modules())


@pytest.mark.parametrize("n", [0, 7, 4096, 4097, 8192, 40000])
def test_sorted_unique_equals_torch_unique_on_either_side_of_the_numpy_threshold(n):
    generator = torch.Generator().manual_seed(n)
    keys = torch.randint(-3000, 3000, (n,), generator=generator) * (1 << 33)  # duplicates, < 0
    assert torch.equal(sorted_unique(keys), torch.unique(keys, sorted=True))
    strided = torch.stack([keys, keys + 1], dim=1)[:, 1]  # a non-contiguous view
    assert torch.equal(sorted_unique(strided), torch.unique(strided, sorted=True))
    with torch.inference_mode():
        assert torch.equal(sorted_unique(keys.clone()), torch.unique(keys, sorted=True))
