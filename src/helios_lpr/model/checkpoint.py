"""Our checkpoint and weights file formats: safetensors files, never unpickled.

The serving and converting code (``describe``, ``evaluate``, ``places``, ``convert-weights``) reads
and writes these files without importing ``helios_lpr.training`` (whose ``checkpoint`` and
``export`` modules re-export what is here).

Checkpoint tensors: `model.<name>` (weights and buffers) and, for training checkpoints,
`optim.<param>.<key>` (Adam moments and step counts). Metadata (JSON strings): `format`, `config`
(the resolved HeliosConfig) and `state` (optimizer param groups, scheduler, sampler, loop
counters; a converted checkpoint's provenance). A file is written to a temporary name and moved
into place with os.replace, so a kill never leaves a torn one.

Weights-only export (``export_weights``): the model tensors of a checkpoint (no optimizer state),
floating-point ones as fp16 (integer buffers such as BN's ``num_batches_tracked`` keep their
dtype), with ``format``, ``model`` and ``config`` metadata; ``build_model(name, weights=out)``
loads the file back.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import torch
from torch import nn

from helios_lpr.atomic import atomic_path
from helios_lpr.model.weights import WEIGHTS_FORMAT

FORMAT = "helios-lpr-checkpoint/1"


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside DistributedDataParallel (or the model itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def _optimizer_tensors(optimizer: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], Any]:
    state = optimizer.state_dict()
    tensors, other = {}, {}
    for index, values in state["state"].items():
        for key, value in values.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim.{index}.{key}"] = value
            else:
                other.setdefault(str(index), {})[key] = value
    return tensors, {"param_groups": state["param_groups"], "other": other}


def _scheduler_json(scheduler: Any) -> dict[str, Any]:
    state = dict(scheduler.state_dict())
    if isinstance(state.get("milestones"), Counter):  # int keys do not survive JSON
        state["milestones"] = sorted(state["milestones"].items())
    return state


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    config: Any,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    state: dict[str, Any] | None = None,
) -> None:
    """Write weights + resolved config (+ optimizer/scheduler/loop state) to `path` atomically."""
    from safetensors.torch import save_file

    path = Path(path)
    tensors = {f"model.{k}": v for k, v in unwrap(model).state_dict().items()}
    meta_state: dict[str, Any] = dict(state or {})
    if optimizer is not None:
        optim_tensors, meta_state["optimizer"] = _optimizer_tensors(optimizer)
        tensors.update(optim_tensors)
    if scheduler is not None:
        meta_state["scheduler"] = _scheduler_json(scheduler)
    # safetensors wants contiguous, unshared CPU tensors.
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    metadata = {
        "format": FORMAT,
        "config": json.dumps(config.model_dump(mode="json")),
        "state": json.dumps(meta_state),
    }
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], Any, dict[str, Any]]:
    """(tensors, HeliosConfig, state) of a checkpoint; raises ValueError naming the file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from helios_lpr.config import validate_config

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    try:
        from safetensors import safe_open

        with safe_open(str(path), "pt") as handle:
            metadata = handle.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"checkpoint {path} is not a readable safetensors file: {exc}") from exc
    if metadata.get("format") != FORMAT:
        raise ValueError(
            f"checkpoint {path}: format {metadata.get('format')!r}, expected {FORMAT!r}"
        )
    try:
        config = validate_config(json.loads(metadata["config"]), "embedded config")
        state = json.loads(metadata.get("state", "{}"))
    except (KeyError, ValueError) as exc:
        raise ValueError(f"checkpoint {path}: bad embedded config or state: {exc}") from exc
    _check_finite(path, tensors)
    return tensors, config, state


def _check_finite(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    """Refuse NaN/inf weights (a diverged run): the model would describe every scan as NaN."""
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise ValueError(
                f"checkpoint {path}: tensor {name} holds {bad} NaN/inf values of "
                f"{tensor.numel()}; refusing to load it (did training diverge?)"
            )


def model_state(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}


def load_model(path: str | Path, device: str | torch.device = "cpu") -> nn.Module:
    """Rebuild a checkpoint's model from its embedded config and load the weights (eval mode)."""
    from helios_lpr.model import build_model

    tensors, config, _ = read_checkpoint(path)
    model = build_model(config.model.name, **config.model.overrides)
    try:
        model.load_state_dict(model_state(tensors), strict=True)
    except RuntimeError as exc:
        raise ValueError(
            f"checkpoint {path} does not match model {config.model.name!r}: {exc}"
        ) from exc
    return model.to(device).eval()


def checkpoint_in(run_or_checkpoint: str | Path) -> Path:
    """A run folder -> its best.safetensors (else last.safetensors); a file stays as it is."""
    path = Path(run_or_checkpoint)
    if path.is_dir():
        for name in ("best.safetensors", "last.safetensors"):
            if (path / name).is_file():
                return path / name
        raise ValueError(f"{path}: no best.safetensors or last.safetensors in this run folder")
    return path


def export_weights(
    run_or_checkpoint: str | Path, out: str | Path, dtype: torch.dtype = torch.float16
) -> Path:
    """Write the weights of a run folder or checkpoint to ``out`` (atomically) -> ``out``."""
    from safetensors.torch import save_file

    source = checkpoint_in(run_or_checkpoint)
    tensors, config, _ = read_checkpoint(source)
    weights = {
        name: (t.to(dtype) if t.is_floating_point() else t).contiguous()
        for name, t in model_state(tensors).items()
    }
    metadata = {
        "format": WEIGHTS_FORMAT,
        "model": config.model.name,
        "config": json.dumps(config.model_dump(mode="json")),
        "source": source.name,
        "dtype": str(dtype).removeprefix("torch."),
    }
    out = Path(out)
    with atomic_path(out) as tmp:
        save_file(weights, str(tmp), metadata=metadata)
    return out
