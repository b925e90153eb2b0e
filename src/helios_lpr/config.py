"""Typed configuration: one pydantic section per pipeline stage, all with ``extra="forbid"``.

Defaults run without a file. Lengths are in metres (``*_m``), angles in degrees (``*_deg``); the
conversion to the benchmark's /100 units happens once, where a stage needs it.

Each stage owns its section; add fields there, units in the name, a short note for odd values.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class ConfigError(ValueError):
    """A configuration value out of its range (or of an unknown kind), in one line."""


class Section(BaseModel):
    """Base for every section: unknown keys fail loudly, assignments are validated, floats are
    finite (NaN passes no bound; inf would pass every lower one)."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class DataConfig(Section):
    max_range_m: float = Field(100.0, gt=0)  # benchmark crop
    points_per_scan: int = Field(8192, ge=1)  # benchmark target size
    scale_m: float = Field(100.0, gt=0)  # benchmark coordinates are metres / scale_m
    keyframe_distance_m: float = Field(5.0, gt=0)
    # training tuples as released instead of mining DATA/train/overlap_<Place>.npz: the authors'
    # training.pickle, one combined overlap matrix of the split (.txt/.npz) or a tuples .npz
    train_tuples: str | None = None


class SimConfig(Section):
    preset: Literal["tiny", "demo", "paper"] = "demo"  # sizes: helios_lpr/simulation/presets.py
    seed: int = Field(0, ge=0)  # held-out seeds give new worlds of the same kinds
    write_raw: bool = False  # also write full-resolution HeLiPR raw frames under raw/
    workers: int = Field(1, ge=1)  # places simulated in parallel (same files for any value)


class OverlapConfig(Section):
    voxel_m: float = Field(4.0, gt=0)  # Eq. 3 voxel delta
    tau_factor: float = Field(1.5, gt=0)  # tau = tau_factor x voxel_m
    gate_m: float = Field(200.0, gt=0)  # 2 x max range: farther pairs (2-D pose distance) are 0
    workers: int = Field(0, ge=0)  # threads; 0 = os.cpu_count()
    chunk_rows: int = Field(64, ge=1)  # destination scans per work item (bounds the query memory)


class MiningConfig(Section):
    kind: Literal["overlap", "distance"] = "overlap"
    positive_overlap: float = Field(0.5, gt=0, le=1)  # positive: overlap > this
    # negative: overlap <= this (semi-positive in between)
    negative_overlap: float = Field(0.0, ge=0, lt=1)
    positive_distance_m: float = Field(10.0, gt=0)  # distance-based mining (paper's comparison)
    negative_distance_m: float = Field(50.0, gt=0)
    # distance mining stores the d_pos..d_neg band with this overlap, so it lands in the semi class
    distance_band_overlap: float = Field(0.25, gt=0, le=1)

    @model_validator(mode="after")
    def _ordered(self) -> MiningConfig:
        if not 0 <= self.negative_overlap < self.positive_overlap <= 1:
            raise ValueError("mining: need 0 <= negative_overlap < positive_overlap <= 1")
        if not 0 < self.positive_distance_m < self.negative_distance_m:
            raise ValueError("mining: need 0 < positive_distance_m < negative_distance_m")
        if not self.negative_overlap < self.distance_band_overlap <= self.positive_overlap:
            raise ValueError(
                "mining.distance_band_overlap must lie in (negative_overlap, positive_overlap]"
            )
        return self


class ModelConfig(Section):
    name: str = "helios-s"  # a build_model name: helios, helios-s, minkloc3dv2, pointnetvlad, ...
    overrides: dict[str, Any] = Field(
        default_factory=dict
    )  # passed to build_model(name, **overrides)
    # sparse-conv implementation at run time: torch (built in, CPU and CUDA) or spconv (CUDA with
    # `pip install helios-lpr[gpu]`); the weights are the same for both
    conv_backend: Literal["torch", "spconv"] = "torch"


