"""What a place database describes scans with: a handcrafted method or a model, and its identity.

The identity (method name plus where the weights came from) is stored in the database, so a
reopen with other weights is refused just as one with another method is.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from helios_lpr.io.fingerprint import file_sha256

UNTRAINED_SEED = 0  # torch seed of the untrained network a database gets without weights


@dataclass(frozen=True)
class PlaceMethod:
    """A describer (B clouds in metres -> (B, D) float32) and, for Scan Context, its own search."""

    name: str
    identity: str  # recorded in the database: name + weights (file hash, "simhelipr", untrained)
    describe: Callable[[list[np.ndarray]], np.ndarray]
    search: Callable[[np.ndarray, np.ndarray, int], tuple[np.ndarray, np.ndarray]] | None


def load_method(method: str, weights: str | Path | None = None) -> PlaceMethod:
    """``method``: a handcrafted method (``solid``, ``scancontext``) or a model name.

    ``weights`` (models only): ``None`` = the untrained network of torch seed 0 (the same in every
    process), ``"simhelipr"`` or a weights file as `build_model(name, weights=...)` takes them, or
    a checkpoint file / run folder of `helios train` (its embedded model config is used and its
    model name must be ``method``).
    """
    from helios_lpr.handcrafted import METHODS

    if method in METHODS:
        if weights is not None:
            raise ValueError(f"method {method!r} is handcrafted and takes no weights")
        return _handcrafted(method, METHODS[method])
    from helios_lpr.model import list_models

    if method not in list_models():
        raise ValueError(
            f"unknown place method {method!r}; choose a handcrafted one "
            f"({', '.join(sorted(METHODS))}) or a model ({', '.join(list_models())})"
        )
    model, identity = _model(method, weights)
    return PlaceMethod(method, identity, _model_describer(model), None)


def _handcrafted(name: str, method: Any) -> PlaceMethod:
    from helios_lpr.evaluation.descriptors import handcrafted_describer, method_retriever

    retriever = method_retriever(method)
    search = retriever.search if retriever is not None else None
    return PlaceMethod(name, name, handcrafted_describer(method), search)


def _model_describer(model: Any) -> Callable[[list[np.ndarray]], np.ndarray]:
    from helios_lpr.inference import describe
    from helios_lpr.model.fuse import fused_if_helios

    model = fused_if_helios(model)  # BN, lateral and top convs folded (model/fuse.py)

    def run(scans_m: list[np.ndarray]) -> np.ndarray:
        # a fresh generator per call: a scan's descriptor never depends on earlier calls
        return describe(model, scans_m, rng=np.random.default_rng(0))

    return run


def _model(name: str, weights: str | Path | None) -> tuple[Any, str]:
    """(model in eval mode, identity) for a registry name and a weights argument."""
    import torch

    from helios_lpr.model import build_model

    if weights is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(UNTRAINED_SEED)
            model = build_model(name)
        return model.eval(), f"{name} untrained (torch seed {UNTRAINED_SEED})"
    checkpoint = _checkpoint_file(weights)
    if checkpoint is not None and _is_training_checkpoint(checkpoint):
        return _from_checkpoint(name, checkpoint), f"{name} sha256:{file_sha256(checkpoint)}"
    model = build_model(name, weights=str(weights))  # "simhelipr" or a weights-only file
    source = f"sha256:{file_sha256(checkpoint)}" if checkpoint is not None else str(weights)
    return model.eval(), f"{name} {source}"


def _checkpoint_file(weights: str | Path) -> Path | None:
    """A file, or a run folder's best (else last) checkpoint; None for a name like simhelipr."""
    from helios_lpr.model.checkpoint import checkpoint_in

    path = Path(weights)
    return checkpoint_in(path) if path.is_dir() or path.is_file() else None


def _is_training_checkpoint(path: Path) -> bool:
    """True for a `helios train` checkpoint (safetensors with the embedded config)."""
    from helios_lpr.model.checkpoint import FORMAT

    try:
        from safetensors import safe_open

        with safe_open(str(path), "pt") as handle:
            return (handle.metadata() or {}).get("format") == FORMAT
    except Exception:  # noqa: BLE001 - not a safetensors file: build_model reports it
        return False


def _from_checkpoint(name: str, path: Path) -> Any:
    from helios_lpr.model.checkpoint import load_model, read_checkpoint

    _, config, _ = read_checkpoint(path)
    if config.model.name != name:
        raise ValueError(
            f"checkpoint {path} holds model {config.model.name!r}, not the method {name!r}"
        )
    return load_model(path)
