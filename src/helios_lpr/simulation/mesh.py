"""Triangle soups tagged with materials: the primitives worlds are built from.

A `MeshParts` is (V, 3) vertices, (F, 3) faces, per-face material id, reflectivity and pass-through
probability (porous foliage and fences let a share of rays through). Primitives are generated
directly as
numpy arrays (no per-object trimesh concatenation), so a world of ~10^5 triangles builds in well
under a
second; `trimesh` supplies the icosphere and cylinder templates.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache

import numpy as np


class Material(IntEnum):
    ASPHALT = 0
    PAVEMENT = 1  # sidewalks, curbs, squares
    GRASS = 2
    BUILDING = 3
    GLASS = 4  # low return
    VEGETATION = 5  # porous crowns and hedges
    TRUNK = 6
    CAR = 7
    POLE = 8
    SIGN = 9  # retro-reflective
    WALL = 10
    FENCE = 11  # porous
    WATER = 12  # specular: almost no returns
    PEDESTRIAN = 13
    CONCRETE = 14  # bridges, piers, kerbs of the island


# Mean Lambertian reflectivity (0..1) and log-normal spread per material: the intensity model and
# the
# reflectivity-dependent maximum range both read it.
REFLECTIVITY: dict[Material, tuple[float, float]] = {
    Material.ASPHALT: (0.12, 0.25),
    Material.PAVEMENT: (0.25, 0.25),
    Material.GRASS: (0.35, 0.3),
    Material.BUILDING: (0.45, 0.35),
    Material.GLASS: (0.05, 0.5),
    Material.VEGETATION: (0.5, 0.3),
    Material.TRUNK: (0.3, 0.2),
    Material.CAR: (0.35, 0.6),
    Material.POLE: (0.5, 0.3),
    Material.SIGN: (0.95, 0.05),
    Material.WALL: (0.4, 0.3),
    Material.FENCE: (0.4, 0.3),
    Material.WATER: (0.01, 0.3),
    Material.PEDESTRIAN: (0.3, 0.4),
    Material.CONCRETE: (0.4, 0.2),
}


@dataclass
class MeshParts:
    """A triangle soup with per-face attributes.

    vertices: (V, 3) float64 metres; faces: (F, 3) int64; material: (F,) uint8 `Material`;
    reflectivity: (F,) float32 in (0, 1]; pass_prob: (F,) float32 chance that a ray goes through.
    """

    vertices: np.ndarray
    faces: np.ndarray
    material: np.ndarray
    reflectivity: np.ndarray
    pass_prob: np.ndarray

    @staticmethod
    def empty() -> MeshParts:
        return MeshParts(
            np.zeros((0, 3)),
            np.zeros((0, 3), np.int64),
            np.zeros(0, np.uint8),
            np.zeros(0, np.float32),
            np.zeros(0, np.float32),
        )

    def __len__(self) -> int:
        return len(self.faces)

    def triangles(self) -> np.ndarray:
        """(F, 3, 3) float32 corner coordinates, the layout Embree takes."""
        return self.vertices[self.faces].astype(np.float32)


def concatenate(parts: list[MeshParts]) -> MeshParts:
    """One soup from many (face order = list order, so results are deterministic)."""
    parts = [p for p in parts if len(p)]
    if not parts:
        return MeshParts.empty()
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return MeshParts(
        np.concatenate([p.vertices for p in parts]),
        np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=True)]),
        np.concatenate([p.material for p in parts]),
        np.concatenate([p.reflectivity for p in parts]),
        np.concatenate([p.pass_prob for p in parts]),
    )


class MeshBuilder:
    """Collects primitives; each object draws one reflectivity around its material's mean."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.parts: list[MeshParts] = []

    def add(
        self, vertices: np.ndarray, faces: np.ndarray, material: Material, pass_prob: float = 0.0
    ) -> None:
        mean, spread = REFLECTIVITY[material]
        rho = float(np.clip(mean * np.exp(spread * self.rng.standard_normal()), 0.005, 1.0))
        n = len(faces)
        self.parts.append(
            MeshParts(
                np.asarray(vertices, np.float64),
                np.asarray(faces, np.int64),
                np.full(n, int(material), np.uint8),
                np.full(n, rho, np.float32),
                np.full(n, pass_prob, np.float32),
            )
        )

    def box(
        self,
        centre: np.ndarray,
        size: np.ndarray,
        yaw_rad: float,
        material: Material,
        pass_prob: float = 0.0,
    ) -> None:
        """Axis-aligned box of `size` (length, width, height) rotated by yaw about its centre."""
        self.add(
            *box_arrays(np.asarray(centre, float), np.asarray(size, float), yaw_rad),
            material,
            pass_prob,
        )

    def cylinder(
        self,
        base: np.ndarray,
        radius_m: float,
        height_m: float,
        material: Material,
        sections: int = 8,
    ) -> None:
        verts, faces = _cylinder_template(sections)
        verts = verts * np.array([radius_m, radius_m, height_m]) + np.asarray(base, float)
        self.add(verts, faces, material)

    def blob(
        self,
        centre: np.ndarray,
        radii_m: np.ndarray,
        roughness: float,
        material: Material,
        pass_prob: float,
        subdivisions: int = 1,
    ) -> None:
        """An irregular ellipsoid (tree crown, bush): icosphere with radial noise per vertex."""
        verts, faces = _icosphere_template(subdivisions)
        scale = 1.0 + roughness * self.rng.uniform(-1.0, 1.0, size=(len(verts), 1))
        self.add(
            verts * scale * np.asarray(radii_m) + np.asarray(centre, float),
            faces,
            material,
            pass_prob,
        )

    def build(self) -> MeshParts:
        return concatenate(self.parts)


_BOX_CORNERS = (
    np.array(
        [
            [-1, -1, -1],
            [1, -1, -1],
            [1, 1, -1],
            [-1, 1, -1],
            [-1, -1, 1],
            [1, -1, 1],
            [1, 1, 1],
            [-1, 1, 1],
        ],
        dtype=np.float64,
    )
    / 2.0
)
_BOX_FACES = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ],
    dtype=np.int64,
)


def box_arrays(
    centre: np.ndarray, size: np.ndarray, yaw_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """(8, 3) vertices and (12, 3) faces of a yawed box."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (_BOX_CORNERS * size) @ rot.T + centre, _BOX_FACES


@lru_cache(maxsize=4)
def _icosphere_template(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(sphere.vertices), np.asarray(sphere.faces, np.int64)


@lru_cache(maxsize=4)
def _cylinder_template(sections: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    cyl = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=sections)
    verts = np.asarray(cyl.vertices) + np.array([0.0, 0.0, 0.5])  # base at z = 0
    return verts, np.asarray(cyl.faces, np.int64)
