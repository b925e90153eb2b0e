"""The dense core (helios_lpr.deploy): eager against the network, ONNX + onnxruntime against eager,
`helios export` and OnnxDescriber behind the describe interface."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from _model_helpers import lidar_like_scan, real_benchmark_scans, trained_looking_model
from helios_lpr.config import HeliosConfig, ModelConfig
from helios_lpr.deploy.core import DenseCore
from helios_lpr.deploy.layout import as_tensors, input_names, maps_arrays
from helios_lpr.model import build_model
from helios_lpr.model.checkpoint import load_model, save_checkpoint
from helios_lpr.model.fuse import fuse_for_inference

# exporting takes about a minute on two quiet cores, several on a loaded machine
pytestmark = pytest.mark.timeout(1200)


def _model(name: str, seed: int = 5, **overrides):
    torch.manual_seed(seed)
    return build_model(name, **overrides).eval()


@pytest.mark.parametrize(
    ("name", "overrides"),
    [("helios-s", {}), ("helios", {}), ("helios-s", {"authors_compat": True})],
)
def test_dense_core_equals_the_network(name, overrides):
    model = _model(name, **overrides)
    scan = [lidar_like_scan(np.random.default_rng(3), n=4000)]
    with torch.no_grad():
        expected = model(scan)
        inputs = as_tensors(maps_arrays(model.build_maps(scan)))
        got = DenseCore(model)(*inputs)
        fused = DenseCore(fuse_for_inference(trained_looking_model(name, **overrides)))(*inputs)
        unfused = trained_looking_model(name, **overrides)(scan)  # BNs that fold to something
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fused, unfused, rtol=1e-5, atol=1e-6)  # what export writes


def test_dense_core_refuses_networks_it_does_not_reproduce():
    with pytest.raises(ValueError, match="HeLiOS networks"):
        DenseCore(build_model("helios-s", block="eca", attention="none"))
    with pytest.raises(ValueError, match="attention in every block"):
        DenseCore(build_model("helios-s", attention="none"))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    from helios_lpr.cli import app

    folder = tmp_path_factory.mktemp("export")
    checkpoint = folder / "model.safetensors"
    config = HeliosConfig(model=ModelConfig(name="helios-s"))
    save_checkpoint(checkpoint, _model("helios-s"), config)
    out = folder / "core.onnx"
    result = CliRunner().invoke(app, ["export", "--checkpoint", str(checkpoint), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return checkpoint, out


def test_onnxruntime_equals_eager_on_real_and_synthetic_scans(exported, real_file):
    import onnxruntime as ort

    checkpoint, core = exported
    model = load_model(checkpoint)
    session = ort.InferenceSession(str(core), providers=["CPUExecutionProvider"])
    scans = [lidar_like_scan(np.random.default_rng(9), n=6000), *real_benchmark_scans(real_file)]
    for scan in scans:
        with torch.no_grad():
            expected = model([scan]).numpy()
            arrays = maps_arrays(model.build_maps([scan]))
        got = session.run(None, {name: arrays[name] for name in input_names()})[0]
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_onnx_describer_equals_describe_on_clouds_in_metres(exported):
    from helios_lpr.deploy import OnnxDescriber
    from helios_lpr.inference import describe

    checkpoint, core = exported
    rng = np.random.default_rng(4)
    clouds = [lidar_like_scan(rng, n=9000).numpy() * 100.0 for _ in range(2)]
    describer = OnnxDescriber(core, threads=1)
    assert (describer.name, describer.overrides) == ("helios-s", {})
    got = describer.describe(clouds)
    expected = describe(load_model(checkpoint), clouds, amp="off")  # the core runs fp32
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert describer.describe([]).shape == (0, 256)


def test_export_refuses_a_network_without_a_dense_core_in_one_line(tmp_path):
    from helios_lpr.cli import app

    out = tmp_path / "x.onnx"
    result = CliRunner().invoke(app, ["export", "--model", "minkloc3dv2", "--out", str(out)])
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert "HeLiOS networks" in result.output and not out.exists()
    result = CliRunner().invoke(app, ["export", "--weights", "x", "--out", str(out)])
    assert result.exit_code == 2 and "--weights goes with --model" in result.output


def test_onnx_describer_runs_where_torch_cannot_be_imported(exported, tmp_path):
    import subprocess
    import sys

    from helios_lpr.deploy import OnnxDescriber

    _, core = exported
    cloud = lidar_like_scan(np.random.default_rng(6), n=9000).numpy() * 100.0  # metres
    np.save(tmp_path / "cloud.npy", cloud)
    script = (
        "import sys; sys.modules['torch'] = None\n"  # any `import torch` now raises ImportError
        "import numpy as np\n"
        "from helios_lpr.deploy import OnnxDescriber\n"
        f"d = OnnxDescriber({str(core)!r}, threads=1)\n"
        f"out = d.describe([np.load({str(tmp_path / 'cloud.npy')!r})])\n"
        f"np.save({str(tmp_path / 'out.npy')!r}, out)\n"
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    expected = OnnxDescriber(core, threads=1).describe([cloud])
    np.testing.assert_array_equal(np.load(tmp_path / "out.npy"), expected)
