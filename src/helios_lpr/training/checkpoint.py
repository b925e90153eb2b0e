"""Resuming training from a checkpoint; the checkpoint format itself is
``helios_lpr.model.checkpoint`` (re-exported here for the old import path).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

import torch
from torch import nn

from helios_lpr.model.checkpoint import (  # noqa: F401 - the old import path
    FORMAT,
    load_model,
    model_state,
    read_checkpoint,
    save_checkpoint,
    unwrap,
)


def _load_weights(model: nn.Module, weights: dict[str, torch.Tensor], source: str) -> None:
    """load_state_dict(strict=True) with a one-line ValueError when the names or shapes differ."""
    expected, given = set(model.state_dict()), set(weights)
    if expected != given:
        missing, unexpected = sorted(expected - given), sorted(given - expected)
        raise ValueError(
            f"{source} does not fit the {type(model).__name__} being trained: "
            f"{len(missing)} weight(s) missing (e.g. {missing[:2]}), "
            f"{len(unexpected)} unexpected (e.g. {unexpected[:2]})"
        )
    try:
        model.load_state_dict(weights, strict=True)
    except RuntimeError as exc:  # same names, other shapes
        detail = next((ln.strip() for ln in str(exc).splitlines()[1:] if ln.strip()), str(exc))
        raise ValueError(
            f"{source} does not fit the {type(model).__name__} being trained: {detail}"
        ) from None


def restore_training(
    path: str | Path,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
) -> dict[str, Any]:
    """Load weights, optimizer and scheduler from a training checkpoint; return the loop state."""
    tensors, config, state = read_checkpoint(path)
    _load_weights(unwrap(model), model_state(tensors), f"checkpoint {path} (model "
                  f"{config.model.name!r})")
    if "optimizer" not in state or "scheduler" not in state:
        raise ValueError(f"checkpoint {path} holds no optimizer/scheduler state; cannot resume")
    optim: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, index, name = key.split(".", 2)
            optim.setdefault(int(index), {})[name] = value
    for index, values in state["optimizer"]["other"].items():
        optim.setdefault(int(index), {}).update(values)
    optimizer.load_state_dict({"state": optim, "param_groups": state["optimizer"]["param_groups"]})
    sched = dict(state["scheduler"])
    if "milestones" in sched:
        sched["milestones"] = Counter({int(k): int(v) for k, v in sched["milestones"]})
    scheduler.load_state_dict(sched)
    return {k: v for k, v in state.items() if k not in ("optimizer", "scheduler")}
