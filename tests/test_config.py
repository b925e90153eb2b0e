import pytest
from pydantic import ValidationError

from helios_lpr.config import HeliosConfig, apply_overrides, dump_config, load_config


def test_defaults_run_without_a_file():
    cfg = load_config()
    assert cfg.train.lr == 1e-3 and cfg.overlap.voxel_m == 4.0


def test_override_is_typed_and_validated():
    cfg = apply_overrides(HeliosConfig(), ["train.epochs=2", "train.milestones=[1, 2]"])
    assert cfg.train.epochs == 2 and cfg.train.milestones == [1, 2]
    with pytest.raises(ValidationError):
        apply_overrides(HeliosConfig(), ["train.epochs=abc"])


def test_typo_in_key_fails_loudly():
    with pytest.raises(ValueError, match="unknown key"):
        apply_overrides(HeliosConfig(), ["train.epochz=2"])
    with pytest.raises(ValidationError):
        HeliosConfig.model_validate({"train": {"epochz": 2}})


def test_yaml_round_trip(tmp_path):
    cfg = apply_overrides(HeliosConfig(), ["model.name=helios", "model.overrides.clusters=16"])
    path = tmp_path / "c.yaml"
    path.write_text(dump_config(cfg))
    assert load_config(path) == cfg


def test_relations_are_checked():
    with pytest.raises(ValidationError):
        apply_overrides(HeliosConfig(), ["mining.negative_overlap=0.6"])
