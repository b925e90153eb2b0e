"""The data contract passed between stages (numpy only, no I/O).

Naming of benchmark folders: ``<Place><NN>-<Sensor>``, e.g. ``Town01-Ouster``; place = letters.
Global index of a location: folders sorted by name, then trajectory.csv rows (PROTOCOL.md 1.4).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SENSORS: tuple[str, ...] = ("Aeva", "Avia", "Ouster", "Velodyne")
NARROW_SENSORS: tuple[str, ...] = ("Aeva", "Avia")
WIDE_SENSORS: tuple[str, ...] = ("Ouster", "Velodyne")

_FOLDER_RE = re.compile(r"^(?P<place>[A-Za-z]+)(?P<session>\d{2})-(?P<sensor>[A-Za-z0-9]+)$")


@dataclass(frozen=True)
class FolderName:
    """A parsed ``<Place><NN>-<Sensor>`` folder name."""

    place: str
    session: int
    sensor: str

    @classmethod
    def parse(cls, name: str) -> FolderName:
        match = _FOLDER_RE.match(name)
        if match is None:
            raise ValueError(f"folder name {name!r} is not of the form <Place><NN>-<Sensor>")
        return cls(match["place"], int(match["session"]), match["sensor"])

    @property
    def sequence(self) -> str:
        """``Town01``: the recording session, shared by all sensors of that drive."""
        return f"{self.place}{self.session:02d}"

    def __str__(self) -> str:
        return f"{self.place}{self.session:02d}-{self.sensor}"


@dataclass
class Sequence:
    """One benchmark folder: scans in trajectory.csv row order.

    scan_paths: N paths ``<folder>/LiDAR/<timestamp_ns>.bin``.
    timestamps_ns: (N,) int64.
    positions_m: (N, 2) float64 x/y (or northing/easting) from trajectory.csv.
    poses: (N, 4, 4) float64 sensor-to-world poses when the folder has ``poses.csv``, else None.
    """

    name: str
    root: Path
    scan_paths: list[Path]
    timestamps_ns: np.ndarray
    positions_m: np.ndarray
    poses: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.scan_paths)

    @property
    def folder(self) -> FolderName:
        return FolderName.parse(self.name)


@dataclass
class Location:
    """All sequences of one place in the benchmark's global order."""

    place: str
    sequences: list[Sequence]
    offsets: np.ndarray = field(
        init=False
    )  # (S + 1,) int64: global rows of sequence s = offsets[s]:offsets[s+1]

    def __post_init__(self) -> None:
        counts = [len(s) for s in self.sequences]
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.sequences]

    def slice_of(self, name: str) -> slice:
        s = self.names.index(name)
        return slice(int(self.offsets[s]), int(self.offsets[s + 1]))
