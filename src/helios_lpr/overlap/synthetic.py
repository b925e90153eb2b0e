"""A small procedural street grid and posed scans on it, for the overlap tests and benchmarks.

Not the project's simulator (``helios_lpr.simulation``): a ground plane and box buildings on a
Manhattan grid, ray-cast analytically, so the overlap code can be checked and timed on many posed
scans without meshes. A scan is 8192 points in the sensor frame (metres) from rays drawn uniformly
inside the sensor's field of view.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAX_RANGE_M = 100.0


@dataclass(frozen=True)
class FieldOfView:
    """Ray directions: azimuth and elevation limits in degrees (sensor frame: x forward, z up)."""

    azimuth_deg: tuple[float, float]
    elevation_deg: tuple[float, float]


# Rough shapes of the four HeLiPR sensors (SENSORS.md): two spinning, two narrow.
FOVS: dict[str, FieldOfView] = {
    "Ouster": FieldOfView((-180.0, 180.0), (-22.5, 22.5)),
    "Velodyne": FieldOfView((-180.0, 180.0), (-15.0, 15.0)),
    "Aeva": FieldOfView((-60.0, 60.0), (-15.0, 15.0)),
    "Avia": FieldOfView((-35.0, 35.0), (-38.0, 38.0)),
}


@dataclass(frozen=True)
class City:
    """Box buildings ``lo``/``hi`` (M, 3) metres on the ground plane z = 0; streets every
    ``pitch_m``."""

    lo: np.ndarray
    hi: np.ndarray
    pitch_m: float
    street_m: float


def make_city(
    rng: np.random.Generator,
    extent_m: float,
    pitch_m: float = 100.0,
    street_m: float = 20.0,
    periodic: bool = False,
) -> City:
    """Blocks of ``pitch_m`` with streets of ``street_m`` along x = k pitch and y = k pitch, 2x2
    buildings a block; ``periodic``: every block the same (the world repeats every pitch)."""
    n = int(np.ceil(extent_m / pitch_m)) + 2
    lo, hi = [], []
    half = (pitch_m - street_m) / 2.0
    # gaps: alleys between the buildings of a block; heights in metres
    shared = (rng.uniform(0.0, 6.0, size=(2, 2, 2)), rng.uniform(6.0, 30.0, size=(2, 2)))
    for bx in range(-1, n):
        for by in range(-1, n):
            x0, y0 = bx * pitch_m + street_m / 2.0, by * pitch_m + street_m / 2.0
            gaps, heights = (
                shared
                if periodic
                else (rng.uniform(0.0, 6.0, size=(2, 2, 2)), rng.uniform(6.0, 30.0, size=(2, 2)))
            )
            for sx in (0, 1):
                for sy in (0, 1):
                    gap = gaps[sx, sy]
                    lo.append([x0 + sx * half + gap[0] * sx, y0 + sy * half + gap[1] * sy, 0.0])
                    hi.append(
                        [
                            x0 + (sx + 1) * half - gap[0] * (1 - sx),
                            y0 + (sy + 1) * half - gap[1] * (1 - sy),
                            heights[sx, sy],
                        ]
                    )
    return City(np.asarray(lo), np.asarray(hi), pitch_m, street_m)


def serpentine(
    n: int, spacing_m: float = 5.0, leg_m: float = 1000.0, pitch_m: float = 100.0
) -> np.ndarray:
    """(n, 3) x, y, heading_rad: a path along the streets, ``leg_m`` east, one block north, back
    west, ..."""
    s = np.arange(n) * spacing_m
    period = 2 * (leg_m + pitch_m)
    u = np.mod(s, period)
    lap = np.floor_divide(s, period)
    x = np.select(
        [u < leg_m, u < leg_m + pitch_m, u < 2 * leg_m + pitch_m],
        [u, leg_m, leg_m - (u - leg_m - pitch_m)],
        0.0,
    )
    y = np.select(
        [u < leg_m, u < leg_m + pitch_m, u < 2 * leg_m + pitch_m],
        [0.0, u - leg_m, pitch_m],
        pitch_m + (u - 2 * leg_m - pitch_m),
    )
    heading = np.select(
        [u < leg_m, u < leg_m + pitch_m, u < 2 * leg_m + pitch_m],
        [0.0, np.pi / 2, np.pi],
        np.pi / 2,
    )
    return np.stack([x, y + lap * 2 * pitch_m, heading], axis=1)


def sensor_pose(x_m: float, y_m: float, yaw_rad: float, height_m: float = 1.8) -> np.ndarray:
    """4x4 sensor -> world pose: position (x, y, height), rotation about z by ``yaw_rad``."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = [x_m, y_m, height_m]
    return pose


