"""Terrain and road network of a simulated place.

Roads are polylines between graph nodes (intersections, dead ends); each edge has a half width.
Distances
from many points to the network are computed in chunks with numpy (N points x S segments).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Terrain:
    """Gentle rolling ground: a sum of two long-wavelength waves and a tilt (amplitudes in
    metres)."""

    amplitudes_m: tuple[float, float] = (1.5, 0.8)
    wavelengths_m: tuple[float, float] = (420.0, 230.0)
    directions_rad: tuple[float, float] = (0.3, 1.9)
    phases_rad: tuple[float, float] = (0.0, 1.0)
    tilt: tuple[float, float] = (0.004, -0.002)  # dz/dx, dz/dy

    @staticmethod
    def random(rng: np.random.Generator, amplitude_m: float = 1.5) -> Terrain:
        return Terrain(
            amplitudes_m=(amplitude_m * rng.uniform(0.6, 1.0), amplitude_m * rng.uniform(0.3, 0.6)),
            wavelengths_m=(rng.uniform(350.0, 500.0), rng.uniform(180.0, 280.0)),
            directions_rad=(rng.uniform(0, np.pi), rng.uniform(0, np.pi)),
            phases_rad=(rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)),
            tilt=(rng.uniform(-0.006, 0.006), rng.uniform(-0.006, 0.006)),
        )

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = self.tilt[0] * np.asarray(x, float) + self.tilt[1] * np.asarray(y, float)
        for a, lam, d, ph in zip(
            self.amplitudes_m, self.wavelengths_m, self.directions_rad, self.phases_rad, strict=True
        ):
            z = z + a * np.sin(2 * np.pi * (np.cos(d) * x + np.sin(d) * y) / lam + ph)
        return z

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gx = np.full_like(np.asarray(x, float), self.tilt[0])
        gy = np.full_like(np.asarray(y, float), self.tilt[1])
        for a, lam, d, ph in zip(
            self.amplitudes_m, self.wavelengths_m, self.directions_rad, self.phases_rad, strict=True
        ):
            k = 2 * np.pi / lam
            c = a * k * np.cos(k * (np.cos(d) * x + np.sin(d) * y) + ph)
            gx = gx + c * np.cos(d)
            gy = gy + c * np.sin(d)
        return gx, gy


@dataclass
class Edge:
    a: int
    b: int
    polyline_m: np.ndarray  # (P, 2) from node a to node b
    half_width_m: float
    bridge: bool = False

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.polyline_m, axis=0), axis=1).sum())


@dataclass
class RoadNetwork:
    nodes_m: np.ndarray  # (K, 2)
    edges: list[Edge] = field(default_factory=list)
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def add(
        self,
        a: int,
        b: int,
        half_width_m: float,
        via: np.ndarray | None = None,
        bridge: bool = False,
    ) -> None:
        points = [self.nodes_m[a]] + ([] if via is None else list(via)) + [self.nodes_m[b]]
        self.edges.append(Edge(a, b, np.asarray(points, float), half_width_m, bridge))

    def incident(self, node: int) -> list[tuple[int, int]]:
        """(edge index, other node) pairs at `node`."""
        out = []
        for i, e in enumerate(self.edges):
            if e.a == node:
                out.append((i, e.b))
            elif e.b == node:
                out.append((i, e.a))
        return out

    def degree(self, node: int) -> int:
        return len(self.incident(node))

    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(S, 2) starts, (S, 2) ends, (S,) half widths of every straight piece."""
        starts, ends, widths = [], [], []
        for e in self.edges:
            starts.append(e.polyline_m[:-1])
            ends.append(e.polyline_m[1:])
            widths.append(np.full(len(e.polyline_m) - 1, e.half_width_m))
        return np.concatenate(starts), np.concatenate(ends), np.concatenate(widths)

    def clearance(self, points_m: np.ndarray, step_m: float = 0.25) -> np.ndarray:
        """(N, 2) points -> (N,) distance to the nearest carriageway edge (negative on the road).

        Centrelines are sampled every `step_m` and queried with a k-d tree (error below step_m / 2);
        the 4 nearest samples are checked so that a narrow street next to a wide one is measured
        right.
        """
        tree, hw = self._centreline_tree(step_m)
        k = min(4, len(hw))
        dist, idx = tree.query(np.asarray(points_m, float), k=k)
        dist, idx = dist.reshape(len(points_m), k), idx.reshape(len(points_m), k)
        return (dist - hw[idx]).min(axis=1)

    def _centreline_tree(self, step_m: float):
        """k-d tree over centreline samples + their half widths (cached: edges are fixed once
        built)."""
        from scipy.spatial import cKDTree

        key = (step_m, len(self.edges))
        if self._cache.get("key") != key:
            samples, widths = [], []
            for e in self.edges:
                pts = resample_polyline(e.polyline_m, step_m)
                samples.append(pts)
                widths.append(np.full(len(pts), e.half_width_m))
            self._cache = {
                "key": key,
                "tree": cKDTree(np.concatenate(samples)),
                "hw": np.concatenate(widths),
            }
        return self._cache["tree"], self._cache["hw"]

    def bridge_clearance(self, points_m: np.ndarray) -> np.ndarray:
        """Like `clearance` but only against bridge edges (+inf when there are none)."""
        bridges = [e for e in self.edges if e.bridge]
        if not bridges:
            return np.full(len(points_m), np.inf)
        if self._cache.get("bridges_key") != len(self.edges):
            self._cache["bridges"] = RoadNetwork(self.nodes_m, bridges)
            self._cache["bridges_key"] = len(self.edges)
        return self._cache["bridges"].clearance(points_m)


def resample_polyline(polyline_m: np.ndarray, step_m: float) -> np.ndarray:
    """(P, 2|3) polyline -> points every `step_m` along it (first and last kept)."""
    seg = np.linalg.norm(np.diff(polyline_m[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] == 0:
        return polyline_m[:1].copy()
    stations = np.arange(0.0, s[-1], step_m)
    stations = np.append(stations, s[-1]) if s[-1] - stations[-1] > 1e-6 else stations
    return np.stack(
        [np.interp(stations, s, polyline_m[:, k]) for k in range(polyline_m.shape[1])], axis=1
    )


def arc(centre: np.ndarray, radius_m: float, a0: float, a1: float, n: int) -> np.ndarray:
    """(n, 2) interior points of a circular arc from angle a0 to a1 (end points excluded)."""
    angles = np.linspace(a0, a1, n + 2)[1:-1]
    return centre + radius_m * np.stack([np.cos(angles), np.sin(angles)], axis=1)
