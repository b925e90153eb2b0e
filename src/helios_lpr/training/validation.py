"""Per-epoch validation: descriptors of the held-out split, benchmark protocol, mean AR@1."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn


def mean_ar1(result: Any) -> float:
    """Mean of the AR@1 cells of the result's Table I(s); mean pair recall@1 if it has no cells."""
    cells = [
        recalls[0]
        for table in result.tables.values()
        for widths in table.values()
        for recalls in widths.values()
        if recalls
    ]
    if not cells:
        cells = [p.recall[0] for p in result.pairs if p.recall]
    if not cells:
        raise ValueError("validation: no pair of the validation split has a true neighbour")
    return float(np.mean(cells))


@torch.no_grad()
def embed(
    model: nn.Module, scans: list[np.ndarray], batch_size: int, device: torch.device
) -> np.ndarray:
    """(N, D) float32 descriptors of (N_i, 3) /100-unit scans, model in eval mode."""
    was_training = model.training
    model.eval()
    out = []
    for start in range(0, len(scans), batch_size):
        chunk = [torch.from_numpy(s).to(device) for s in scans[start : start + batch_size]]
        out.append(model(chunk).float().cpu().numpy())
    model.train(was_training)
    dim = getattr(model, "descriptor_dim", 0)
    return np.concatenate(out) if out else np.zeros((0, dim), np.float32)


def subsample_place(location: Any, overlap: Any, stride: int) -> tuple[Any, Any]:
    """Every ``stride``-th scan of each folder of a place: (Location, OverlapMatrix) restricted to
    those rows and columns, in the same global order (a fixed subsample, the same every time)."""
    from dataclasses import replace

    from helios_lpr.overlap.matrix import OverlapMatrix
    from helios_lpr.types import Location

    if stride == 1:
        return location, overlap
    keep, sequences = [], []
    for seq, start in zip(location.sequences, location.offsets[:-1], strict=True):
        rows = np.arange(0, len(seq), stride)
        keep.append(start + rows)
        sequences.append(replace(
            seq,
            scan_paths=[seq.scan_paths[i] for i in rows],
            timestamps_ns=seq.timestamps_ns[rows],
            positions_m=seq.positions_m[rows],
            poses=None if seq.poses is None else seq.poses[rows],
        ))
    idx = np.concatenate(keep)
    sub = Location(location.place, sequences)
    matrix = overlap.matrix[idx][:, idx]
    return sub, OverlapMatrix(matrix, sub.names, [len(s) for s in sequences], overlap.place,
                              overlap.voxel_m, overlap.tau_m, overlap.gate_m)


class SplitValidator:
    """`validator(model) -> {key: mean AR@1}` over the places of a split (scans loaded once).

    ``places``: only these places (default: all); ``stride``: every n-th scan of each folder;
    ``key``: the metric's name (``val_ar1`` for the validation split, ``train_ar1`` for a training
    place).
    """

    def __init__(
        self,
        split_root: str | Path,
        config: Any,
        device: torch.device,
        places: list[str] | None = None,
        stride: int = 1,
        key: str = "val_ar1",
    ) -> None:
        from helios_lpr.io import list_places, load_location
        from helios_lpr.overlap import load_overlap
        from helios_lpr.training.dataset import ScanStore

        self.root = Path(split_root)
        self.config = config
        self.device = device
        self.key = key
        available = list_places(self.root)
        unknown = sorted(set(places or []) - set(available))
        if unknown:
            raise ValueError(f"{self.root}: no place {', '.join(unknown)}; places: {available}")
        self.places = []
        for place in places or available:
            location = load_location(self.root, place)
            overlap = load_overlap(self.root / f"overlap_{place}.npz", location)
            location, overlap = subsample_place(location, overlap, stride)
            scans = {}
            for seq in location.sequences:
                store = ScanStore(Path(), [str(p) for p in seq.scan_paths], config.data.scale_m)
                scans[seq.name] = store.load_many(range(len(store)))
            self.places.append((location, overlap, scans))
        if not self.places:
            raise ValueError(f"{self.root}: validation split has no places")

    def __call__(self, model: nn.Module) -> dict[str, float]:
        from helios_lpr.evaluation import evaluate

        values = []
        for location, overlap, scans in self.places:
            batch = self.config.train.val_batch_size
            desc = {name: embed(model, s, batch, self.device) for name, s in scans.items()}
            result = evaluate(desc, overlap, location, self.config.eval)
            values.append(mean_ar1(result))
        return {self.key: float(np.mean(values))}


class Validators:
    """Several validators as one: their metrics merged into one row."""

    def __init__(self, validators: list[Any]) -> None:
        self.validators = validators

    def __call__(self, model: nn.Module) -> dict[str, float]:
        out: dict[str, float] = {}
        for validator in self.validators:
            out.update(validator(model))
        return out


def training_place(train_root: str | Path, setting: str | None) -> str | None:
    """The place ``train.train_place`` names: "auto" = the training split's first; None when
    off."""
    from helios_lpr.io import list_places

    if not setting:
        return None
    if setting != "auto":
        return setting
    places = list_places(train_root)
    if not places:
        raise ValueError(f"{train_root}: training split has no places")
    return places[0]


def training_place_validator(
    train_root: str | Path, config: Any, device: torch.device
) -> SplitValidator | None:
    """``train.train_place`` as a ``train_ar1`` validator; None when it is off."""
    place = training_place(train_root, config.train.train_place)
    if place is None:
        return None
    return SplitValidator(
        train_root, config, device, [place], config.train.train_place_stride, "train_ar1"
    )
