"""Scans of a split, as the model wants them: xyz in benchmark /100 units, float32."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np


class ScanStore:
    """Loads scans by dataset index from `root / scan_paths[i]` (benchmark .bin files).

    `io.load_scan(path, "benchmark")` returns metres; the model takes metres / scale_m.
    """

    def __init__(self, root: str | Path, scan_paths: list[str], scale_m: float = 100.0) -> None:
        self.root = Path(root)
        self.scan_paths = list(scan_paths)
        self.scale_m = scale_m

    def __len__(self) -> int:
        return len(self.scan_paths)

    def load(self, index: int) -> np.ndarray:
        """(N, 3) float32 xyz in /100 units."""
        from helios_lpr.io import load_scan

        points_m = load_scan(self.root / self.scan_paths[index], "benchmark")
        return (points_m[:, :3] / self.scale_m).astype(np.float32)

    def load_many(self, indices: list[int] | np.ndarray) -> list[np.ndarray]:
        return [self.load(int(i)) for i in indices]


def cache_overlaps(split_root: str | Path, config: Any, progress: bool = True) -> list[Path]:
    """Compute `overlap_<Place>.npz` for every place of the split that lacks one (atomic writes)."""
    from helios_lpr.io import list_places, load_location
    from helios_lpr.overlap import overlap_matrix, save_overlap

    root = Path(split_root)
    places = list_places(root)
    if not places:
        raise ValueError(f"{root}: no <Place><NN>-<Sensor> folders; is this a dataset split?")
    paths = []
    for place in places:
        path = root / f"overlap_{place}.npz"
        if not path.exists():
            cfg = config.overlap
            om = overlap_matrix(
                load_location(root, place),
                voxel_m=cfg.voxel_m,
                tau_m=cfg.tau_factor * cfg.voxel_m,
                gate_m=cfg.gate_m,
                workers=cfg.workers,
                chunk_rows=cfg.chunk_rows,
                progress=progress,
            )
            tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
            save_overlap(tmp, om)
            os.replace(tmp, path)
        paths.append(path)
    return paths


def tuples_path(split_root: str | Path, mining: Any) -> Path:
    """Cache file of the split's tuples for one mining kind (the kinds never share a file).

    Overlap-based tuples keep the documented `tuples.npz`; distance-based ones go to
    `tuples_distance.npz`, so an ablation that switches `mining.kind` cannot reuse the other's
    cache.
    """
    root = Path(split_root)
    return root / ("tuples.npz" if mining.kind == "overlap" else f"tuples_{mining.kind}.npz")


def cache_tuples(split_root: str | Path, config: Any, progress: bool = True) -> Any:
    """The split's PairIndex from its `tuples_path`, mined (and saved) first when missing."""
    from helios_lpr.overlap.mining import PairIndex, mine_distance, mine_overlap

    root = Path(split_root)
    path = tuples_path(root, config.mining)
    if not path.exists():
        m = config.mining
        if m.kind == "overlap":
            cache_overlaps(root, config, progress)
            index = mine_overlap(
                root, None, m.positive_overlap, m.negative_overlap, progress=progress
            )
        else:
            index = mine_distance(
                root,
                m.positive_distance_m,
                m.negative_distance_m,
                band_overlap=m.distance_band_overlap,
                positive_overlap=m.positive_overlap,
                negative_overlap=m.negative_overlap,
            )
        tmp = path.with_name(f".tuples.{os.getpid()}.tmp.npz")
        index.save(tmp)
        os.replace(tmp, path)
    return PairIndex.load(path)
