"""Weights-only safetensors files: loading them into a built model, and the shipped weights.

A weights file holds the model's state_dict tensors (fp32 or fp16; names as in ``state_dict()``,
or with the ``model.`` prefix of a training checkpoint, whose ``optim.*`` tensors are ignored) and,
when written by ``helios_lpr.model.checkpoint.export_weights``, metadata ``format``, ``model`` (the
registry name) and ``config``. An embedded config's model overrides (a converted checkpoint's
``authors_compat``) are honoured as ``load_model`` honours them (``weights_overrides``).
``weights="simhelipr"`` means the file shipped in the package,
``helios_lpr/weights/<model>-simhelipr.safetensors``.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from torch import nn

WEIGHTS_FORMAT = "helios-lpr-weights/1"
SHIPPED = ("simhelipr",)  # names of weight sets shipped in helios_lpr/weights/


def shipped_weights_path(model_name: str, weights: str = "simhelipr") -> Path:
    """Where the package keeps ``model_name``'s shipped ``weights`` (the file may not exist)."""
    package = Path(str(resources.files("helios_lpr")))
    return package / "weights" / f"{model_name}-{weights}.safetensors"


def resolve_weights(model_name: str, weights: str | Path) -> Path:
    """A shipped weight-set name or a file path -> an existing file; ValueError naming the path."""
    if str(weights) in SHIPPED:
        path = shipped_weights_path(model_name, str(weights))
        if not path.is_file():
            raise ValueError(
                f"no {weights!s} weights are shipped for {model_name!r} yet: expected {path} "
                "(train one and export it with helios_lpr.model.checkpoint.export_weights)"
            )
        return path
    path = Path(weights)
    if not path.is_file():
        raise ValueError(f"weights file {path} does not exist")
    return path


def read_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(state_dict tensors without the ``model.`` prefix, metadata) of a safetensors file."""
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    try:
        with safe_open(str(path), "pt") as handle:
            metadata = dict(handle.metadata() or {})
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}  # noqa: SIM118
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"weights file {path} is not a readable safetensors file: {exc}") from exc
    if any(key.startswith("model.") for key in tensors):  # a training checkpoint
        tensors = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
    return tensors, metadata


def read_metadata(path: str | Path) -> dict[str, str]:
    """The metadata of a safetensors file (no tensors read); ValueError naming the file."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), "pt") as handle:
            return dict(handle.metadata() or {})
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"weights file {path} is not a readable safetensors file: {exc}") from exc


def embedded_model(path: str | Path, metadata: dict[str, str]) -> tuple[str | None, dict[str, Any]]:
    """(model name, build_model overrides) that a weights file or checkpoint records in its
    embedded config (None, {} when it has none)."""
    if "config" not in metadata:
        return metadata.get("model"), {}
    try:
        model = json.loads(metadata["config"])["model"]
        return model["name"], dict(model.get("overrides") or {})
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"weights file {path}: unreadable embedded config ({exc})") from exc


def weights_overrides(
    model_name: str, weights: str | Path, overrides: dict[str, Any]
) -> dict[str, Any]:
    """The build_model overrides for ``weights``: the file's embedded ones (a converted
    checkpoint's ``authors_compat``, say) plus the caller's, as ``--checkpoint`` builds the model.

    Raises ValueError naming the file when it is for another model or a caller's override
    contradicts an embedded one.
    """
    path = resolve_weights(model_name, weights)
    named, embedded = embedded_model(path, read_metadata(path))
    if named is not None and named != model_name:
        raise ValueError(f"weights file {path} is for model {named!r}, not {model_name!r}")
    for key, value in overrides.items():
        if key in embedded and json.loads(json.dumps(value)) != embedded[key]:
            raise ValueError(
                f"weights file {path} was made with {key}={embedded[key]!r}; the override "
                f"{key}={value!r} contradicts it"
            )
    return {**embedded, **overrides}


def _mismatch_message(
    path: Path, model_name: str, expected: dict[str, torch.Tensor], given: dict[str, torch.Tensor]
) -> str | None:
    """One line naming the missing / unexpected keys and the shape mismatches, or None."""
    missing = sorted(set(expected) - set(given))
    unexpected = sorted(set(given) - set(expected))
    shapes = [
        f"{k} {tuple(given[k].shape)} vs {tuple(expected[k].shape)}"
        for k in sorted(set(expected) & set(given))
        if given[k].shape != expected[k].shape
    ]
    if not (missing or unexpected or shapes):
        return None

    def listed(label: str, items: list[str]) -> str:
        more = f" (+{len(items) - 5} more)" if len(items) > 5 else ""
        return f"{len(items)} {label}: {', '.join(items[:5])}{more}"

    parts = [
        listed(label, items)
        for label, items in (
            ("missing keys", missing),
            ("unexpected keys", unexpected),
            ("shape mismatches (file vs model)", shapes),
        )
        if items
    ]
    return f"weights file {path} does not fit model {model_name!r}: " + "; ".join(parts)


def load_weights(model: nn.Module, model_name: str, weights: str | Path) -> Path:
    """Load ``weights`` (a shipped name or a file) into ``model`` in place -> the file used.

    Tensors are cast to the dtype of the model's own (fp16 files load into fp32 models). Raises
    ValueError naming the file when its model name, keys or shapes do not fit.
    """
    path = resolve_weights(model_name, weights)
    tensors, metadata = read_weights(path)
    named, _ = embedded_model(path, metadata)
    if named is not None and named != model_name:
        raise ValueError(f"weights file {path} is for model {named!r}, not {model_name!r}")
    expected = model.state_dict()
    message = _mismatch_message(path, model_name, expected, tensors)
    if message is not None:
        raise ValueError(message)
    cast = {k: v.to(dtype=expected[k].dtype) for k, v in tensors.items()}
    model.load_state_dict(cast, strict=True)
    return path
