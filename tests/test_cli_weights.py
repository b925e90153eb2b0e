"""`--weights` on `helios describe` and `helios evaluate`: a weights file or the shipped set."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from typer.testing import CliRunner

from helios_lpr.cli import app
from helios_lpr.config import HeliosConfig
from helios_lpr.io import load_location
from helios_lpr.io.benchmark import write_sequence
from helios_lpr.model import build_model
from helios_lpr.model.weights import shipped_weights_path
from helios_lpr.overlap import OverlapMatrix, save_overlap
from helios_lpr.training.checkpoint import save_checkpoint
from helios_lpr.training.export import export_weights

N_SCANS = 3


@pytest.fixture(scope="module")
def weights_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("weights")
    torch.manual_seed(1)
    save_checkpoint(folder / "best.safetensors", build_model("helios-s"), HeliosConfig())
    return export_weights(folder, folder / "mine.safetensors")


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    """Town01/02 x Ouster/Aeva, 3 scans each (small random clouds), overlap 0.9 between rows."""
    rng = np.random.default_rng(0)
    root = tmp_path_factory.mktemp("town")
    for session in (1, 2):
        for sensor in ("Aeva", "Ouster"):
            stamps = session * 10**13 + np.arange(N_SCANS, dtype=np.int64) * 10**10
            xy = np.stack([np.arange(N_SCANS) * 5.0, np.zeros(N_SCANS)], axis=1)
            scans = [
                np.hstack([rng.uniform(-0.05, 0.05, (8192, 3)), rng.random((8192, 1))]).astype(
                    np.float32
                )
                for _ in range(N_SCANS)
            ]
            write_sequence(root / f"Town{session:02d}-{sensor}", stamps, scans, xy)
    location = load_location(root, "Town")
    rows = np.tile(np.arange(N_SCANS), len(location.names))
    dense = (rows[:, None] == rows[None, :]).astype(np.float32) * 0.9
    om = OverlapMatrix(sp.csr_matrix(dense), location.names, [N_SCANS] * len(location.names))
    save_overlap(root / "overlap_Town.npz", om)
    return root


def _run(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_describe_with_a_weights_file_uses_those_weights(town, weights_file, tmp_path):
    from helios_lpr import describe
    from helios_lpr.io import load_scan
    from helios_lpr.model.fuse import fuse_for_inference

    files = sorted((town / "Town01-Ouster" / "LiDAR").glob("*.bin"))[:2]
    out = tmp_path / "d.npz"
    result = _run("describe", *files, "--model", "helios-s", "--weights", weights_file,
                  "--out", out, "--no-progress")  # fmt: skip
    assert result.exit_code == 0, result.output
    model = build_model("helios-s", weights=weights_file)
    scans = [load_scan(f, "benchmark") for f in files]
    expected = describe(fuse_for_inference(model), scans)  # the CLI runs the fused network
    np.testing.assert_array_equal(np.load(out)["descriptors"], expected)
    # in fp32 the fused network's descriptors are the unfused network's, to float rounding
    result = _run("describe", *files, "--model", "helios-s", "--weights", weights_file,
                  "--out", out, "--no-progress", "--amp", "off")  # fmt: skip
    assert result.exit_code == 0, result.output
    unfused = describe(model, scans, amp="off")
    np.testing.assert_allclose(np.load(out)["descriptors"], unfused, rtol=0, atol=1e-6)


def test_describe_weights_errors_exit_2(town, weights_file, tmp_path):
    scan = next((town / "Town01-Ouster" / "LiDAR").glob("*.bin"))
    if not shipped_weights_path("helios-s").exists():
        result = _run("describe", scan, "--model", "helios-s", "--weights", "simhelipr")
        assert result.exit_code == 2 and "no simhelipr weights are shipped" in result.output
    result = _run("describe", scan, "--model", weights_file.parent, "--weights", weights_file)
    assert result.exit_code == 2 and "--weights goes with a model name" in result.output
    result = _run("describe", scan, "--model", "helios", "--weights", weights_file)
    assert result.exit_code == 2 and "is for model 'helios-s', not 'helios'" in result.output


def test_evaluate_with_model_and_weights(town, weights_file, tmp_path):
    out = tmp_path / "w.json"
    result = _run("evaluate", town, "--place", "Town", "--model", "helios-s", "--weights",
                  weights_file, "--json", out, "--pair", "Town01-Ouster:Town02-Aeva")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert len(json.loads(out.read_text())["pairs"][0]["recall"]) == 30
    assert "helios-s-mine" in result.output
    result = _run("evaluate", town, "--place", "Town", "--weights", weights_file,
                  "--method", "solid")  # fmt: skip
    assert result.exit_code == 2 and "exactly one of" in result.output


@pytest.fixture(scope="module")
def converted_file(tmp_path_factory):
    """A converted authors'-layout helios-s checkpoint (embedded authors_compat: true)."""
    from helios_lpr.model.convert import convert_checkpoint
    from test_model_convert import authors_state

    folder = tmp_path_factory.mktemp("converted")
    torch.save(authors_state("helios-s", seed=3), folder / "HeLiOS-S.pth")
    convert_checkpoint(folder / "HeLiOS-S.pth", "helios-s", folder / "converted.safetensors")
    return folder / "converted.safetensors"


def test_weights_file_builds_the_embedded_config_as_the_checkpoint_does(converted_file):
    from helios_lpr.training.checkpoint import load_model

    by_weights = build_model("helios-s", weights=converted_file)
    assert by_weights.keep_zero_points  # authors_compat came from the embedded config
    by_checkpoint = load_model(converted_file)
    scans = [torch.from_numpy(np.random.default_rng(4).uniform(-0.3, 0.3, (500, 3)).astype(
        np.float32))]
    with torch.no_grad():
        torch.testing.assert_close(by_weights.eval()(scans), by_checkpoint(scans), rtol=0, atol=0)


def test_an_override_contradicting_the_embedded_config_is_refused(converted_file):
    with pytest.raises(ValueError, match="was made with authors_compat=True"):
        build_model("helios-s", weights=converted_file, authors_compat=False)
    with pytest.raises(ValueError, match="is for model 'helios-s', not 'helios'"):
        build_model("helios", weights=converted_file)


def test_evaluate_with_weights_equals_evaluate_with_checkpoint_on_a_converted_file(
    town, converted_file, tmp_path
):
    tables = []
    for option in (["--model", "helios-s", "--weights", converted_file],
                   ["--checkpoint", converted_file]):
        out = tmp_path / f"{len(tables)}.json"
        result = _run("evaluate", town, "--place", "Town", *option, "--json", out,
                      "--pair", "Town01-Ouster:Town02-Aeva")  # fmt: skip
        assert result.exit_code == 0, result.output
        tables.append(json.loads(out.read_text())["pairs"])
    assert tables[0] == tables[1]


def test_describe_with_weights_equals_describe_with_the_checkpoint_on_a_converted_file(
    town, converted_file, tmp_path
):
    files = sorted((town / "Town01-Ouster" / "LiDAR").glob("*.bin"))[:2]
    outputs = []
    for option in (["--model", "helios-s", "--weights", converted_file],
                   ["--model", converted_file]):
        out = tmp_path / f"{len(outputs)}.npz"
        result = _run("describe", *files, *option, "--out", out, "--no-progress")
        assert result.exit_code == 0, result.output
        outputs.append(np.load(out)["descriptors"])
    np.testing.assert_array_equal(outputs[0], outputs[1])