class LossConfig(Section):
    # helios: 0.8 TSAP + 0.1 GT(q,p,s) + 0.1 GT(q,s,n); tsap: TSAP only;
    # tsap_all: TSAP on (p,n), (p,s)
    # and (s,n); triplet_*: TSAP + fixed-margin triplets on (s,n), (p,s) or both (paper Table IV).
    kind: Literal[
        "helios",
        "tsap",
        "tsap_all",
        "triplet_sn",
        "triplet_ps",
        "triplet_both",
        "lazy_quadruplet",
        "batch_hard_triplet",
    ] = "helios"
    weights: Literal["code", "paper"] = "code"  # code: 0.8/0.1/0.1, paper: 1/0.1/0.1
    tsap_tau: float = Field(0.01, gt=0)  # sigmoid temperature of the smoothed AP
    tsap_positives: int = Field(4, ge=1)
    # rank positives above semi-positives too: semi-positives join TSAP's negatives (R_all). The
    # paper's TSAP leaves them out of both sums, while the evaluation counts a semi-positive top-1
    # as wrong (docs/RESULTS.md 9). Off: the paper's loss.
    tsap_semi_negative: bool = False
    # m1; also the fixed margin of the triplet_ps / triplet_both ablations
    margin_ps: float = Field(0.02, ge=0)
    # m2; also the fixed margin of the triplet_sn / triplet_both ablations
    margin_sn: float = Field(0.19, ge=0)
    overlap_beta: float = Field(1.718281828459045, gt=0)  # beta = e - 1 in OV(x) = log(beta x + 1)
    triplet_margin: float = Field(0.2, ge=0)  # batch-hard triplet and quadruplet baselines


