"""Training curves of a run folder: loss per step and validation (and training-place) AR@1 per
epoch, as one PNG."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

LOSS_TERMS = ("loss", "tsap", "ps_guided", "sn_guided")  # drawn when present in steps.csv
SMOOTH_STEPS = 10  # running mean drawn over the raw per-step values (batches differ a lot)


def _read_csv(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def _column(rows: Sequence[Mapping[str, str]], key: str) -> np.ndarray:
    values = [float(r[key]) if r.get(key) not in (None, "") else np.nan for r in rows]
    return np.asarray(values, dtype=np.float64)


def _running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each step (fewer at the start)."""
    sums = np.cumsum(np.nan_to_num(values))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    shifted = np.concatenate([np.zeros(window), sums])[: len(values)]
    return (sums - shifted) / counts


def plot_training_curves(
    run_dirs: Mapping[str, str | Path] | str | Path,
    path: str | Path,
    reference_ar1: Mapping[str, float] | None = None,
) -> Path:
    """Write a PNG with the per-step training loss (left) and validation AR@1 per epoch (right).

    run_dirs: one run folder, or {label: run folder} to overlay several runs. reference_ar1:
    horizontal lines on the validation panel, e.g. {"untrained": 0.31, "SOLID": 0.35}.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    runs = {"": run_dirs} if isinstance(run_dirs, (str, Path)) else dict(run_dirs)
    fig = Figure(figsize=(10, 3.8))
    FigureCanvasAgg(fig)
    ax_loss, ax_val = fig.subplots(1, 2)
    for label, run in runs.items():
        steps = _read_csv(Path(run) / "steps.csv")
        epochs = _read_csv(Path(run) / "metrics.csv")
        if not steps and not epochs:
            raise ValueError(f"{run}: no steps.csv or metrics.csv (not a training run folder?)")
        prefix = f"{label} " if label else ""
        if steps:
            step = _column(steps, "step")
            for term in LOSS_TERMS if len(runs) == 1 else ("loss",):
                if term in steps[0]:
                    values = _column(steps, term)
                    line, = ax_loss.plot(step, values, lw=0.6, alpha=0.35)
                    ax_loss.plot(step, _running_mean(values, SMOOTH_STEPS), lw=1.6,
                                 color=line.get_color(), label=f"{prefix}{term}")
        for key, marker, name in (("val_ar1", "o-", "val"), ("train_ar1", "s--", "training place")):
            val = [r for r in epochs if r.get(key) not in (None, "")]
            if val:
                # x = optimiser steps done at the end of each epoch, so both panels share an axis
                done = np.cumsum(_column(epochs, "steps"))[[epochs.index(r) for r in val]]
                ax_val.plot(done, _column(val, key), marker, label=f"{prefix}{name} AR@1")
    for name, value in (reference_ar1 or {}).items():
        ax_val.axhline(value, ls="--", lw=1.0, color="grey")
        ax_val.annotate(name, (0.01, value), xycoords=("axes fraction", "data"), fontsize=8,
                        va="bottom", color="dimgrey")
    ax_loss.set(xlabel="optimiser step", ylabel="training loss",
                title=f"loss per step (thick: mean of {SMOOTH_STEPS})")
    ax_val.set(xlabel="optimiser step (end of epoch)", ylabel="AR@1",
               title="AR@1 (overlap > 0.5)")
    for ax in (ax_loss, ax_val):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(path)
    from helios_lpr.atomic import atomic_path

    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110)
    return out
