"""Heterogeneous LiDAR simulator: procedural places, multi-session drives, four (+2) sensor models.

Public API:
- `simulate(preset_or_spec, out_dir, seed=0, progress=True, workers=1) -> Path`: a whole dataset
root.
- `build_world(kind, rng, size_m=...) -> World`, `make_session(world, index, rng) -> WorldSession`.
- `scan(world_session, sensor, pose, rng, dynamic=None) -> (N, 4)` float32 metres in the sensor
frame.
- `posed_scans(...)`: N posed scans of one place by several sensors, for overlap tests and
benchmarks.
"""

from __future__ import annotations

import numpy as np

from helios_lpr.sensors import SensorSpec, get_sensor, mounting_pose
from helios_lpr.simulation.dataset import simulate
from helios_lpr.simulation.presets import PRESETS, DatasetSpec, PlaceSpec, get_preset
from helios_lpr.simulation.raycast import ScanResult, Scene, scan_full
from helios_lpr.simulation.session import WorldSession, make_route, make_session, session_path
from helios_lpr.simulation.world import PLACE_KINDS, World, build_world


def scan(
    world_session: WorldSession,
    sensor: str | SensorSpec,
    pose: np.ndarray,
    rng: np.random.Generator,
    dynamic: Scene | None = None,
) -> np.ndarray:
    """One frame of `sensor` at `pose` (4x4 sensor -> world): (N, 4) float32 x, y, z (m), intensity
    [0, 1]."""
    spec = get_sensor(sensor) if isinstance(sensor, str) else sensor
    scenes = [world_session.scene] + ([dynamic] if dynamic is not None else [])
    return scan_full(scenes, spec, np.asarray(pose, np.float64), rng).points


def posed_scans(
    kind: str = "town",
    sensors: tuple[str, ...] = ("Ouster", "Avia"),
    n: int = 10,
    spacing_m: float = 5.0,
    seed: int = 0,
    size_m: float = 160.0,
    sessions: int = 1,
) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """Quick posed scans of one small place: {sensor: [(points (N, 4) m sensor frame, pose (4, 4)),
    ...]}.

    Each session drives about n x spacing_m metres (session 2 re-drives part of session 1 in
    reverse).
    Scans are raw returns (not downsampled); poses map the sensor frame to the world.
    """
    from helios_lpr.io.benchmark import select_keyframes

    rng = np.random.default_rng(seed)
    world = build_world(kind, rng, size_m=size_m)
    out: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {name: [] for name in sensors}
    first = None
    for s in range(sessions):
        path = session_path(world.roads, s, n * spacing_m + 10.0, rng, first)
        first = path if first is None else first
        route = make_route(world, path, rng, max_length_m=n * spacing_m + 5.0)
        ws = make_session(world, s, rng, route.positions_m[:, :2])
        keys = select_keyframes(route.positions_m[:, :2], spacing_m)[:n]
        for frame in keys:
            for name in sensors:
                pose = route.poses[frame] @ mounting_pose(name)
                out[name].append((scan(ws, name, pose, rng), pose))
    return out


__all__ = [
    "PLACE_KINDS",
    "PRESETS",
    "DatasetSpec",
    "PlaceSpec",
    "Scene",
    "ScanResult",
    "World",
    "WorldSession",
    "build_world",
    "get_preset",
    "make_session",
    "posed_scans",
    "scan",
    "scan_full",
    "simulate",
]
