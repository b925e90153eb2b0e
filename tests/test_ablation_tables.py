"""Ablation tables (paper Tables III-V, mining): variant configs, the averaged layout, caching."""

from __future__ import annotations

import json

import pytest

from helios_lpr.ablation import (
    DB_SENSORS,
    TABLES,
    Budget,
    Variant,
    VariantResult,
    ablation_cells,
    run_ablation,
    run_variant,
    table_json,
    table_markdown,
    variant_config,
)
from helios_lpr.config import HeliosConfig, MiningConfig, dump_config
from helios_lpr.evaluation.protocol import EvaluationResult
from helios_lpr.model import build_model
from helios_lpr.training.dataset import tuples_path

ALL_VARIANTS = [(t, name) for t, vs in TABLES.items() for name in vs]


def _curve(r1: float, r5: float) -> list[float]:
    """A 30-long Recall@N curve with the given R@1 and R@5."""
    return [r1] * 4 + [r5] * 26


def _result(tables: dict) -> EvaluationResult:
    return EvaluationResult(pairs=[], tables=tables)


@pytest.mark.parametrize(("table", "name"), ALL_VARIANTS)
def test_every_variant_resolves_to_a_valid_config_and_model(table, name):
    variant = TABLES[table][name]
    config = variant_config(variant, Budget(model="helios", epochs=3, minutes=2.0, seed=7))
    assert isinstance(HeliosConfig.model_validate(config.model_dump()), HeliosConfig)
    assert config.train.epochs == 3 and config.train.max_minutes == 2.0
    assert config.train.seed == 7 and config.model.name == "helios"
    model = build_model(config.model.name, **dict(config.model.overrides))
    assert model.descriptor_dim > 0


def test_variants_change_what_their_table_ablates():
    budget = Budget(model="helios")
    losses = {variant_config(v, budget).loss.kind for v in TABLES["loss"].values()}
    assert losses == {"tsap", "tsap_all", "triplet_sn", "triplet_ps", "triplet_both", "helios"}
    modes = [build_model("helios", **dict(variant_config(v, budget).model.overrides))
             .backbone.attention_mode for v in TABLES["attention"].values()]  # fmt: skip
    assert modes == ["none", "full-radius", "local", "local+expansion"]
    dims = []
    for v in TABLES["dims"].values():
        o = variant_config(v, budget).model.overrides
        dims.append(build_model("helios", **dict(o)).descriptor_dim)
    assert dims == [8 * 32, 16 * 32, 32 * 64, 32 * 64 + 256, 64 * 128, 64 * 128 + 256]
    kinds = [variant_config(v, budget).mining.kind for v in TABLES["mining"].values()]
    assert kinds == ["distance", "overlap"]
    # every table's last row is the full model (guided triplet, overlap mining), one config
    full = {dump_config(variant_config(list(TABLES[t].values())[-1], budget))
            for t in ("loss", "attention", "mining")}  # fmt: skip
    assert len(full) == 1
    helios_s = Budget(model="helios-s")
    last_dims = variant_config(TABLES["dims"]["(64, 128, 256) (full)"], helios_s).model
    assert build_model(last_dims.name, **dict(last_dims.overrides)).descriptor_dim == 8448
    config = variant_config(TABLES["loss"]["TSAP + guided triplet (full)"], budget)
    assert config.loss.kind == "helios" and config.mining.kind == "overlap"


def test_budget_without_minutes_trains_by_epochs_only():
    config = variant_config(TABLES["loss"]["TSAP only"], Budget(epochs=2, minutes=None))
    assert config.train.max_minutes is None and config.train.epochs == 2


def test_a_bad_override_names_the_variant():
    with pytest.raises(ValueError, match="broken"):
        variant_config(Variant("broken", ("loss.kind=nonsense",)), Budget())


def test_cells_average_narrow_and_wide_over_places():
    result = _result({
        "Town": {"Aeva": {"Narrow": _curve(0.2, 0.6), "Wide": _curve(0.4, 0.8)},
                 "Ouster": {"Narrow": _curve(0.5, 0.9), "Wide": _curve(0.7, 1.0)}},
        "Roundabout": {"Aeva": {"Narrow": _curve(0.6, 0.7), "Wide": _curve(0.8, 0.9)},
                       "Ouster": {"Narrow": None, "Wide": _curve(0.1, 0.2)}},
    })  # fmt: skip
    cells = ablation_cells(result)
    assert cells["Aeva"] == pytest.approx((0.5, 0.75))  # (0.2+0.4+0.6+0.8)/4, (0.6+0.8+0.7+0.9)/4
    assert cells["Ouster"] == pytest.approx(((0.5 + 0.7 + 0.1) / 3, (0.9 + 1.0 + 0.2) / 3))


def test_cells_are_none_without_evaluated_pairs():
    result = _result({"Town": {"Aeva": {"Narrow": None, "Wide": None}}})
    assert ablation_cells(result) == {"Aeva": None, "Ouster": None}


