"""The training loop (NETWORK.md 9): Adam + MultiStepLR, pair batches, multistage backprop,
per-epoch validation, best/last checkpoints, exact resume, DDP.

Randomness is derived per step from (seed, epoch, step[, element, rank]): augmentation draws come
from fresh numpy Generators and dropout from a reseeded torch generator, so a run resumed from any
checkpoint repeats the uninterrupted run bit for bit, and a scan's augmentation does not depend on
how the batch is split across ranks.
"""

from __future__ import annotations

import csv
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from helios_lpr.config import HeliosConfig, write_config
from helios_lpr.losses import build_loss, masks_from_overlap
from helios_lpr.training import distributed
from helios_lpr.training.augmentation import AugmentConfig
from helios_lpr.training.checkpoint import restore_training, save_checkpoint, unwrap
from helios_lpr.training.multistage import multistage_step
from helios_lpr.training.prefetch import ScanLoader
from helios_lpr.training.sampler import PairBatchSampler

Validator = Callable[[nn.Module], dict[str, float]]  # model -> {"val_ar1": ...}

log = logging.getLogger(__name__)
# a run whose first step predicts more than this many hours gets a warning with the numbers
LONG_RUN_HOURS = 24.0


class PairData(Protocol):
    """A PairIndex: positives for the sampler, overlaps for the masks."""

    has_positive: np.ndarray

    def positives(self, i: int) -> tuple[np.ndarray, np.ndarray]: ...

    def overlap_block(self, indices: np.ndarray) -> np.ndarray: ...


class ScanData(Protocol):
    def load_many(self, indices: list[int]) -> list[np.ndarray]: ...  # (N_i, 3) in /100 units


@dataclass
class TrainData:
    pairs: PairData
    scans: ScanData


@dataclass
class LoopState:
    """Counters and logs carried by every training checkpoint."""

    global_step: int = 0
    epoch_sums: dict[str, float] | None = None
    epoch_steps: int = 0
    best_metric: float | None = None
    best_epoch: int | None = None
    epoch_rows: list[dict[str, Any]] | None = None
    step_rows: list[dict[str, Any]] | None = None

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def resolve_device(name: str) -> torch.device:
    """``train.device`` (auto | cpu | cuda | cuda:N) -> torch.device; ValueError when absent."""
    from helios_lpr.devices import resolve_device as resolve

    try:
        return resolve(name, allow_auto=True)
    except ValueError as exc:
        raise ValueError(f"train.device: {exc}") from None


def step_seed(*keys: int) -> int:
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])


def parameter_groups(
    model: nn.Module, lr: float, attention_lr_scale: float, assignment_lr_scale: float = 1.0
) -> list[dict]:
    """The rest of the model at `lr`, then one group per scaled part that the model has: the
    window attention (x attention_lr_scale) and SALAD's assignment, its score head and dustbin
    (x assignment_lr_scale). A scale of 1 adds no group."""
    from helios_lpr.model.aggregation import SALAD
    from helios_lpr.model.attention import LocalSphericalAttention

    modules = list(model.modules())
    attention = [
        p for m in modules if isinstance(m, LocalSphericalAttention) for p in m.parameters()
    ]
    assignment = [
        p for m in modules if isinstance(m, SALAD) for p in [*m.score.parameters(), m.dustbin]
    ]
    scaled = [
        (scale, {id(p) for p in params})
        for scale, params in ((attention_lr_scale, attention), (assignment_lr_scale, assignment))
        if scale != 1.0 and params
    ]
    taken = set().union(*(ids for _, ids in scaled))
    groups = [{"params": [p for p in model.parameters() if id(p) not in taken], "lr": lr}]
    for scale, ids in scaled:
        groups.append({"params": [p for p in model.parameters() if id(p) in ids], "lr": lr * scale})
    return groups


def build_optimizer(model: nn.Module, config: HeliosConfig) -> tuple[Any, Any]:
    cfg = config.train
    groups = parameter_groups(model, cfg.lr, cfg.attention_lr_scale, cfg.assignment_lr_scale)
    optimizer = torch.optim.Adam(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, cfg.milestones, gamma=cfg.gamma)
    return optimizer, scheduler


