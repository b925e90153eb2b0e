"""Convert the authors' released checkpoints (minwoo0611/HeLiOS, MinkowskiEngine + sptr) to ours.

The authors' model (``models/model_factory.py``, ``models/helios.py``, ``models/heliosfn.py``,
``models/layers/transformer_block.py``, ``models/layers/transformer.py``) names its tensors
``backbone.conv0.kernel``, ``backbone.blocks.1.0.atten.attn.relative_pos_query_table_sphere``,
``agg.score.3.weight``, ...; docs/CONVERT_WEIGHTS.md lists the whole mapping. This module derives
the authors' name of every tensor of our network (``authors_name``), so a checkpoint is checked
name by name against the network it is loaded into, and converts the values:

- sparse-conv kernels (K, C_in, C_out): MinkowskiEngine enumerates the kernel offsets with x
  fastest, ours (``sparse.cube_offsets``, the k2 offset 4 dx + 2 dy + dz) with z fastest, so the
  kernel index is permuted; a 1x1 kernel may come as (C_in, C_out);
- SALAD's 1x1 Conv1d weights (C_out, C_in, 1) become our Linear weights (C_out, C_in);
- everything else (BatchNorm incl. running stats and num_batches_tracked, qkv, projection,
  relative-position tables, GeM's p, the dustbin) keeps its shape.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from helios_lpr.model.sparse import SparseConv, SparseConvTranspose

# Presets the authors released (weights/HeLiOS.pth, weights/HeLiOS-S.pth) -> our registry names.
AUTHORS_MODELS = ("helios", "helios-s")
# Largest magnitude a converted tensor may hold: export_weights stores float16.
FLOAT16_MAX = float(torch.finfo(torch.float16).max)
# Keys under which a checkpoint may nest its state dict.
_NESTING_KEYS = ("state_dict", "model_state_dict", "model", "net", "weights")

# Our attention parameter names (relative to ...attention.) -> the authors' (relative to ...attn.).
_ATTENTION_NAMES = {
    "qkv.weight": "qkv.weight",
    "qkv.bias": "qkv.bias",
    "proj.weight": "proj.weight",
    "proj.bias": "proj.bias",
    "cubic_rpe.query": "relative_pos_query_table",
    "cubic_rpe.key": "relative_pos_key_table",
    "cubic_rpe.value": "relative_pos_value_table",
    "spherical_rpe.query": "relative_pos_query_table_sphere",
    "spherical_rpe.key": "relative_pos_key_table_sphere",
    "spherical_rpe.value": "relative_pos_value_table_sphere",
}

# (our name pattern, the authors' name template); the first full match wins.
_RULES: tuple[tuple[str, str], ...] = (
    (r"backbone\.stem\.0\.weight", "backbone.conv0.kernel"),
    (r"backbone\.stem\.1\.(?P<p>\w+)", "backbone.bn0.bn.{p}"),
    (r"backbone\.down\.(?P<i>\d+)\.0\.weight", "backbone.convs.{i}.kernel"),
    (r"backbone\.down\.(?P<i>\d+)\.1\.(?P<p>\w+)", "backbone.bn.{i}.bn.{p}"),
    (r"backbone\.blocks\.(?P<i>\d+)\.(?P<j>\d+)\.conv(?P<c>\d)\.weight",
     "backbone.blocks.{i}.{j}.conv{c}.kernel"),
    (r"backbone\.blocks\.(?P<i>\d+)\.(?P<j>\d+)\.norm(?P<c>\d)\.(?P<p>\w+)",
     "backbone.blocks.{i}.{j}.norm{c}.bn.{p}"),
    (r"backbone\.blocks\.(?P<i>\d+)\.(?P<j>\d+)\.shortcut\.0\.weight",
     "backbone.blocks.{i}.{j}.downsample.0.kernel"),
    (r"backbone\.blocks\.(?P<i>\d+)\.(?P<j>\d+)\.shortcut\.1\.(?P<p>\w+)",
     "backbone.blocks.{i}.{j}.downsample.1.bn.{p}"),
    (r"backbone\.blocks\.(?P<i>\d+)\.(?P<j>\d+)\.mixer\.attention\.(?P<a>.+)",
     "backbone.blocks.{i}.{j}.atten.attn.{a}"),
    (r"backbone\.top\.weight", "backbone.conv1x1.0.kernel"),
    (r"backbone\.up\.(?P<i>\d+)\.weight", "backbone.tconvs.{i}.kernel"),
    # lateral i is the authors' conv1x1[i + 1] (their conv1x1[0] is our `top`)
    (r"backbone\.laterals\.(?P<i>\d+)\.0\.weight", "backbone.conv1x1.{i1}.kernel"),
    (r"backbone\.laterals\.(?P<i>\d+)\.1\.attention\.(?P<a>.+)",
     "backbone.attentions.{i}.attn.{a}"),
    (r"aggregator\.gem\.p", "pooling.p"),
    (r"aggregator\.dustbin", "agg.dust_bin"),
    (r"aggregator\.(?P<rest>(token_features|cluster_features|score)\..+)", "agg.{rest}"),
)
# Tensors the authors' model always has but ours builds only with a global token (e > 0): their
# HeLiOS-S still carries GeM and the token MLP.
_TOKEN_KEYS = re.compile(r"pooling\.p|agg\.token_features\.\d+\.(weight|bias)")


def authors_name(ours: str) -> str:
    """Our state-dict key -> the key of the same tensor in the authors' checkpoint.

    Raises ValueError for a key the authors' network has no counterpart of (e.g. an ablation's
    ECA layer).
    """
    for pattern, template in _RULES:
        match = re.fullmatch(pattern, ours)
        if match is None:
            continue
        groups = match.groupdict()
        if "a" in groups:
            if groups["a"] not in _ATTENTION_NAMES:
                break
            groups["a"] = _ATTENTION_NAMES[groups["a"]]
        if "i" in groups:
            groups["i1"] = str(int(groups["i"]) + 1)
        return template.format(**groups)
    raise ValueError(f"our tensor {ours!r} has no counterpart in the authors' HeLiOS checkpoints")


def me_to_ours_kernel(kernel: torch.Tensor, kernel_size: int) -> torch.Tensor:
    """MinkowskiEngine kernel (K, C_in, C_out), offsets x fastest -> ours (K, C_in, C_out), z
    fastest. A 1x1 kernel (C_in, C_out) gets its offset axis back."""
    if kernel_size == 1 and kernel.ndim == 2:
        return kernel[None]
    k = kernel_size
    if kernel.ndim != 3 or kernel.shape[0] != k**3:
        return kernel  # the shape check reports it
    c_in, c_out = kernel.shape[1:]
    # ME index ix + k iy + k^2 iz: reshaped (iz, iy, ix); ours ix k^2 + iy k + iz: (ix, iy, iz)
    return kernel.reshape(k, k, k, c_in, c_out).permute(2, 1, 0, 3, 4).reshape(k**3, c_in, c_out)


@dataclass
class ConversionReport:
    """What a conversion did: dropped tensors and the source's layout."""

    source: str
    converted: int = 0
    dropped: list[str] = field(default_factory=list)  # authors' tensors our preset does not use


