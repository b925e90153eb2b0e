"""Bad input gives one `error:` line naming the file or option and the problem, exit 2 (no
traceback); the libraries raise a ValueError subclass (issue 22)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from _training_helpers import (
    TinyPointNet,
    one_thread,  # noqa: F401  (autouse fixture)
    write_place,
)
from helios_lpr.cli import app
from helios_lpr.config import HeliosConfig, apply_overrides
from helios_lpr.io import ScanFormatError, load_scan
from helios_lpr.model import registry
from helios_lpr.overlap.synthetic import write_synthetic_place
from helios_lpr.training.checkpoint import save_checkpoint

runner = CliRunner()


def refused(args: list, *fragments: str) -> str:
    """Run `helios ARGS`; assert exit 2 with exactly one `error:` line holding every fragment."""
    result = runner.invoke(app, [str(a) for a in args])
    assert result.exit_code == 2, (result.output, result.exception)
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, result.output
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    return errors[0]


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad_input")
    write_synthetic_place(
        root, "Town", 2, np.random.default_rng(1), sensors=("Aeva", "Ouster"), spacing_m=40.0
    )
    return root


@pytest.mark.parametrize(
    ("option", "fragments"),
    [
        (["--set", "data.scale_m=0"], ["data.scale_m = 0", "greater than 0"]),
        (["--set", "eval.batch_size=0"], ["eval.batch_size = 0", "greater than or equal to 1"]),
        (["--max-minutes", "-1"], ["train.max_minutes = -1.0", "greater than or equal to 0"]),
        (["--set", "eval.database_sensors=[Nope]"], ["Nope", "known: Aeva, Avia, Ouster"]),
        (["--set", "eval.retrieval_index=exact"], ["'flat', 'hnsw' or 'ivf'"]),
    ],
)
def test_train_refuses_out_of_range_settings_before_touching_the_data(tmp_path, option, fragments):
    refused(["train", "--data", tmp_path, "--out", tmp_path / "run", *option], *fragments)
    assert not (tmp_path / "run").exists()


def test_overlap_workers_below_zero_is_refused(split, tmp_path):
    refused(
        ["overlap", split, "--place", "Town", "--out", tmp_path / "o.npz", "--workers", "-3"],
        "overlap.workers = -3",
        "greater than or equal to 0",
    )


def test_evaluate_refuses_an_unknown_database_sensor(split):
    # was rc 0 and a table with no rows
    refused(
        ["evaluate", split, "--place", "Town", "--method", "solid",
         "--set", "eval.database_sensors=[Nope]"],
        "unknown sensor(s) ['Nope']",
    )


def test_overlap_out_under_a_regular_file_fails_before_computing(split, tmp_path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("not a folder")
    refused(
        ["overlap", split, "--place", "Town", "--out", blocker / "out.npz", "--workers", "1"],
        "file.txt/out.npz",
        "is a file, not a folder",
    )


def test_describe_without_preprocessing_refuses_1e30_coordinates(tmp_path):
    rng = np.random.default_rng(0)
    scan = np.zeros((8192, 4), dtype=np.float32)  # benchmark layout: xyz / 100, intensity
    scan[:, :3] = rng.normal(size=(8192, 3)) * 0.2
    scan[:5, :3] = 1e28  # 1e30 m
    path = tmp_path / "far.bin"
    scan.tofile(path)
    refused(
        ["describe", path, "--no-preprocess", "--model", "helios-s", "--out", tmp_path / "d.npz",
         "--no-progress"],
        str(path),
        "1e+30 m",
    )


def test_describe_with_an_unknown_format_names_the_file_once(tmp_path):
    path = tmp_path / "scan.bin"
    np.zeros((4, 4), np.float32).tofile(path)
    line = refused(["describe", path, "--fmt", "bogus", "--model", "pointnetvlad", "--out",
                    tmp_path / "d.npz"], "unknown scan format 'bogus'; known: ouster")
    assert line.count(str(path)) == 1


def test_describe_refuses_an_unknown_voxel_search_in_one_line(tmp_path):
    path = tmp_path / "scan.bin"
    np.zeros((4, 4), np.float32).tofile(path)
    refused(["describe", path, "--voxel-search", "fast", "--model", "helios-s", "--out",
             tmp_path / "d.npz"], "--voxel-search must be linear or bisect, got 'fast'")
    assert not (tmp_path / "d.npz").exists()


@pytest.mark.parametrize("content", ["[1, 2]", '"a string"', "{not json"])
def test_demo_refuses_a_dataset_json_that_is_not_an_object(tmp_path, content):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "dataset.json").write_text(content)
    refused(["demo", "--out", tmp_path, "--preset", "tiny", "--quiet"], "dataset.json")


# -- --resume on a checkpoint that does not fit -------------------------------------------------


@pytest.fixture
def dataset(tmp_path):
    rng = np.random.default_rng(0)
    write_place(tmp_path / "data" / "train", "Lane", 2, ("Ouster", "Aeva"), rng)
    return tmp_path / "data"


def _resumable_run(tmp_path, dataset, model: torch.nn.Module, state: dict | None) -> str:
    """A run folder whose last.safetensors embeds the tiny-test config and ``model``'s weights."""
    cfg = apply_overrides(
        HeliosConfig(),
        ["model.name=tiny-test", "train.batch_size=16", "train.chunk_size=8",
         "overlap.workers=1", "train.epochs=2"],
    )
    optimizer = torch.optim.Adam(model.parameters())
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, [100])
    run = tmp_path / "run"
    run.mkdir()
    save_checkpoint(run / "last.safetensors", model, cfg, optimizer, scheduler, state)
    return str(run)


