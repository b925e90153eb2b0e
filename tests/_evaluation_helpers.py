"""Hand-built locations for the evaluation tests (no files needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from helios_lpr.types import Location, Sequence

T0_NS = 1_700_000_000_000_000_000


def make_sequence(name: str, n: int, dt_s: float = 10.0, t0_ns: int = T0_NS) -> Sequence:
    stamps = (t0_ns + np.arange(n, dtype=np.int64) * int(dt_s * 1e9)).astype(np.int64)
    root = Path("/nonexistent") / name
    positions = np.stack([np.arange(n) * 5.0, np.zeros(n)], axis=1)
    return Sequence(name, root, [root / "LiDAR" / f"{t}.bin" for t in stamps], stamps, positions)


def make_location(place: str, sizes: dict[str, int], dt_s: float = 10.0) -> Location:
    return Location(place, [make_sequence(n, sizes[n], dt_s) for n in sorted(sizes)])
