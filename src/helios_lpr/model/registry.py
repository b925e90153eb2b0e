"""Model registry: one explicit dict from name to constructor (timm-style, no discovery).

Constructors are referenced lazily (module path + function name) so that listing models imports
nothing heavy. Add a model by adding one line to ``MODELS``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from torch import nn


def _lazy(module: str, function: str, **defaults: Any) -> Callable[..., nn.Module]:
    """Constructor that imports ``module.function`` on first call and applies ``defaults``."""

    def construct(**overrides: Any) -> nn.Module:
        builder = getattr(importlib.import_module(module), function)
        return builder(**{**defaults, **overrides})

    arguments = ", ".join(f"{k}={v!r}" for k, v in defaults.items())
    construct.__qualname__ = construct.__name__ = f"{function}({arguments})"
    return construct


_helios = partial(_lazy, "helios_lpr.model.helios_net", "build_helios")

# HeLiOS (m, l, e) = (64, 128, 256) -> 8448-d; HeLiOS-S (8, 32, 0) -> 256-d (NETWORK.md 4).
HELIOS_PRESETS: dict[str, dict[str, int]] = {
    "helios": {"num_clusters": 64, "cluster_dim": 128, "token_dim": 256},
    "helios-s": {"num_clusters": 8, "cluster_dim": 32, "token_dim": 0},
}

MODELS: dict[str, Callable[..., nn.Module]] = {  # name -> constructor(**overrides)
    **{name: _helios(**preset) for name, preset in HELIOS_PRESETS.items()},
    # Baselines of Table I (issue 8, PROTOCOL.md 5), helios_lpr/model/baselines/.
    "minkloc3dv2": _lazy("helios_lpr.model.baselines.minkloc3dv2", "build_minkloc3dv2"),
    "pointnetvlad": _lazy("helios_lpr.model.baselines.pointnetvlad", "PointNetVLAD"),
    "logg3d": _lazy("helios_lpr.model.baselines.logg3d", "LoGG3DNet"),
    "casspr": _lazy("helios_lpr.model.baselines.casspr", "CASSPR"),
    "crossloc3d": _lazy("helios_lpr.model.baselines.crossloc3d", "CrossLoc3D"),
}

# Short names of the paper's (m, l, e) triple, accepted as overrides of the HeLiOS presets.
_HELIOS_ALIASES = {"m": "num_clusters", "l": "cluster_dim", "e": "token_dim"}


def list_models() -> list[str]:
    """Registered model names, sorted."""
    return sorted(MODELS)


def build_model(name: str, weights: str | Path | None = None, **overrides: Any) -> nn.Module:
    """A model by registry name; ``overrides`` are keyword arguments of its constructor.

    ``weights``: None (random initialisation), ``"simhelipr"`` (the weights shipped in
    ``helios_lpr/weights/<name>-simhelipr.safetensors``) or a safetensors file (fp32 or fp16, see
    ``helios_lpr.model.weights``); weights that do not fit raise ValueError naming the file. A
    file's embedded config overrides (e.g. ``authors_compat`` of a converted checkpoint) are
    applied, as ``load_model`` applies them; a contradicting override raises ValueError.

    Example: ``build_model("helios", m=32, l=64, e=0)`` is the (32, 64, 0) ablation (2048-d).
    """
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; available: {', '.join(list_models())}")
    if name.startswith("helios"):
        for short, full in _HELIOS_ALIASES.items():
            if short in overrides:
                if full in overrides:
                    raise ValueError(f"give either {short!r} or {full!r}, not both")
                overrides[full] = overrides.pop(short)
    if weights is not None:  # the file's embedded overrides (authors_compat, ...) build it
        from helios_lpr.model.weights import weights_overrides

        overrides = weights_overrides(name, weights, overrides)
    try:
        model = MODELS[name](**overrides)
    except TypeError as exc:  # unknown keyword: name the model in the message
        raise ValueError(
            f"cannot build {name!r} with overrides {sorted(overrides)}: {exc}"
        ) from exc
    if weights is not None:
        from helios_lpr.model.weights import load_weights

        load_weights(model, name, weights)
    return model