def test_markdown_has_paper_layout_and_numbers():
    cells = {"Aeva": (0.5, 0.75), "Ouster": (0.25, 1.0)}
    results = {"TSAP only": VariantResult("TSAP only", cells)}
    md = table_markdown("loss", results, budget=Budget(model="helios-s", epochs=2, minutes=0.5))
    assert "base model helios-s, 2 epoch(s), at most 0.5 min" in md
    header = next(line for line in md.splitlines() if line.startswith("| Variant"))
    assert [c.strip() for c in header.strip("|").split("|")] == [
        "Variant", "Aeva DB ours", "Aeva DB paper", "Ouster DB ours", "Ouster DB paper"]
    row = next(line for line in md.splitlines() if line.startswith("| TSAP only"))
    assert row == "| TSAP only | 0.500 / 0.750 | 0.722 / 0.857 | 0.250 / 1.000 | 0.756 / 0.877 |"
    full = "| TSAP + guided triplet (full) | not run | 0.784 / 0.890 | not run | 0.809 / 0.910 |"
    assert full in md


def test_dims_markdown_shows_runtime_and_dimension():
    runtime = {"inference": {"median_ms": 30.0}, "retrieval_single": {"median_ms": 0.5}}
    results = {"(8, 32, 0)": VariantResult("(8, 32, 0)", {"Aeva": None, "Ouster": None}, runtime,
                                           256)}
    row = next(line for line in table_markdown("dims", results).splitlines()
               if line.startswith("| (8, 32, 0)"))  # fmt: skip
    assert row.endswith("| 256 | 30.0 + 0.50 | 26.4 + 0.7 |")


def test_json_round_trip_and_layout(tmp_path):
    res = VariantResult("w/o S.T.", {"Aeva": (0.1, 0.2), "Ouster": None}, train_s=3.0)
    assert VariantResult.from_json(json.loads(json.dumps(res.to_json()))) == res
    doc = table_json("attention", {res.name: res}, Budget(epochs=1), tmp_path)
    doc = json.loads(json.dumps(doc))  # as read back from OUT/attention.json
    rows = {row["name"]: row for row in doc["variants"]}
    assert list(rows) == list(TABLES["attention"])
    assert rows["w/o S.T."]["ours"]["cells"]["Aeva"] == [0.1, 0.2]
    assert rows["w/o S.T."]["paper"] == {"Aeva": [0.772, 0.883], "Ouster": [0.797, 0.904]}
    assert rows["S.T. w/ r_w (local)"]["ours"] is None and doc["budget"]["epochs"] == 1


def test_finished_variant_is_read_back_not_retrained(tmp_path):
    variant, budget = TABLES["loss"]["TSAP only"], Budget(epochs=1)
    folder = tmp_path / "loss" / "tsap_only"
    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text(dump_config(variant_config(variant, budget)))
    cached = VariantResult(variant.name, {"Aeva": (0.3, 0.4), "Ouster": (0.5, 0.6)})
    (folder / "result.json").write_text(json.dumps(cached.to_json()))
    # the dataset does not exist: any attempt to train would raise
    got = run_variant(variant, budget, tmp_path / "missing", folder, False, progress=False)
    assert got == cached


def test_identical_config_of_another_table_is_shared_not_retrained(tmp_path):
    budget = Budget(epochs=1)
    loss_full = TABLES["loss"]["TSAP + guided triplet (full)"]
    first = tmp_path / "loss" / "full"
    first.mkdir(parents=True)
    (first / "config.yaml").write_text(dump_config(variant_config(loss_full, budget)))
    cells = {"Aeva": (0.3, 0.4), "Ouster": (0.5, 0.6)}
    (first / "result.json").write_text(json.dumps(VariantResult(loss_full.name, cells).to_json()))
    attention_full = TABLES["attention"]["S.T. w/ r_w expanding (full)"]
    got = run_variant(attention_full, budget, tmp_path / "missing", tmp_path / "attention" / "full",
                      False, progress=False, share_root=tmp_path)
    assert got.name == attention_full.name and got.cells == cells
    assert (tmp_path / "attention" / "full" / "result.json").is_file()
    # a different config (TSAP only) finds no twin and would train: the missing dataset raises
    with pytest.raises(ValueError):
        run_variant(TABLES["loss"]["TSAP only"], budget, tmp_path / "missing",
                    tmp_path / "loss" / "tsap", False, progress=False, share_root=tmp_path)


def test_a_dims_row_that_restates_the_base_model_is_the_full_config():
    for model, row in (("helios", "(64, 128, 256) (full)"), ("helios-s", "(8, 32, 0)")):
        budget = Budget(model=model, epochs=1)
        full = dump_config(variant_config(TABLES["loss"]["TSAP + guided triplet (full)"], budget))
        assert dump_config(variant_config(TABLES["dims"][row], budget)) == full
        assert "num_clusters" not in full
        other = variant_config(TABLES["dims"]["(16, 32, 0)"], budget).model
        assert build_model(other.name, **dict(other.overrides)).descriptor_dim == 16 * 32


