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


class SplitValidator:
    """`validator(model) -> {"val_ar1": ...}` over every place of a split (scans loaded once)."""

    def __init__(self, split_root: str | Path, config: Any, device: torch.device) -> None:
        from helios_lpr.io import list_places, load_location
        from helios_lpr.overlap import load_overlap
        from helios_lpr.training.dataset import ScanStore

        self.root = Path(split_root)
        self.config = config
        self.device = device
        self.places = []
        for place in list_places(self.root):
            location = load_location(self.root, place)
            overlap = load_overlap(self.root / f"overlap_{place}.npz", location)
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
        return {"val_ar1": float(np.mean(values))}
