"""`helios train` end to end on a small hand-made benchmark dataset (real io, overlap, mining,
evaluation), with a tiny registered model; CLI errors."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from typer.testing import CliRunner

from _training_helpers import (
    TinyPointNet,
    one_thread,  # noqa: F401  (autouse fixture)
    write_place,
)
from helios_lpr.cli import app
from helios_lpr.model import registry
from helios_lpr.training.checkpoint import load_model, read_checkpoint


@pytest.fixture
def dataset(tmp_path):
    rng = np.random.default_rng(0)
    write_place(tmp_path / "data" / "train", "Lane", 2, ("Ouster", "Aeva"), rng)
    write_place(tmp_path / "data" / "val", "Loop", 2, ("Ouster", "Aeva"), rng)
    return tmp_path / "data"


def test_train_caches_overlaps_and_tuples_trains_validates_and_resumes(dataset, tmp_path,
                                                                          monkeypatch):
    monkeypatch.setitem(registry.MODELS, "tiny-test", lambda **kw: TinyPointNet(**kw))
    run = tmp_path / "run"
    args = ["train", "--data", str(dataset), "--model", "tiny-test", "--epochs", "1",
            "--out", str(run), "--no-progress", "--set", "train.batch_size=16",
            "--set", "train.chunk_size=8", "--set", "overlap.workers=1"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    for split, name in [("train", "overlap_Lane.npz"), ("train", "tuples.npz"),
                        ("val", "overlap_Loop.npz")]:
        assert (dataset / split / name).is_file()
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) == 1 and 0.0 <= float(rows[0]["val_ar1"]) <= 1.0
    _, cfg, state = read_checkpoint(run / "last.safetensors")
    assert cfg.model.name == "tiny-test" and state["data"] == str(dataset.resolve())
    assert load_model(run / "best.safetensors").descriptor_dim == 8
    # A second `train` into the same folder is refused; --resume extends the run.
    again = CliRunner().invoke(app, args)
    assert again.exit_code != 0 and "--resume" in again.output
    resumed = CliRunner().invoke(app, ["train", "--resume", str(run), "--epochs", "2",
                                       "--no-progress"])
    assert resumed.exit_code == 0, resumed.output
    assert [r["epoch"] for r in csv.DictReader((run / "metrics.csv").open())] == ["1", "2"]


def test_train_cli_errors_are_clear(tmp_path):
    result = CliRunner().invoke(app, ["train", "--out", str(tmp_path / "r")])
    assert result.exit_code != 0 and "--data" in result.output
    result = CliRunner().invoke(app, ["train", "--data", str(tmp_path), "--out",
                                      str(tmp_path / "r"), "--no-progress"])
    assert result.exit_code != 0 and "no train/ split" in result.output
    result = CliRunner().invoke(app, ["train", "--resume", str(tmp_path / "nothing")])
    assert result.exit_code != 0 and "does not exist" in result.output
    result = CliRunner().invoke(app, ["train", "--data", str(tmp_path), "--out", str(tmp_path),
                                      "--set", "train.epochz=3"])
    assert result.exit_code != 0 and "unknown key" in result.output


def test_train_reports_training_place_ar1_and_warns_when_the_batch_exceeds_the_split(
        dataset, tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(registry.MODELS, "tiny-test", lambda **kw: TinyPointNet(**kw))
    run = tmp_path / "run"
    args = ["train", "--data", str(dataset), "--model", "tiny-test", "--epochs", "1",
            "--out", str(run), "--no-progress", "--batch", "4096",
            "--set", "train.chunk_size=64", "--set", "overlap.workers=1",
            "--set", "train.train_place=auto", "--set", "train.val_before=true"]
    with caplog.at_level("WARNING", logger="helios_lpr.training.loop"):
        result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "train.batch_size 4096 exceeds the" in caplog.text and "--batch" in caplog.text
    _, cfg, _ = read_checkpoint(run / "last.safetensors")
    assert cfg.train.batch_size == 4096
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [r["epoch"] for r in rows] == ["0", "1"]
    for row in rows:  # the untrained network and every validation: both places' AR@1
        assert 0.0 <= float(row["train_ar1"]) <= 1.0 and 0.0 <= float(row["val_ar1"]) <= 1.0


def test_train_place_names_the_places_of_the_split_when_it_is_not_one(dataset, tmp_path,
                                                                       monkeypatch):
    monkeypatch.setitem(registry.MODELS, "tiny-test", lambda **kw: TinyPointNet(**kw))
    result = CliRunner().invoke(app, [
        "train", "--data", str(dataset), "--model", "tiny-test", "--epochs", "1",
        "--out", str(tmp_path / "run"), "--no-progress", "--batch", "16",
        "--set", "overlap.workers=1", "--set", "train.train_place=Nowhere"])
    assert result.exit_code != 0 and "no place Nowhere" in result.output
    assert "Lane" in result.output


def test_val_stride_validates_a_fixed_subsample_of_every_validation_folder(dataset):
    import torch

    from helios_lpr.config import HeliosConfig
    from helios_lpr.training.dataset import cache_overlaps
    from helios_lpr.training.validation import SplitValidator

    config = HeliosConfig()
    config.overlap.workers = 1
    cache_overlaps(dataset / "val", config, progress=False)
    full = SplitValidator(dataset / "val", config, torch.device("cpu"))
    every_third = SplitValidator(dataset / "val", config, torch.device("cpu"), stride=3)
    (location, whole, _), = full.places
    (sub, overlap, scans), = every_third.places
    rows = []
    for seq, kept, start in zip(location.sequences, sub.sequences, location.offsets, strict=False):
        assert kept.scan_paths == seq.scan_paths[::3]  # the same rows on every call
        assert len(scans[kept.name]) == len(kept.scan_paths) < len(seq.scan_paths)
        rows.extend(start + np.arange(0, len(seq.scan_paths), 3))
    np.testing.assert_array_equal(overlap.matrix.toarray(),
                                  whole.matrix.toarray()[np.ix_(rows, rows)])
