"""The demo: budgets resolve to valid configs, the sim-to-real check, the whole path (slow)."""

from __future__ import annotations

import pytest

from helios_lpr.demo import (
    DEMO_PRESETS,
    METHOD_LOSS,
    ensure_trained,
    get_preset,
    run_demo,
    sim_to_real,
    training_config,
)
from helios_lpr.model import list_models


@pytest.mark.parametrize("method", sorted(METHOD_LOSS))
def test_every_learned_method_gets_a_valid_budgeted_config(method):
    assert method in list_models()
    for preset in DEMO_PRESETS.values():
        cfg = training_config(preset, method)
        assert cfg.model.name == method
        assert cfg.loss.kind == METHOD_LOSS[method]
        assert cfg.train.epochs == preset.epochs
        assert cfg.train.max_minutes == preset.minutes_per_method


def test_unknown_preset_and_method_fail_clearly():
    with pytest.raises(ValueError, match="unknown demo preset"):
        get_preset("huge")
    with pytest.raises(ValueError, match="no default loss"):
        training_config(get_preset("tiny"), "nonexistent")


def test_a_run_folder_trained_with_another_budget_is_refused_not_reused(tmp_path):
    from helios_lpr.config import write_config

    run = tmp_path / "run"
    run.mkdir()
    write_config(training_config(get_preset("demo"), "helios-s"), run / "config.yaml")
    (run / "done.json").write_text("{}")
    with pytest.raises(ValueError, match="another config"):
        ensure_trained(tmp_path / "data", run, training_config(get_preset("tiny"), "helios-s"),
                       progress=False)


def test_data_from_an_older_simulator_is_refused_not_reused(tmp_path):
    import json

    from helios_lpr.demo import ensure_dataset

    data = tmp_path / "data"
    data.mkdir()
    preset = get_preset("tiny")
    meta = {"preset": preset.sim_preset, "seed": 0, "places_written": None, "spec": {}}
    (data / "dataset.json").write_text(json.dumps(meta))  # version 1 wrote no version key
    with pytest.raises(ValueError, match="simulator version 1"):
        ensure_dataset(data, preset, seed=0, progress=False)


def test_sim_to_real_pairs_real_avia_with_aeva(real_file):
    import torch

    from helios_lpr.model import build_model

    real_dir = real_file("helipr_avia/000000.bin").parents[1]
    real_file("helipr_aeva/000000.bin")
    torch.manual_seed(0)
    check = sim_to_real(build_model("helios-s"), real_dir)
    assert check["n"] == 2 and check["chance"] == 0.5
    assert 0 <= check["correct"] <= 2
    assert check["nearest_aeva"][0] in check["pairs"]


@pytest.mark.slow
def test_tiny_demo_runs_end_to_end_and_reuses_its_stages(tmp_path):
    out = tmp_path / "demo"
    first = run_demo(out, preset="tiny", methods=["helios-s", "solid"], progress=False)
    assert first.report_html.is_file()
    assert "| Ouster | helios-s |" in first.table_markdown
    assert "| Aeva | solid |" in first.table_markdown
    second = run_demo(out, preset="tiny", methods=["helios-s", "solid"], progress=False)
    assert second.table_markdown == first.table_markdown  # cached data, same model: same numbers
    assert second.timings_s["simulate"] < first.timings_s["simulate"]
