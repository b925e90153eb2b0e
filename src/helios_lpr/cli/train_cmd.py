"""`helios train`: train a model on a simulated or benchmark dataset root (train/ + val/ splits)."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from helios_lpr.cli.app import app, fail
from helios_lpr.cli.options import DEVICE_HELP, device_or_fail


@app.command("train")
def train_cmd(
    data: Path | None = typer.Option(
        None,
        "--data",
        help="Dataset root with train/ (and val/) splits; default: the resumed run's.",
    ),
    out: Path | None = typer.Option(None, "--out", help="Run folder to create (RUN)."),
    model: str | None = typer.Option(None, "--model", help="Model name, e.g. helios-s, helios."),
    epochs: int | None = typer.Option(None, "--epochs", help="Number of epochs (train.epochs)."),
    batch: int | None = typer.Option(
        None,
        "--batch",
        min=2,
        help="Scans per optimiser step (train.batch_size; default the paper's 2048, which on a "
        "CPU takes minutes a step: 32 trains there).",
    ),
    max_minutes: float | None = typer.Option(
        None,
        "--max-minutes",
        help="Wall-clock budget (train.max_minutes, >= 0); the run stops cleanly at the next step.",
    ),
    tuples: Path | None = typer.Option(
        None,
        "--tuples",
        help="Tuples as released (data.train_tuples): training.pickle, one overlap matrix of the "
        "whole split (overlap_matrix_training.txt / .npz) or a tuples .npz; default: mined from "
        "DATA/train/overlap_<Place>.npz.",
    ),
    device: str | None = typer.Option(
        None, "--device", help=f"{DEVICE_HELP} Default: train.device (auto)."
    ),
    config: Path | None = typer.Option(None, "--config", help="YAML config to start from."),
    set_: list[str] = typer.Option([], "--set", help="Override, e.g. --set train.lr=3e-4"),
    resume: Path | None = typer.Option(
        None, "--resume", help="Continue the run in this folder from its last.safetensors."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Train with multistage backprop, validate AR@1 each epoch, keep best/last checkpoints.

    Missing overlap matrices (DATA/<split>/overlap_<Place>.npz) and tuples (DATA/train/tuples.npz)
    are computed and cached first. RUN receives config.yaml, last.safetensors, best.safetensors,
    metrics.csv (one row per epoch: loss terms, lr, val_ar1), steps.csv (one row per step) and
    curves.png (loss per step, validation AR@1 per epoch).

    Examples:\n
      helios train --data data --model helios-s --epochs 80 --out runs/helios-s\n
      helios train --data data --out runs/quick --max-minutes 5 --batch 256\n
      helios train --data data --out runs/cpu --batch 32 --set train.train_place=auto
      --set train.bn_recalibrate_scans=256   (on a CPU: AR@1 on the first training place as
      train_ar1; BN statistics of the current weights in every checkpoint, docs/RESULTS.md 9)\n
      helios train --data data --out runs/steps --set train.max_steps=500   (load-independent)\n
      helios train --data data --out runs/ablation --set loss.kind=triplet_both\n
      helios train --resume runs/helios-s --epochs 100\n
      helios train --data data --tuples data/training.pickle --device cuda --out runs/release
      (the authors' release: data/training/ + data/validation/, no per-place matrices)\n
      helios train --data data --tuples data/overlap_matrix_training.txt --out runs/release\n
      torchrun --no-python --nproc_per_node=2 helios train --data data --out runs/ddp
    """
    from helios_lpr.config import load_config

    overrides = list(set_)
    if model is not None:
        overrides.append(f"model.name={model}")
    if epochs is not None:
        overrides.append(f"train.epochs={epochs}")
    if batch is not None:
        overrides.append(f"train.batch_size={batch}")
    if max_minutes is not None:
        overrides.append(f"train.max_minutes={max_minutes}")
    if device is not None:
        device_or_fail(device)
        overrides.append(f"train.device={device}")
    if tuples is not None:
        if not tuples.is_file():
            fail(f"--tuples {tuples}: file not found")
        overrides.append(f"data.train_tuples={tuples.resolve()}")
    try:
        if resume is not None:
            run_dir, cfg, data = _resumed(resume, out, data, config, overrides)
        else:
            if data is None or out is None:
                fail("give --data and --out (or --resume RUN)")
            _check_new_run_folder(out)
            cfg, run_dir = load_config(config, overrides), out
        _train(cfg, data, run_dir, resume is not None, progress)
    except ValueError as exc:
        fail(str(exc))