class CheckpointMismatch(ValueError):
    """The checkpoint's tensors do not fit the network: names the missing, unexpected and
    mis-shaped keys."""


def _kernel_sizes(model: nn.Module) -> dict[str, int]:
    """State-dict key of every sparse-conv weight -> its kernel size."""
    sizes = {}
    for name, module in model.named_modules():
        if isinstance(module, SparseConv):
            sizes[f"{name}.weight"] = module.kernel_size
        elif isinstance(module, SparseConvTranspose):
            sizes[f"{name}.weight"] = 2
    return sizes


def _convert_value(
    value: torch.Tensor, target: torch.Tensor, kernel_size: int | None
) -> torch.Tensor:
    if kernel_size is not None:
        value = me_to_ours_kernel(value, kernel_size)
    elif value.ndim == 3 and value.shape[-1] == 1 and target.ndim == 2:
        value = value[..., 0]  # Conv1d(C_in, C_out, 1) -> Linear
    return value.to(target.dtype)


def _listing(title: str, names: list[str], limit: int = 40) -> str:
    more = f", ... ({len(names) - limit} more)" if len(names) > limit else ""
    shown = ", ".join(names[:limit]) + more
    return f"{len(names)} {title}: {shown}"


def _tensor_problem(value: torch.Tensor, target: torch.Tensor | None) -> str | None:
    """Why a checkpoint tensor cannot be converted (None when it can)."""
    if value.is_meta:
        return "a meta tensor (no data)"
    if value.layout != torch.strided:
        return f"a {str(value.layout).removeprefix('torch.')} tensor, not a dense one"
    if value.is_complex():
        return f"dtype {str(value.dtype).removeprefix('torch.')}"
    if target is not None and value.is_floating_point() != target.is_floating_point():
        wanted = "floating point" if target.is_floating_point() else "integer"
        return f"dtype {str(value.dtype).removeprefix('torch.')}, not {wanted}"
    if not value.is_floating_point() or value.numel() == 0:
        return None
    finite = torch.isfinite(value)
    if not bool(finite.all()):
        return f"{int((~finite).sum())} NaN/inf values"
    largest = float(value.abs().max())
    if largest > FLOAT16_MAX:
        return f"|value| up to {largest:.3g}, beyond float16's {FLOAT16_MAX:g} (export_weights)"
    return None