def test_shared_row_without_runtime_times_the_twins_model_without_training(tmp_path, monkeypatch):
    from helios_lpr import demo
    from helios_lpr.evaluation import descriptors
    from helios_lpr.training import checkpoint

    budget = Budget(model="helios-s", epochs=1)
    loss_full = TABLES["loss"]["TSAP + guided triplet (full)"]
    first = tmp_path / "loss" / "full"
    (first / "run").mkdir(parents=True)
    (first / "config.yaml").write_text(dump_config(variant_config(loss_full, budget)))
    cells = {"Aeva": (0.3, 0.4), "Ouster": (0.5, 0.6)}
    (first / "result.json").write_text(json.dumps(VariantResult(loss_full.name, cells).to_json()))
    asked: list = []

    class _Runtime:
        def to_dict(self):
            return {"inference_ms": 70.0, "retrieval_ms": 0.4}

    def fake_trained(data_dir, run_dir, config, progress):
        asked.append(run_dir)
        return run_dir / "best.safetensors"

    monkeypatch.setattr(demo, "ensure_trained", fake_trained)
    monkeypatch.setattr(checkpoint, "load_model", lambda path: path)
    monkeypatch.setattr(descriptors, "model_describer", lambda model: model)
    monkeypatch.setattr(demo, "runtime_of", lambda *args: _Runtime())
    got = run_variant(TABLES["dims"]["(8, 32, 0)"], budget, tmp_path / "data",
                      tmp_path / "dims" / "8_32_0", True, progress=False, share_root=tmp_path)
    assert asked == [first / "run"]  # the twin's finished run, not a new one
    assert got.cells == cells and got.runtime == {"inference_ms": 70.0, "retrieval_ms": 0.4}
    assert got.extra["shared_with"] == str(first)


def test_a_reused_twin_leads_to_the_folder_that_trained_it(tmp_path, monkeypatch):
    from helios_lpr import demo
    from helios_lpr.evaluation import descriptors
    from helios_lpr.training import checkpoint

    budget = Budget(model="helios-s", epochs=1)
    text = dump_config(variant_config(TABLES["loss"]["TSAP + guided triplet (full)"], budget))
    cells = {"Aeva": (0.3, 0.4), "Ouster": (0.5, 0.6)}
    origin = tmp_path / "loss" / "full"  # trained; its result.json was deleted, run/ stays
    (origin / "run").mkdir(parents=True)
    reused = tmp_path / "attention" / "full"  # the only finished twin left: itself a reuse
    reused.mkdir(parents=True)
    (reused / "config.yaml").write_text(text)
    result = VariantResult("full", cells, extra={"shared_with": str(origin)})
    (reused / "result.json").write_text(json.dumps(result.to_json()))
    asked: list = []

    class _Runtime:
        def to_dict(self):
            return {"inference_ms": 70.0, "retrieval_ms": 0.4}

    monkeypatch.setattr(demo, "ensure_trained", lambda d, run_dir, c, p: asked.append(run_dir))
    monkeypatch.setattr(checkpoint, "load_model", lambda path: path)
    monkeypatch.setattr(descriptors, "model_describer", lambda model: model)
    monkeypatch.setattr(demo, "runtime_of", lambda *args: _Runtime())
    got = run_variant(TABLES["dims"]["(8, 32, 0)"], budget, tmp_path / "data",
                      tmp_path / "dims" / "8_32_0", True, progress=False, share_root=tmp_path)
    assert asked == [origin / "run"]  # not reused / "run", which would train a new model there
    assert got.extra["shared_with"] == str(origin) and got.cells == cells


def test_changed_budget_refuses_the_old_folder(tmp_path):
    variant = TABLES["loss"]["TSAP only"]
    folder = tmp_path / "v"
    folder.mkdir()
    (folder / "config.yaml").write_text(dump_config(variant_config(variant, Budget(epochs=1))))
    with pytest.raises(ValueError, match="another config"):
        run_variant(variant, Budget(epochs=2), tmp_path, folder, False, progress=False)


def test_run_ablation_rejects_unknown_tables_variants_and_datasets(tmp_path):
    with pytest.raises(ValueError, match="unknown ablation table"):
        run_ablation("nope", tmp_path, tmp_path / "out")
    with pytest.raises(ValueError, match="no variant"):
        run_ablation("loss", tmp_path, tmp_path / "out", variants=["nope"])
    with pytest.raises(ValueError, match="not a dataset root"):
        run_ablation("loss", tmp_path, tmp_path / "out")


def test_mining_kinds_never_share_a_tuples_cache(tmp_path):
    overlap = tuples_path(tmp_path, MiningConfig(kind="overlap"))
    distance = tuples_path(tmp_path, MiningConfig(kind="distance"))
    assert overlap == tmp_path / "tuples.npz"  # the documented name stays
    assert distance != overlap and distance.parent == tmp_path


def test_db_sensors_are_the_papers_columns():
    assert DB_SENSORS == ("Aeva", "Ouster")