# What a run folder holds once training has started (config.yaml alone is harmless to rewrite).
RUN_FILES = ("last.safetensors", "best.safetensors", "metrics.csv", "steps.csv")


def _check_new_run_folder(out: Path) -> None:
    """Refuse to start a run in a folder holding another run's checkpoints or logs (it would
    overwrite them)."""
    found = [name for name in RUN_FILES if (out / name).exists()]
    if not found:
        return
    if (out / "last.safetensors").exists():
        raise ValueError(f"{out} already holds a run ({', '.join(found)}); use --resume {out} "
                         "or another --out")
    raise ValueError(
        f"{out} already holds {', '.join(found)} of a run that stopped before its first "
        f"resumable checkpoint; training here would overwrite them: give another --out, or move "
        f"those files away first"
    )


def _resumable(run: Path) -> Path:
    """``run/last.safetensors``; a clear error (what is there, what to do) when it is missing."""
    last = run / "last.safetensors"
    if last.exists():
        return last
    if not run.is_dir():
        raise ValueError(f"{run}: run folder does not exist (checkpoint {last} does not exist)")
    found = [name for name in RUN_FILES if (run / name).exists()]
    if not found:
        raise ValueError(f"checkpoint {last} does not exist: {run} holds no run to resume")
    keep = (
        f"; {run}/best.safetensors still works with `helios evaluate --checkpoint {run}`"
        if "best.safetensors" in found
        else ""
    )
    raise ValueError(
        f"{run}: no last.safetensors to resume from (it holds {', '.join(found)}: the run stopped "
        "before its first resumable checkpoint, and best.safetensors carries no optimizer or "
        f"sampler state){keep}. To train again, give another --out (or move these files away "
        "first)"
    )


def _resumed(
    run: Path, out: Path | None, data: Path | None, config: Path | None, overrides: list[str]
):
    """(run folder, config, data root) of a resumed run: its config plus --epochs etc."""
    from helios_lpr.config import apply_overrides
    from helios_lpr.training.checkpoint import read_checkpoint

    if config is not None or (out is not None and out != run):
        raise ValueError("--resume continues RUN as configured; --config and --out do not apply")
    _, saved, state = read_checkpoint(_resumable(run))
    cfg = apply_overrides(saved, overrides)
    if cfg.model != saved.model:
        raise ValueError(
            f"--resume continues {run}'s model {saved.model.name!r} {saved.model.overrides}; "
            f"--model/--set model.* would train {cfg.model.name!r} {cfg.model.overrides} "
            "(start it with another --out)"
        )
    data = data or (Path(state["data"]) if state.get("data") else None)
    if data is None:
        raise ValueError(f"{run}: the checkpoint does not name its dataset; give --data")
    return run, cfg, data


def _train(cfg, data: Path, run_dir: Path, resume: bool, progress: bool) -> None:
    from helios_lpr.training.loop import train

    rows = train(cfg, data, run_dir, resume=resume, progress=progress)
    # Under torchrun every rank returns its rows; only rank 0 validated, and one line is enough.
    if rows and int(os.environ.get("RANK", "0")) == 0:
        last = rows[-1]
        val = f", val AR@1 {last['val_ar1']:.3f}" if "val_ar1" in last else ""
        typer.echo(f"{run_dir}: epoch {last['epoch']}, loss {last['loss']:.4f}{val}")