class Trainer:
    """One training run in `run_dir`; `fit()` runs it to the configured number of epochs."""

    def __init__(
        self,
        model: nn.Module,
        config: HeliosConfig,
        data: TrainData,
        run_dir: str | Path,
        validate: Validator | None = None,
        progress: bool = True,
        device: torch.device | None = None,
    ) -> None:
        self.config = config
        self.cfg = config.train
        self.data = data
        self.run_dir = Path(run_dir)
        self.validate = validate
        self.progress = progress
        self.dist = distributed.current()
        self.device = device or resolve_device(self.cfg.device)
        self.model = distributed.wrap(model.to(self.device), self.device, self.dist)
        self.optimizer, self.scheduler = build_optimizer(model, config)
        self.sampler = PairBatchSampler(
            data.pairs, self.cfg.batch_size, self.cfg.seed, max_batches=self.cfg.steps_per_epoch
        )
        warn_batch_exceeds_split(self.cfg.batch_size, int(np.sum(data.pairs.has_positive)))
        self.loss_fn = build_loss(config.loss)
        self.augment = AugmentConfig(
            block_scale=tuple(self.cfg.block_scale), scan_yaw_deg=self.cfg.scan_yaw_deg
        )
        self.loader = ScanLoader(
            data.scans, self.augment if self.cfg.augment else None, self.cfg.workers
        )
        self.state = LoopState(epoch_sums={}, epoch_rows=[], step_rows=[])
        self._bn_scans: list[np.ndarray] | None = None  # train.bn_recalibrate_scans, loaded once
        self.data_root: str | None = None  # recorded in checkpoints so --resume can find the data
        from helios_lpr.model.precision import amp_enabled, bf16_autocast

        self.amp = amp_enabled(self.cfg.amp, self.device)  # bf16 autocast (train.amp)
        self.autocast: Callable[[], Any] = lambda: bf16_autocast(self.device, self.amp)

    # -- checkpoints ---------------------------------------------------------------------------
    @property
    def last_path(self) -> Path:
        return self.run_dir / "last.safetensors"

    def save_last(self) -> None:
        if not self.dist.is_main:
            return
        state = {
            "sampler": self.sampler.state_dict(),
            "loop": self.state.to_json(),
            "data": self.data_root,
        }
        save_checkpoint(
            self.last_path, self.model, self.config, self.optimizer, self.scheduler, state
        )

    def resume(self) -> None:
        """Continue from run_dir/last.safetensors (weights, optimizer, scheduler, sampler, logs)."""
        state = restore_training(self.last_path, self.model, self.optimizer, self.scheduler)
        missing = [key for key in ("sampler", "loop") if key not in state]
        if missing:
            raise ValueError(
                f"checkpoint {self.last_path} holds no {' or '.join(missing)} state; cannot resume"
            )
        try:
            self.sampler.load_state_dict(state["sampler"])
            self.state = LoopState(**state["loop"])
        except (KeyError, TypeError) as exc:
            raise ValueError(
                f"checkpoint {self.last_path}: unreadable sampler/loop state ({exc!r}); "
                "cannot resume"
            ) from None
        self._write_logs()

    # -- one step ------------------------------------------------------------------------------
    def train_step(self, batch: list[int]) -> dict[str, float]:
        epoch, position = self.sampler.epoch, self.sampler.position - 1
        seed = self.cfg.seed
        pairs = self.data.pairs
        ov = pairs.overlap_block(np.asarray(batch, dtype=np.int64))  # (B, B)
        mining = self.config.mining
        masks = masks_from_overlap(ov, batch, mining.positive_overlap, mining.negative_overlap)
        mine = distributed.share(list(range(len(batch))), self.dist)  # batch positions of this rank
        # Loaded and augmented in train.workers processes; the draws depend on (seed, epoch,
        # step, batch position) only, not on the rank or the worker.
        scans = self.loader([batch[p] for p in mine], mine, (seed, epoch, position))
        points = [torch.from_numpy(np.ascontiguousarray(s)).to(self.device) for s in scans]
        torch.manual_seed(step_seed(seed, epoch, position, 3, self.dist.rank))  # dropout draws
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        loss, terms = multistage_step(
            self.model,
            points,
            self.loss_fn,
            masks.to(self.device),
            self.cfg.chunk_size,
            self.autocast,
        )
        self.optimizer.step()
        distributed.average_buffers(self.model, self.dist)
        return {**terms, "loss": float(loss)}

    # -- logs ----------------------------------------------------------------------------------
    def _write_csv(self, name: str, rows: list[dict[str, Any]]) -> None:
        if not self.dist.is_main or not rows:
            return
        fields = list(dict.fromkeys(k for row in rows for k in row))
        tmp = self.run_dir / f".{name}.tmp"
        with tmp.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
        tmp.replace(self.run_dir / name)

    def _write_logs(self) -> None:
        self._write_csv("metrics.csv", self.state.epoch_rows or [])
        self._write_csv("steps.csv", self.state.step_rows or [])

    def _end_epoch(self, seconds: float, complete: bool) -> dict[str, Any]:
        steps = max(self.state.epoch_steps, 1)
        row: dict[str, Any] = {
            "epoch": self.sampler.epoch + 1,
            "steps": self.state.epoch_steps,
            "complete": complete,
            "lr": self.optimizer.param_groups[0]["lr"],
            **{k: v / steps for k, v in (self.state.epoch_sums or {}).items()},
            "seconds": round(seconds, 2),
        }
        validating = (
            self.validate is not None
            and self.dist.is_main
            and (
                not complete
                or (self.sampler.epoch + 1) % self.cfg.val_every == 0
                or self.sampler.epoch + 1 == self.cfg.epochs
            )
        )
        if validating:
            row.update(self._validated())
        elif self.cfg.bn_recalibrate_scans > 0 and self.dist.is_main:
            self.recalibrate_bn()  # the checkpoints below carry statistics of their weights
        distributed.barrier()
        if complete:
            self.scheduler.step()
            self.sampler.advance_epoch()
            self.state.epoch_sums, self.state.epoch_steps = {}, 0
        self.state.epoch_rows = [
            r for r in (self.state.epoch_rows or []) if r["epoch"] != row["epoch"]
        ] + [row]
        self._update_best(row)
        self.save_last()
        self._write_logs()
        return row

    def _validated(self) -> dict[str, float]:
        """The validators' metrics; with train.bn_recalibrate_scans, after re-estimating the BN
        running statistics with the current weights (and, with log_ema_metrics, the metrics of
        the running averages first, as ``<key>_ema``)."""
        model = unwrap(self.model)
        metrics: dict[str, float] = {}
        if self.cfg.bn_recalibrate_scans > 0:
            if self.cfg.log_ema_metrics:
                metrics.update({f"{k}_ema": v for k, v in self.validate(model).items()})
            self.recalibrate_bn()
        metrics.update(self.validate(model))
        return metrics

    def recalibrate_bn(self) -> None:
        """BN running statistics = the average batch statistics of the current weights over
        train.bn_recalibrate_scans fixed training scans, in batches of train.batch_size (chunks of
        chunk_size). Only buffers change: the next training step is the same as without it."""
        from helios_lpr.training.bn_stats import estimate_bn_statistics

        if self._bn_scans is None:
            n = len(self.data.pairs.has_positive)
            rng = np.random.default_rng([self.cfg.seed, 7])
            picked = rng.choice(n, size=min(self.cfg.bn_recalibrate_scans, n), replace=False)
            self._bn_scans = self.data.scans.load_many([int(i) for i in picked])
        estimate_bn_statistics(unwrap(self.model), self._bn_scans,
                               min(self.cfg.batch_size, self.cfg.chunk_size), self.device)

    def _validate_untrained(self) -> None:
        """Row "epoch 0": where the curve starts (it never becomes the best checkpoint)."""
        row: dict[str, Any] = {"epoch": 0, "steps": 0, "complete": True,
                               "lr": self.optimizer.param_groups[0]["lr"]}
        if self.validate is not None and self.dist.is_main:
            row.update(self._validated())
        distributed.barrier()
        self.state.epoch_rows = [row]
        self._write_logs()

    def _update_best(self, row: dict[str, Any]) -> None:
        metric = row.get("val_ar1")
        better = metric is not None and (
            self.state.best_metric is None or metric > self.state.best_metric
        )
        if metric is None and self.validate is None:
            better = True  # without validation, best = last
        if better and self.dist.is_main:
            self.state.best_metric, self.state.best_epoch = metric, row["epoch"]
            save_checkpoint(
                self.run_dir / "best.safetensors",
                self.model,
                self.config,
                state={"epoch": row["epoch"], "val_ar1": metric},
            )

    # -- the loop ------------------------------------------------------------------------------
    def fit(self, max_minutes: float | None = None) -> list[dict[str, Any]]:
        """Train until cfg.epochs (or the time budget); returns the per-epoch rows."""
        from tqdm import tqdm

        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.dist.is_main:  # the resolved config of this invocation (--resume may extend it)
            write_config(self.config, self.run_dir / "config.yaml")
        if not self.last_path.exists():
            # A resumable step-0 checkpoint before anything else: best.safetensors (written before
            # last at the end of an epoch) then never exists without a last.safetensors.
            self.save_last()
        budget_s = None if max_minutes is None else max_minutes * 60.0
        if self.cfg.val_before and self.state.global_step == 0 and not self.state.epoch_rows:
            self._validate_untrained()
        start = time.monotonic()
        first_step = self.state.global_step  # this invocation's first step is timed
        stop = self._steps_spent()
        while self.sampler.epoch < self.cfg.epochs and not stop:
            epoch_start = time.monotonic()
            total = len(self.sampler)
            bar = tqdm(
                total=total,
                initial=self.sampler.position,
                disable=not self.progress or not self.dist.is_main,
                desc=f"epoch {self.sampler.epoch + 1}/{self.cfg.epochs}",
            )
            for batch in self.sampler:
                step_start = time.monotonic()
                terms = self.train_step(batch)
                if self.state.global_step == first_step:
                    self._warn_if_long(time.monotonic() - step_start)
                self._record_step(terms)
                bar.update(1)
                bar.set_postfix(loss=f"{terms['loss']:.4f}")
                if self.state.global_step % self.cfg.checkpoint_every_steps == 0:
                    self.save_last()
                    self._write_logs()
                over = self._steps_spent() or (
                    budget_s is not None and time.monotonic() - start > budget_s
                )
                if distributed.any_rank(over, self.dist, self.device):  # ranks stop together
                    stop = True
                    break
            bar.close()
            row = self._end_epoch(time.monotonic() - epoch_start, complete=self.sampler.epoch_done)
            if self.progress and self.dist.is_main:
                tqdm.write(
                    " ".join(
                        f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                        for k, v in row.items()
                    )
                )
        self.loader.close()
        if self.dist.is_main:
            from helios_lpr.training.plot import plot_training_curves

            plot_training_curves(self.run_dir, self.run_dir / "curves.png")
        return list(self.state.epoch_rows or [])

    def planned_steps(self) -> int:
        """Optimiser steps this run will take, about: epochs x this epoch's batches, capped by
        max_steps (epochs differ by a batch or so)."""
        total = len(self.sampler) * self.cfg.epochs
        return min(total, self.cfg.max_steps) if self.cfg.max_steps is not None else total

    def _warn_if_long(self, step_s: float) -> None:
        if not self.dist.is_main:
            return
        hours = step_s * (self.planned_steps() - self.state.global_step) / 3600.0
        if hours > LONG_RUN_HOURS and self.cfg.max_minutes is None:
            log.warning(
                "train: the first step took %.0f s on %s (batch %d); the %d planned steps would "
                "take about %.0f h. Give a smaller --batch (e.g. 32 on a CPU), "
                "--set train.max_steps=N or --max-minutes M",
                step_s, self.device, self.cfg.batch_size, self.planned_steps(), hours,
            )

    def _steps_spent(self) -> bool:
        return self.cfg.max_steps is not None and self.state.global_step >= self.cfg.max_steps

    def _record_step(self, terms: dict[str, float]) -> None:
        self.state.global_step += 1
        self.state.epoch_steps += 1
        sums = self.state.epoch_sums if self.state.epoch_sums is not None else {}
        for key, value in terms.items():
            sums[key] = sums.get(key, 0.0) + value
        self.state.epoch_sums = sums
        row = {"step": self.state.global_step, "epoch": self.sampler.epoch + 1, **terms}
        if self.state.step_rows is None:
            self.state.step_rows = []
        self.state.step_rows.append(row)


