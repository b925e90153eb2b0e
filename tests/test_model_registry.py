"""Model registry and `helios_lpr.describe`: names, overrides, preprocessing, batching."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from helios_lpr import describe
from helios_lpr.inference import to_model_input
from helios_lpr.model import MODELS, build_model, list_models
from helios_lpr.model.sparse import segment_mean


def test_presets_are_registered_and_listed_sorted():
    names = list_models()
    assert {"helios", "helios-s"} <= set(names)
    assert names == sorted(MODELS)
    assert all(callable(MODELS[n]) for n in names)


def test_unknown_name_and_bad_overrides_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown model 'helio'.*helios-s"):
        build_model("helio")
    with pytest.raises(ValueError, match="cannot build 'helios-s'.*colour"):
        build_model("helios-s", colour="red")
    with pytest.raises(ValueError, match="either 'm' or 'num_clusters'"):
        build_model("helios", m=8, num_clusters=8)


def test_m_l_e_overrides_set_the_descriptor_dimension():
    model = build_model("helios-s", m=4, l=8, e=16, attention="none")
    assert model.descriptor_dim == 4 * 8 + 16
    assert model.aggregator.clusters == 4 and model.aggregator.cluster_dim == 8


class _CountingModel(nn.Module):
    """Mean of the points per scan (3-d), records its training flag and batch sizes."""

    descriptor_dim = 3

    def __init__(self) -> None:
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))
        self.seen: list[tuple[bool, int]] = []

    def forward(self, points: list[torch.Tensor]) -> torch.Tensor:
        self.seen.append((self.training, len(points)))
        flat = torch.cat(points)
        batch = torch.cat([torch.full((len(p),), i) for i, p in enumerate(points)])
        return segment_mean(flat, batch, len(points)) + self.anchor


def test_describe_batches_restores_training_flag_and_scales_to_benchmark_units():
    rng = np.random.default_rng(0)
    scans = [rng.uniform(-50, 50, (8192, 3)) for _ in range(5)]
    model = _CountingModel().train()
    out = describe(model, scans, batch_size=2)
    assert out.shape == (5, 3) and out.dtype == np.float32
    assert model.training and [s for s in model.seen] == [(False, 2), (False, 2), (False, 1)]
    np.testing.assert_allclose(
        out, np.stack([s.mean(0) for s in scans]) / 100, rtol=1e-5, atol=1e-7
    )
    assert describe(model, [], batch_size=2).shape == (0, 3)


def test_benchmark_scans_pass_unchanged_and_others_are_preprocessed():
    rng = np.random.default_rng(1)
    ready = rng.uniform(-55, 55, (8192, 4))  # already 8192 points within 100 m (corner 95 m)
    np.testing.assert_array_equal(
        to_model_input(ready, rng), (ready[:, :3] / 100).astype(np.float32)
    )
    raw = np.concatenate([rng.uniform(-90, 90, (20000, 3)), [[300.0, 0.0, 0.0]]])
    a = to_model_input(raw, np.random.default_rng(2))
    b = to_model_input(raw, np.random.default_rng(2))
    assert a.shape == (8192, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert np.linalg.norm(a, axis=1).max() <= 1.0 + 1e-6  # the 300 m point is cropped
    with pytest.raises(ValueError, match="scan.bin: expected"):
        to_model_input(np.zeros((10, 5)), rng, source="scan.bin")


def test_describe_of_helios_is_independent_of_batch_size():
    from _model_helpers import lidar_like_scan

    rng = np.random.default_rng(3)
    scans = [lidar_like_scan(rng, 900).numpy() * 100 for _ in range(3)]
    torch.manual_seed(0)
    model = build_model("helios-s", attention="none")
    together = describe(model, scans, batch_size=3, preprocess=False)
    apart = describe(model, scans, batch_size=1, preprocess=False)
    np.testing.assert_allclose(together, apart, rtol=1e-5, atol=1e-5)


def _benchmark_file(path, rng) -> None:
    # 8192 points within 5 m (about 1000 voxels): benchmark-ready, cheap to describe
    scan = np.concatenate(
        [rng.uniform(-0.05, 0.05, (8192, 3)), rng.uniform(0, 1, (8192, 1))], axis=1
    )
    scan.astype(np.float32).tofile(path)


def test_cli_describe_writes_npz_from_a_name_and_from_a_checkpoint(tmp_path):
    from typer.testing import CliRunner

    from helios_lpr.cli import app
    from helios_lpr.config import HeliosConfig
    from helios_lpr.model.fuse import fuse_for_inference
    from helios_lpr.training.checkpoint import save_checkpoint

    rng = np.random.default_rng(4)
    files = [tmp_path / f"{i}.bin" for i in range(2)]
    for f in files:
        _benchmark_file(f, rng)
    runner = CliRunner()
    args = ["describe", *map(str, files), "--no-progress", "--batch-size", "1"]
    result = runner.invoke(app, [*args, "--model", "helios-s", "--out", str(tmp_path / "a.npz")])
    assert result.exit_code == 0, result.output
    saved = np.load(tmp_path / "a.npz")
    assert saved["descriptors"].shape == (2, 256) and list(saved["paths"]) == list(map(str, files))

    config = HeliosConfig.model_validate({"model": {"name": "helios-s", "overrides": {"e": 0}}})
    torch.manual_seed(3)
    model = build_model("helios-s", e=0)
    save_checkpoint(tmp_path / "best.safetensors", model, config)
    result = runner.invoke(app, [*args, "--model", str(tmp_path), "--out", str(tmp_path / "b.npz")])
    assert result.exit_code == 0, result.output
    expected = describe(  # the CLI runs the fused network (model/fuse.py)
        fuse_for_inference(model),
        [np.fromfile(f, np.float32).reshape(-1, 4)[:, :3] * 100 for f in files],
    )
    np.testing.assert_allclose(np.load(tmp_path / "b.npz")["descriptors"], expected, atol=1e-5)


def test_cli_describe_fails_cleanly_on_bad_model_and_bad_file(tmp_path):
    from typer.testing import CliRunner

    from helios_lpr.cli import app

    bad = tmp_path / "short.bin"
    np.zeros(10, np.float32).tofile(bad)
    runner = CliRunner()
    result = runner.invoke(app, ["describe", str(bad), "--model", "nope"])
    assert result.exit_code == 2 and "neither an existing checkpoint" in result.output
    result = runner.invoke(app, ["describe", str(bad), "--model", "helios-s"])
    assert result.exit_code == 2 and "short.bin" in result.output


def test_model_package_imports_nothing_from_io_or_inference():
    import ast
    from pathlib import Path

    import helios_lpr.model

    root = Path(helios_lpr.model.__file__).parent
    offenders = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            bad = [n for n in names if n.startswith(("helios_lpr.io", "helios_lpr.inference"))]
            offenders += [f"{path.name}: {n}" for n in bad]
    assert offenders == []
