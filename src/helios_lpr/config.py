"""Typed configuration: one pydantic section per pipeline stage, all with ``extra="forbid"``.

Defaults run without a file. Lengths are in metres (``*_m``), angles in degrees (``*_deg``); the
conversion to the benchmark's /100 units happens once, where a stage needs it.

Each stage owns its section; add fields there, with units in the name and a short note for odd values.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator


class Section(BaseModel):
    """Base for every section: unknown keys fail loudly, assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class DataConfig(Section):
    max_range_m: float = 100.0  # benchmark crop
    points_per_scan: int = 8192  # benchmark target size
    scale_m: float = 100.0  # benchmark coordinates are metres / scale_m
    keyframe_distance_m: float = 5.0


class SimConfig(Section):
    preset: Literal["tiny", "demo", "paper"] = "demo"
    seed: int = 0
    write_raw: bool = False  # also write full-resolution scans in the HeLiPR raw record formats


class OverlapConfig(Section):
    voxel_m: float = 4.0  # Eq. 3 voxel delta
    tau_factor: float = 1.5  # tau = tau_factor x voxel_m
    gate_m: float = 200.0  # 2 x max range: farther pairs are 0 without computing
    workers: int = 0  # 0 = os.cpu_count()
    chunk_rows: int = 256


class MiningConfig(Section):
    kind: Literal["overlap", "distance"] = "overlap"
    positive_overlap: float = 0.5  # positive: overlap > this
    negative_overlap: float = 0.0  # negative: overlap <= this (semi-positive in between)
    positive_distance_m: float = 10.0  # distance-based mining (paper's comparison)
    negative_distance_m: float = 50.0

    @model_validator(mode="after")
    def _ordered(self) -> MiningConfig:
        if not self.negative_overlap < self.positive_overlap:
            raise ValueError("mining.negative_overlap must be < mining.positive_overlap")
        if not self.positive_distance_m < self.negative_distance_m:
            raise ValueError("mining.positive_distance_m must be < mining.negative_distance_m")
        return self


class ModelConfig(Section):
    name: str = "helios-s"  # a build_model name: helios, helios-s, minkloc3dv2, pointnetvlad, ...
    overrides: dict[str, Any] = Field(default_factory=dict)  # passed to build_model(name, **overrides)


class LossConfig(Section):
    kind: Literal[
        "helios", "tsap", "tsap_all", "triplet_sn", "triplet_ps", "triplet_both", "lazy_quadruplet",
        "batch_hard_triplet",
    ] = "helios"
    weights: Literal["code", "paper"] = "code"  # code: 0.8/0.1/0.1, paper: 1/0.1/0.1
    tsap_tau: float = 0.01
    tsap_positives: int = 4
    margin_ps: float = 0.02  # m1
    margin_sn: float = 0.19  # m2
    triplet_margin: float = 0.2  # plain-triplet ablations and batch-hard baselines


class TrainConfig(Section):
    epochs: int = 80
    lr: float = 1e-3
    weight_decay: float = 1e-4
    milestones: list[int] = Field(default_factory=lambda: [40, 70])
    gamma: float = 0.1
    batch_size: int = 2048
    chunk_size: int = 64  # multistage backprop chunk
    val_every: int = 1
    seed: int = 0
    workers: int = 0
    device: str = "auto"  # auto | cpu | cuda
    amp: bool = True  # mixed precision, GPU only
    augment: bool = True
    max_minutes: float | None = None  # wall-clock budget; stops cleanly after the running epoch


class EvalConfig(Section):
    positive_overlap: float = 0.5  # 0.8 for the homogeneous protocol
    top_k: int = 30
    intra_exclude_s: float = 30.0
    intra_warmup_s: float = 90.0
    intra_min_database: int = 30
    database_sensors: list[str] = Field(default_factory=lambda: ["Ouster", "Aeva"])
    batch_size: int = 32


class HeliosConfig(Section):
    data: DataConfig = Field(default_factory=DataConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    overlap: OverlapConfig = Field(default_factory=OverlapConfig)
    mining: MiningConfig = Field(default_factory=MiningConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)


def _parse_value(text: str) -> Any:
    """YAML scalar/list syntax for ``--set`` values: ``3``, ``1e-3``, ``true``, ``[40, 70]``, ``cpu``."""
    return yaml.safe_load(text)


def apply_overrides(config: HeliosConfig, overrides: list[str]) -> HeliosConfig:
    """Return a copy of ``config`` with ``a.b=value`` overrides applied and validated."""
    data = config.model_dump()
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r} is not of the form section.key=value")
        node = data
        parts = key.strip().split(".")
        for part in parts[:-1]:
            if not isinstance(node, dict) or part not in node:
                raise ValueError(f"override {item!r}: unknown section {part!r}")
            node = node[part]
        leaf = parts[-1]
        if not isinstance(node, dict) or (leaf not in node and not _is_open_dict(parts)):
            raise ValueError(f"override {item!r}: unknown key {key!r}")
        node[leaf] = _parse_value(raw)
    return HeliosConfig.model_validate(data)


def _is_open_dict(parts: list[str]) -> bool:
    # model.overrides is a free-form dict of build_model keyword arguments.
    return len(parts) == 3 and parts[0] == "model" and parts[1] == "overrides"


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> HeliosConfig:
    """Defaults, then the YAML file (if any), then ``--set`` overrides."""
    config = HeliosConfig()
    if path is not None:
        path = Path(path)
        try:
            raw = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise ValueError(f"cannot read config {path}: {exc}") from exc
        if not isinstance(raw, dict):
            raise ValueError(f"config {path}: top level must be a mapping, found {type(raw).__name__}")
        config = HeliosConfig.model_validate(raw)
    return apply_overrides(config, overrides or [])


def dump_config(config: HeliosConfig) -> str:
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)


def write_config(config: HeliosConfig, path: str | Path) -> None:
    Path(path).write_text(dump_config(config))
