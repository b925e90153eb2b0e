"""`helios ablate` end to end on a small hand-made dataset with a tiny registered model: both
mining kinds train from their own tuples cache, the table files are written, a rerun reuses all."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from _training_helpers import (
    TinyPointNet,
    one_thread,  # noqa: F401  (autouse fixture)
    write_place,
)
from helios_lpr import demo
from helios_lpr.cli import app
from helios_lpr.model import registry

SENSORS = ("Aeva", "Ouster")  # the two database sensors; Narrow = Aeva, Wide = Ouster queries


def _write_place(split_dir, place: str, rng: np.random.Generator) -> None:
    """Two sessions of 12 scans, 5 m and 10 s apart along x (the intra pairs need the 90 s
    warm-up and 30 s exclusion to leave a database)."""
    write_place(split_dir, place, 2, SENSORS, rng, world_points=1500, session_shift_m=0.5,
                frame_ns=10**10)


@pytest.fixture
def dataset(tmp_path, monkeypatch):
    monkeypatch.setitem(registry.MODELS, "tiny-test", lambda **kw: TinyPointNet(**kw))
    monkeypatch.setitem(demo.METHOD_LOSS, "tiny-test", "helios")
    rng = np.random.default_rng(0)
    _write_place(tmp_path / "data" / "train", "Lane", rng)
    _write_place(tmp_path / "data" / "test", "Town", rng)
    return tmp_path / "data"


def test_ablate_mining_end_to_end_then_cached(dataset, tmp_path):
    out = tmp_path / "abl"
    args = ["ablate", "mining", "--data", str(dataset), "--out", str(out), "--epochs", "1",
            "--model", "tiny-test", "--batch-size", "8", "--quiet"]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    train = dataset / "train"
    assert (train / "tuples.npz").is_file() and (train / "tuples_distance.npz").is_file()
    assert (train / "tuples.npz").read_bytes() != (train / "tuples_distance.npz").read_bytes()
    doc = json.loads((out / "mining.json").read_text())
    assert [row["name"] for row in doc["variants"]] == ["distance-based mining",
                                                         "overlap-based mining (full)"]
    for row in doc["variants"]:
        for sensor in ("Aeva", "Ouster"):
            ar1, ar5 = row["ours"]["cells"][sensor]
            assert 0.0 <= ar1 <= ar5 <= 1.0
    markdown = (out / "mining.md").read_text()
    assert "| distance-based mining |" in markdown and markdown in first.output
    weights = out / "mining" / "distance_based_mining" / "run" / "last.safetensors"
    stamp = weights.stat().st_mtime_ns
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0, again.output
    assert again.output.count("(cached)") == 2 and weights.stat().st_mtime_ns == stamp
    assert (out / "mining.md").read_text() == markdown


def test_ablate_cli_errors_are_clear(dataset, tmp_path):
    runner = CliRunner()
    bad_table = runner.invoke(app, ["ablate", "nope", "--data", str(dataset)])
    assert bad_table.exit_code != 0 and "unknown table" in bad_table.output
    bad_variant = runner.invoke(app, ["ablate", "loss", "--data", str(dataset), "--out",
                                      str(tmp_path / "o"), "--variants", "nope"])
    assert bad_variant.exit_code != 0 and "no variant" in bad_variant.output
    no_data = runner.invoke(app, ["ablate", "loss", "--data", str(tmp_path / "none")])
    assert no_data.exit_code != 0 and "not a dataset root" in no_data.output