def check_tensors(
    state: Mapping[str, torch.Tensor], targets: Mapping[str, torch.Tensor], source: str
) -> None:
    """Raise CheckpointMismatch (one line, naming ``source``) for meta or sparse tensors, complex
    or wrong-kind dtypes (an int64 weight, a float step count) and non-finite or huge values.

    ``targets``: the authors' tensor name -> our tensor it becomes (absent for dropped ones).
    """
    problems = [
        f"{name} ({problem})"
        for name in sorted(state)
        if (problem := _tensor_problem(state[name], targets.get(name))) is not None
    ]
    if problems:
        raise CheckpointMismatch(f"{source}: refusing to convert: {_listing('bad', problems, 5)}")


def convert_state_dict(
    state: Mapping[str, torch.Tensor], model: nn.Module, source: str = "checkpoint"
) -> tuple[dict[str, torch.Tensor], ConversionReport]:
    """The authors' state dict -> our ``model``'s state dict (checked: loads with strict=True).

    Raises CheckpointMismatch listing, by name, the authors' tensors that are missing, those the
    network has no place for (unexpected) and those whose shape does not fit (mis-shaped), and
    (``check_tensors``) tensors whose kind, dtype or values cannot be converted.
    """
    ours = model.state_dict()
    sizes = _kernel_sizes(model)
    expected = {authors_name(key): key for key in ours}  # authors' name -> ours
    check_tensors(state, {name: ours[key] for name, key in expected.items()}, source)
    has_token = any(key.startswith("aggregator.token_features.") for key in ours)
    report = ConversionReport(source)
    missing = sorted(name for name in expected if name not in state)
    unexpected, misshaped = [], []
    converted: dict[str, torch.Tensor] = {}
    for name in sorted(state):
        value = state[name]
        if name not in expected:
            if not has_token and _TOKEN_KEYS.fullmatch(name):
                report.dropped.append(name)
            else:
                unexpected.append(f"{name} {tuple(value.shape)}")
            continue
        key = expected[name]
        new = _convert_value(value, ours[key], sizes.get(key))
        if new.shape != ours[key].shape:
            misshaped.append(
                f"{name} {tuple(value.shape)} (our {key} needs {tuple(ours[key].shape)})"
            )
            continue
        converted[key] = new.contiguous()
    problems = [
        _listing(title, names)
        for title, names in (
            ("missing", missing),
            ("unexpected", unexpected),
            ("mis-shaped", misshaped),
        )
        if names
    ]
    if problems:
        raise CheckpointMismatch(
            f"{source} does not fit {type(model).__name__} "
            f"({len(ours)} tensors): " + "; ".join(problems)
        )
    model.load_state_dict(converted, strict=True)
    report.converted = len(converted)
    return converted, report


def _is_state_dict(obj: Any) -> bool:
    return (
        isinstance(obj, Mapping)
        and len(obj) > 0
        and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items())
    )