def warn_batch_exceeds_split(batch_size: int, anchors: int) -> None:
    """The paper's batch of 2048 on a small split: one step per epoch over the whole split."""
    if batch_size > anchors:
        log.warning(
            "train.batch_size %d exceeds the %d training scans with a positive: every epoch is one "
            "step over the whole split (at most %d scans a batch). Give --batch (e.g. 32 on a CPU) "
            "for more than one step per epoch", batch_size, anchors, anchors,
        )


def train(
    config: HeliosConfig,
    data_root: str | Path,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    validate: bool = True,
) -> list[dict[str, Any]]:
    """`helios train`: cache overlaps/tuples of DATA/train (and DATA/val), build, train, checkpoint.

    Under torchrun every rank calls this; rank 0 prepares the caches and writes the run folder.
    """
    from helios_lpr.devices import apply_conv_backend, check_conv_backend
    from helios_lpr.model import build_model
    from helios_lpr.overlap.release import cache_release_pairs, release_cache_path, split_dirs
    from helios_lpr.training.dataset import ScanStore, cache_overlaps, cache_tuples, tuples_path
    from helios_lpr.training.validation import (
        SplitValidator,
        Validators,
        training_place_validator,
    )

    root = Path(data_root)
    train_root, val_root = split_dirs(root)  # train/ + val/, or the release's training/ + ...
    release = config.data.train_tuples
    device = resolve_device(config.train.device)
    check_conv_backend(config.model.conv_backend, device)  # before any cache is computed
    info = distributed.init_from_env(device.type)
    if info.enabled and device.type == "cuda":
        device = torch.device("cuda", info.local_rank)
    has_val = validate and val_root.is_dir()
    if info.is_main:  # one rank computes the caches, the others read them
        if release is not None:
            cache_release_pairs(release, train_root, config.mining, run_dir, progress)
        else:
            cache_tuples(train_root, config, progress)
        if has_val:
            cache_overlaps(val_root, config, progress)
        if validate and config.train.train_place and release is None:
            cache_overlaps(train_root, config, progress)  # train_ar1 reads the place's matrix
    distributed.barrier()
    from helios_lpr.overlap.mining import PairIndex

    pairs = PairIndex.load(
        release_cache_path(release, run_dir, config.mining)
        if release is not None
        else tuples_path(train_root, config.mining)
    )
    scans = ScanStore(train_root, pairs.scan_paths, config.data.scale_m)
    validator = None
    if info.is_main:  # the train_ar1 place's overlap matrix was cached with the tuples
        checks = ([SplitValidator(val_root, config, device, stride=config.train.val_stride)]
                  if has_val else [])
        if validate:
            checks.append(training_place_validator(train_root, config, device))
        checks = [c for c in checks if c is not None]
        validator = Validators(checks) if checks else None
    torch.manual_seed(config.train.seed)  # weight initialisation
    model = build_model(config.model.name, **config.model.overrides)
    apply_conv_backend(model, config.model.conv_backend, device)
    trainer = Trainer(model, config, TrainData(pairs, scans), run_dir, validator, progress, device)
    trainer.data_root = str(root.resolve())
    if resume:
        trainer.resume()
    try:
        return trainer.fit(config.train.max_minutes)
    finally:
        distributed.shutdown()
