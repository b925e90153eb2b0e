"""Descriptors of a location's folders from a model checkpoint or a handcrafted method.

`evaluate` takes arrays; these helpers are the one small step that produces them (scans are read
with ``helios_lpr.io.load_scan(path, "benchmark")``, i.e. metres in the sensor frame).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from helios_lpr.types import Location

DescribeBatch = Callable[[list[np.ndarray]], np.ndarray]  # (B,) clouds in metres -> (B, D)


def handcrafted_describer(method: Any) -> DescribeBatch:
    """A HandcraftedMethod's per-scan ``describe(points_m) -> (D,)`` as a batch callable."""

    def describe(scans_m: list[np.ndarray]) -> np.ndarray:
        return np.stack([np.asarray(method.describe(s), dtype=np.float32) for s in scans_m])

    return describe


def model_describer(model: Any, batch_size: int = 16) -> DescribeBatch:
    """``helios_lpr.describe`` (benchmark preprocessing + eval-mode forward) as a batch callable."""
    from helios_lpr import describe as describe_scans

    def describe(scans_m: list[np.ndarray]) -> np.ndarray:
        return describe_scans(model, scans_m, batch_size=batch_size)

    return describe


def method_retriever(method: Any) -> Any | None:
    """The method itself when it brings its own ``search`` (Scan Context), else None (faiss L2)."""
    return method if callable(getattr(method, "search", None)) else None


def describe_location(
    location: Location,
    describe: DescribeBatch,
    folders: Iterable[str] | None = None,
    batch_size: int = 32,
    progress: bool = False,
    loader: Callable[[Path], np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """folder -> (N, D) float32 descriptors in trajectory.csv row order (default: all folders)."""
    from tqdm import tqdm

    if loader is None:
        from helios_lpr.io import load_scan

        def loader(path: Path) -> np.ndarray:
            return load_scan(path, "benchmark")

    names = list(folders) if folders is not None else location.names
    total = sum(len(location.sequences[location.names.index(n)]) for n in names)
    out: dict[str, np.ndarray] = {}
    with tqdm(total=total, desc="describe", unit="scan", disable=not progress) as bar:
        for name in names:
            seq = location.sequences[location.names.index(name)]
            chunks = []
            for start in range(0, len(seq), batch_size):
                paths = seq.scan_paths[start : start + batch_size]
                chunk = np.asarray(describe([loader(p) for p in paths]), dtype=np.float32)
                if chunk.ndim != 2 or len(chunk) != len(paths):
                    raise ValueError(
                        f"{name}: describe returned shape {chunk.shape} for "
                        f"{len(paths)} scans (expected ({len(paths)}, D))"
                    )
                chunks.append(chunk)
                bar.update(len(paths))
            out[name] = np.concatenate(chunks) if chunks else np.zeros((0, 0), np.float32)
    return out


def load_descriptors(path: str | Path) -> dict[str, np.ndarray]:
    """An .npz mapping folder name -> (N, D) descriptors (no pickles)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: np.asarray(f[k]) for k in f.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(
            f"{path}: cannot read descriptors (.npz of folder -> (N, D)): {exc}"
        ) from exc


def save_descriptors(path: str | Path, descriptors: dict[str, np.ndarray]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **descriptors)
    return path