def extract_state_dict(obj: Any, source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """The state dict inside a loaded checkpoint: the object itself, or nested under 'state_dict',
    'model_state_dict', 'model', 'net' or 'weights'; a DataParallel 'module.' prefix is removed."""
    found = obj if _is_state_dict(obj) else None
    if found is None and isinstance(obj, Mapping):
        for key in _NESTING_KEYS:
            if _is_state_dict(obj.get(key)):
                found = obj[key]
                break
    if found is None:
        keys = sorted(map(str, obj)) if isinstance(obj, Mapping) else type(obj).__name__
        raise ValueError(
            f"{source}: no state dict found (a dict of tensors, or one under "
            f"{', '.join(_NESTING_KEYS)}); top level: {keys}"
        )
    state = {str(k): v for k, v in found.items()}
    if all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}
    return state


def _file_kind(path: Path) -> str:
    """'zip' (torch >= 1.6), 'pickle' (legacy torch.save), 'safetensors' or 'other', by the
    first bytes."""
    with path.open("rb") as handle:
        head = handle.read(16)
    if head.startswith(b"PK\x03\x04"):
        return "zip"
    if head[:1] == b"\x80" and len(head) > 1 and 2 <= head[1] <= 5:
        return "pickle"
    # safetensors: an 8-byte little-endian header length, then the JSON header
    if len(head) > 9 and head[8:9] == b"{" and int.from_bytes(head[:8], "little") < 1 << 32:
        return "safetensors"
    return "other"


def load_authors_checkpoint(path: str | Path) -> dict[str, torch.Tensor]:
    """torch.load(weights_only=True) of an authors' .pth -> its state dict.

    Raises ValueError with one line naming the file for a missing file, a safetensors file (a
    converted checkpoint renamed .pth, say), a file that is no torch checkpoint (text) and
    anything torch.load refuses.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {path} does not exist")
    kind = _file_kind(path)
    if kind == "safetensors":
        raise ValueError(
            f"checkpoint {path} is a safetensors file, not a torch .pth (a helios-lpr "
            "checkpoint is loaded with --checkpoint, not converted)"
        )
    if kind == "other":
        raise ValueError(f"checkpoint {path} is not a torch checkpoint (neither zip nor pickle)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch.load raises many kinds; all mean unreadable
        first = next((line.strip() for line in str(exc).splitlines() if line.strip()), "")
        raise ValueError(
            f"checkpoint {path} cannot be read with torch.load(weights_only=True): "
            f"{type(exc).__name__}: {first}"
        ) from exc
    return extract_state_dict(obj, f"checkpoint {path}")


def build_target(
    name: str, authors_compat: bool = True, keep_token: bool = False
) -> tuple[nn.Module, dict[str, Any]]:
    """Our network for an authors' preset -> (model, the build_model overrides it was built with).

    keep_token (HeLiOS-S only): keep the authors' GeM + token MLP, i.e. e = 256 (512-d): their
    revision-A ``HeLiOS`` passes ``use_token`` positionally into SALAD's ``dropout``, so SALAD's
    own ``use_token`` stays True for both presets (docs/CONVERT_WEIGHTS.md).
    """
    from helios_lpr.model.registry import build_model

    if name not in AUTHORS_MODELS:
        raise ValueError(f"the authors released {AUTHORS_MODELS}, not {name!r}")
    overrides: dict[str, Any] = {}
    if authors_compat:
        overrides["authors_compat"] = True
    if keep_token:
        if name != "helios-s":
            raise ValueError("keep_token applies to helios-s only (helios has its token)")
        overrides["token_dim"] = 256
    return build_model(name, **overrides), overrides


def convert_checkpoint(
    path: str | Path,
    name: str,
    out: str | Path,
    authors_compat: bool = True,
    keep_token: bool = False,
) -> ConversionReport:
    """Read an authors' checkpoint, convert it onto ``build_model(name)``, write a helios-lpr
    checkpoint (safetensors + embedded config, ``model.checkpoint.load_model`` reads it)."""
    import hashlib

    from helios_lpr.config import HeliosConfig, ModelConfig
    from helios_lpr.model.checkpoint import save_checkpoint

    path = Path(path)
    state = load_authors_checkpoint(path)
    model, overrides = build_target(name, authors_compat, keep_token)
    _, report = convert_state_dict(state, model, f"checkpoint {path}")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    config = HeliosConfig(model=ModelConfig(name=name, overrides=overrides))
    provenance = {
        "converted_from": path.name,
        "sha256": digest,
        "dropped": report.dropped,
        "authors_compat": authors_compat,
    }
    save_checkpoint(out, model, config, state=provenance)
    return report