@pytest.mark.parametrize(
    ("model", "fragments"),
    [
        (torch.nn.Linear(3, 8), ["does not fit the TinyPointNet", "missing"]),
        (TinyPointNet(dim=4), ["does not fit the TinyPointNet", "size mismatch"]),
    ],
)
def test_resume_with_weights_of_another_model_is_one_line(
    tmp_path, dataset, monkeypatch, model, fragments
):
    monkeypatch.setitem(registry.MODELS, "tiny-test", lambda **kw: TinyPointNet(**kw))
    run = _resumable_run(tmp_path, dataset, model, {"data": str(dataset)})
    refused(["train", "--resume", run, "--no-progress"], "last.safetensors", *fragments)


def test_resume_without_sampler_state_is_one_line(tmp_path, dataset, monkeypatch):
    monkeypatch.setitem(registry.MODELS, "tiny-test", lambda **kw: TinyPointNet(**kw))
    run = _resumable_run(tmp_path, dataset, TinyPointNet(), {"data": str(dataset)})
    refused(["train", "--resume", run, "--no-progress"], "holds no sampler or loop state")


def test_resume_refuses_to_switch_the_model(tmp_path, dataset, monkeypatch):
    monkeypatch.setitem(registry.MODELS, "tiny-test", lambda **kw: TinyPointNet(**kw))
    run = _resumable_run(tmp_path, dataset, TinyPointNet(), {"data": str(dataset)})
    refused(["train", "--resume", run, "--model", "helios-s"], "'tiny-test'", "another --out")


def test_a_checkpoint_whose_embedded_config_is_out_of_range_is_one_line(tmp_path):
    from safetensors.torch import save_file

    from helios_lpr.training.checkpoint import FORMAT, read_checkpoint

    config = HeliosConfig().model_dump(mode="json")
    config["train"]["batch_size"] = 1
    path = tmp_path / "bad.safetensors"
    save_file({"model.w": torch.zeros(2)}, str(path),
              metadata={"format": FORMAT, "config": json.dumps(config), "state": "{}"})
    with pytest.raises(ValueError, match=r"bad\.safetensors: .*train\.batch_size = 1") as error:
        read_checkpoint(path)
    assert "\n" not in str(error.value)


# -- readers -------------------------------------------------------------------------------------


def test_load_scan_with_an_unknown_format_names_the_file_and_the_formats(tmp_path):
    path = tmp_path / "scan.bin"
    np.zeros((4, 4), np.float32).tofile(path)
    with pytest.raises(ScanFormatError, match=r"scan\.bin: unknown scan format 'bogus'; known: "):
        load_scan(path, "bogus")


@pytest.mark.parametrize("kind", ["missing", "folder"])
def test_pcap_reader_on_a_missing_file_or_a_folder_raises_scan_format_error(tmp_path, kind):
    from helios_lpr.io.ouster_pcap import udp_payloads

    path = tmp_path / "frame.pcap"
    if kind == "folder":
        path.mkdir()
    with pytest.raises(ScanFormatError, match=r"frame\.pcap: cannot read the pcap file"):
        udp_payloads(path)


@pytest.mark.parametrize("columns", [0, -512])
def test_ouster_metadata_with_columns_per_frame_below_one_is_refused(tmp_path, columns):
    from helios_lpr.io.ouster_pcap import read_metadata
    from test_io_ouster import _metadata

    meta = _metadata()
    meta["data_format"]["columns_per_frame"] = columns
    path = tmp_path / "meta.json"
    path.write_text(json.dumps(meta))
    with pytest.raises(ScanFormatError, match=r"meta\.json: data_format sizes must be >= 1"):
        read_metadata(path)