class TrainConfig(Section):
    epochs: int = Field(80, ge=1)
    lr: float = Field(1e-3, gt=0)
    # LR multiplier of the window-attention parameters (SphereFormer trains them at 0.1x)
    attention_lr_scale: float = Field(1.0, gt=0)
    # LR multiplier of SALAD's assignment (score head and dustbin): its clusters start as copies of
    # one mean pooling and separate as it trains (docs/RESULTS.md 8.5)
    assignment_lr_scale: float = Field(1.0, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    milestones: list[Annotated[int, Field(ge=1)]] = Field(default_factory=lambda: [40, 70])
    gamma: float = Field(0.1, gt=0)  # LR factor at each milestone
    batch_size: int = Field(2048, ge=2)
    chunk_size: int = Field(64, ge=1)  # multistage backprop chunk
    val_every: int = Field(1, ge=1)
    # cut each epoch to this many steps (null: every anchor once), so a short budget validates often
    steps_per_epoch: int | None = Field(None, ge=1)
    val_before: bool = False  # validate the untrained network first: metrics.csv row "epoch 0"
    val_batch_size: int = Field(64, ge=1)
    # validate on every n-th scan of each validation folder (1 = all; a fixed subsample, so a
    # large validation place costs less per validation on a CPU)
    val_stride: int = Field(1, ge=1)
    # a training place also evaluated at every validation (Table I cells of that place of the
    # training split, as `train_ar1`): does the network fit what it trains on? "auto" = the first
    # place of the split; null = off
    train_place: str | None = None
    # evaluate every n-th scan of each of that place's folders (1 = all; a fixed subsample)
    train_place_stride: int = Field(1, ge=1)
    # before every validation and checkpoint, BN running statistics re-estimated with the current
    # weights over this many fixed training scans (0: off, the running averages as trained). The
    # averages lag the weights at batch 32 (docs/RESULTS.md 9); training itself is unchanged
    bn_recalibrate_scans: int = Field(0, ge=0)
    # with bn_recalibrate_scans: also validate with the running averages first (val_ar1_ema, ...)
    log_ema_metrics: bool = False
    seed: int = Field(0, ge=0)
    workers: int = Field(0, ge=0)  # DataLoader worker processes; 0 = load in the main process
    device: str = "auto"  # auto | cpu | cuda | cuda:N (helios_lpr.devices.resolve_device)
    # bf16 autocast: auto = CUDA with bf16 or a CPU with AMX (model/precision.py),
    # "on" (quoted: YAML reads a bare on as true), off; true (older configs: GPU-only bf16) = auto
    amp: Literal["auto", "on", "off"] = "auto"
    augment: bool = True
    # block removal: [low, high] fraction of the xy bounding-box area, 0 <= low <= high <= 1
    block_scale: list[Annotated[float, Field(ge=0, le=1)]] = Field(
        default_factory=lambda: [0.02, 0.1], min_length=2, max_length=2
    )
    # per-scan yaw augmentation, uniform in +-scan_yaw_deg (0: off, the paper's recipe); the
    # batch-wide rotation of MinkLoc3Dv2's augmentation turns anchor and positive together
    scan_yaw_deg: float = Field(0.0, ge=0, le=180)
    # last.safetensors also mid-epoch, so --resume loses little work
    checkpoint_every_steps: int = Field(50, ge=1)
    # wall-clock budget; ends the epoch at the next step, then stops (0: after one step)
    max_minutes: float | None = Field(None, ge=0)
    # step budget over the whole run (resumes included): unlike max_minutes it gives the same
    # training on any machine and under any load; ends the epoch there, then stops
    max_steps: int | None = Field(None, ge=1)

    @field_validator("amp", mode="before")
    @classmethod
    def _amp_setting(cls, value: Any) -> Any:
        if isinstance(value, bool):  # the former amp: bool (true = bf16 where the GPU has it)
            return "auto" if value else "off"
        return value

    @model_validator(mode="after")
    def _ordered(self) -> TrainConfig:
        if self.block_scale[0] > self.block_scale[1]:
            raise ValueError(f"train.block_scale: need low <= high, got {self.block_scale}")
        return self


class EvalConfig(Section):
    positive_overlap: float = Field(0.5, ge=0.0, lt=1.0)  # true neighbour: > this; 0.8 homogeneous
    top_k: int = Field(30, ge=1)
    intra_exclude_s: float = Field(30.0, ge=0.0)  # intra database: scans older than t - this
    intra_warmup_s: float = Field(90.0, ge=0.0)  # intra: no queries in the first seconds
    intra_min_database: int = Field(30, ge=1)  # intra: skip a query with a smaller database
    # sensor folder tokens of helios_lpr.sensors.SENSOR_SPECS (Aeva, Avia, Ouster, Velodyne, ...)
    database_sensors: list[str] = Field(default_factory=lambda: ["Ouster", "Aeva"], min_length=1)
    batch_size: int = Field(32, ge=1)  # scans per describe() call when descriptors are computed
    retrieval_index: Literal["flat", "hnsw", "ivf"] = "flat"  # flat = exact (the protocol)
    retrieval_metric: Literal["l2", "ip"] = "l2"  # ip for descriptors compared by inner product

    @field_validator("database_sensors")
    @classmethod
    def _known_sensors(cls, sensors: list[str]) -> list[str]:
        from helios_lpr.sensors import SENSOR_SPECS

        unknown = [s for s in sensors if s not in SENSOR_SPECS]
        if unknown:
            raise ValueError(f"unknown sensor(s) {unknown}; known: {', '.join(SENSOR_SPECS)}")
        if len(set(sensors)) != len(sensors):
            raise ValueError(f"a sensor is listed twice: {sensors}")
        return sensors


class HeliosConfig(Section):
    data: DataConfig = Field(default_factory=DataConfig)
    sim: SimConfig = Field(default_factory=SimConfig)
    overlap: OverlapConfig = Field(default_factory=OverlapConfig)
    mining: MiningConfig = Field(default_factory=MiningConfig)
    model: ModelConfig = Field(default_factory=ModelConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)
    eval: EvalConfig = Field(default_factory=EvalConfig)


def _one_line(exc: ValidationError, source: str) -> ConfigError:
    """pydantic's multi-line report -> ``source: a.b = value: what is allowed`` (errors joined)."""
    parts = []
    for error in exc.errors(include_url=False):
        key = ".".join(str(p) for p in error["loc"])
        message = error["msg"].removeprefix("Value error, ")
        if not key or isinstance(error["input"], dict):  # a section's own validator names it
            parts.append(message)
        else:
            parts.append(f"{key} = {error['input']!r}: {message}")
    return ConfigError(f"{source}: {'; '.join(parts)}")


def validate_config(data: dict[str, Any], source: str = "config") -> HeliosConfig:
    """``HeliosConfig.model_validate`` with a one-line ConfigError naming the key and the bound."""
    try:
        return HeliosConfig.model_validate(data)
    except ValidationError as exc:
        raise _one_line(exc, source) from None


def _parse_value(text: str) -> Any:
    """YAML syntax for ``--set`` values: ``3``, ``1e-3``, ``true``, ``[40, 70]``, ``cpu``."""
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
    return validate_config(data, "config override" if len(overrides) == 1 else "config overrides")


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
            raise ValueError(
                f"config {path}: top level must be a mapping, found {type(raw).__name__}"
            )
        config = validate_config(raw, f"config {path}")
    return apply_overrides(config, overrides or [])


def dump_config(config: HeliosConfig) -> str:
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)


def write_config(config: HeliosConfig, path: str | Path) -> None:
    from helios_lpr.atomic import write_text

    write_text(path, dump_config(config))