def cast_scan(
    city: City, pose: np.ndarray, fov: FieldOfView, rng: np.random.Generator, n_points: int = 8192
) -> np.ndarray:
    """(n_points, 4) float32 sensor-frame points (metres) and intensity: ray hits on ground and
    buildings."""
    origin = pose[:3, 3]
    near = _boxes_near(city, origin)
    hits: list[np.ndarray] = []
    found = 0
    while found < n_points:
        dirs_s = _directions(fov, rng, n_points + n_points // 4)  # (R, 3) sensor frame
        t = _first_hit(dirs_s @ pose[:3, :3].T, origin, city.lo[near], city.hi[near])
        ok = t < MAX_RANGE_M
        t = t[ok] + rng.normal(0.0, 0.02, size=int(ok.sum()))  # 2 cm range noise
        hits.append(dirs_s[ok] * t[:, None])
        found += len(t)
    xyz = np.concatenate(hits)[:n_points]  # (n_points, 3)
    intensity = rng.uniform(0.0, 1.0, size=(n_points, 1))
    return np.hstack([xyz, intensity]).astype(np.float32)


def _boxes_near(city: City, origin: np.ndarray) -> np.ndarray:
    """Boxes whose closest point (in x, y) is within the maximum range of ``origin``."""
    closest = np.clip(origin[:2], city.lo[:, :2], city.hi[:, :2])
    return np.linalg.norm(closest - origin[:2], axis=1) < MAX_RANGE_M


def _directions(fov: FieldOfView, rng: np.random.Generator, n: int) -> np.ndarray:
    az = np.radians(rng.uniform(*fov.azimuth_deg, size=n))
    el = np.radians(rng.uniform(*fov.elevation_deg, size=n))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def _first_hit(dirs: np.ndarray, origin: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(R,) distance to the first hit along each unit ray (ground z = 0 or a box); inf when none."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)
        if len(lo) == 0:
            return t_ground
        inv = 1.0 / dirs[:, None, :]  # (R, 1, 3)
        t1 = (lo[None] - origin) * inv  # (R, K, 3)
        t2 = (hi[None] - origin) * inv
        t_near = np.nanmax(np.minimum(t1, t2), axis=2)  # (R, K)
        t_far = np.nanmin(np.maximum(t1, t2), axis=2)
    hit = (t_far >= t_near) & (t_near > 0)
    t_box = np.where(hit, t_near, np.inf).min(axis=1)
    return np.minimum(t_ground, t_box)


def write_synthetic_place(
    root: str | Path,
    place: str,
    n_positions: int,
    rng: np.random.Generator,
    sensors: tuple[str, ...] = ("Aeva", "Avia", "Ouster", "Velodyne"),
    sessions: int = 1,
    spacing_m: float = 5.0,
    leg_m: float = 1000.0,
    pitch_m: float = 300.0,
    city: City | None = None,
) -> list[Path]:
    """Benchmark folders ``<place><NN>-<sensor>`` under ``root``: scans cast along a serpentine.

    Every session drives the same path (sensors 0.5 m apart along it, small lateral jitter per
    session); ``pitch_m`` is the distance between the parallel legs of the path. Returns the folders
    written.
    """
    from helios_lpr.io.benchmark import write_sequence

    root = Path(root)
    path = serpentine(n_positions, spacing_m, leg_m, pitch_m)  # (P, 3)
    extent = float(np.abs(path[:, :2]).max()) + 2 * MAX_RANGE_M
    city = city if city is not None else make_city(rng, extent)
    folders = []
    for session in range(1, sessions + 1):
        jitter = rng.normal(0.0, 0.5, size=(len(path), 2))
        for k, sensor in enumerate(sensors):
            heading = path[:, 2]
            ahead = 0.5 * k * np.stack([np.cos(heading), np.sin(heading)], axis=1)
            xy = path[:, :2] + jitter + ahead  # (P, 2)
            poses = np.stack([sensor_pose(x, y, h) for (x, y), h in zip(xy, heading, strict=True)])
            scans = [cast_scan(city, p, FOVS[sensor], rng) for p in poses]
            bench = [np.hstack([s[:, :3] / 100.0, s[:, 3:]]).astype(np.float32) for s in scans]
            stamps = session * 10**12 + np.arange(len(path), dtype=np.int64) * 10**8 + k
            folder = root / f"{place}{session:02d}-{sensor}"
            write_sequence(folder, stamps, bench, xy, poses)
            folders.append(folder)
    return folders
