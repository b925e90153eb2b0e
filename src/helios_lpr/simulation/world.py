"""Procedural places (town grid, roundabout, bridge/riverside) as tagged triangle meshes.

`build_world(kind, rng)` lays out a road network, then fills it like a city: curbs and sidewalks,
buildings of varied footprint, height, setback and facade relief along the frontages, walls and
fences on
open lots, street trees, lamps, signs, parking slots, background blocks up to the edge of the world,
and
gentle terrain. Buildings and trees stay separate so that sessions can change them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from helios_lpr.simulation.mesh import Material, MeshBuilder, MeshParts, box_arrays
from helios_lpr.simulation.roads import RoadNetwork, Terrain, arc

PLACE_KINDS = ("town", "roundabout", "bridge")
SIDEWALK_M = 3.0
CURB_HEIGHT_M = 0.15
GROUND_CELL_M = 2.0
SKIRT_M = 400.0  # flat ground beyond the populated area, so low beams always find ground
RIVER_DEPTH_M = 3.0
MIN_STREET_GAP_M = 30.0  # parallel side streets of the bridge place: one block apart at least


@dataclass
class World:
    """A static place. Removable/addable buildings and trees are kept apart for the sessions.

    extent_m: (xmin, xmax, ymin, ymax) of the populated area.
    static: ground, curbs, street furniture, walls, fences, bridge structures.
    buildings: one MeshParts per building (a session may remove one).
    spare_buildings: buildings on empty lots that a session may add.
    trees: (T, 6) x, y, z_base, trunk height, crown radius, crown height (crowns regrown per
    session).
    parking: (P, 4) x, y, z, yaw of parking slots along the curbs.
    sidewalk_spots: (Q, 3) x, y, yaw where pedestrians may stand.
    """

    kind: str
    extent_m: tuple[float, float, float, float]
    terrain: Terrain
    roads: RoadNetwork
    static: MeshParts
    buildings: list[MeshParts]
    spare_buildings: list[MeshParts]
    trees: np.ndarray
    parking: np.ndarray
    sidewalk_spots: np.ndarray
    river_y_m: tuple[float, float] | None = None


LOW_FURNITURE = (Material.POLE, Material.SIGN, Material.WALL, Material.FENCE)
LAMP_ARM_HEIGHT_M = 2.5  # furniture below this can stand in a vehicle's way; lamp arms overhang


def low_furniture_xy_m(world: World) -> np.ndarray:
    """(N, 2) ground positions of the static furniture corners a vehicle could drive into: poles,
    signs, walls and fences below the lamp arms (the arms reach over the lane by design)."""
    corners = world.static.triangles()[np.isin(world.static.material, LOW_FURNITURE)]
    corners = corners.reshape(-1, 3)
    ground = world.terrain.height(corners[:, 0], corners[:, 1])
    return corners[corners[:, 2] - ground < LAMP_ARM_HEIGHT_M, :2]


class Occupancy:
    """1 m raster of reserved ground (roads, sidewalks, lots) to keep objects from overlapping."""

    def __init__(self, extent_m: tuple[float, float, float, float], cell_m: float = 1.0) -> None:
        self.x0, self.x1, self.y0, self.y1 = extent_m
        self.cell = cell_m
        self.grid = np.zeros(
            (int((self.y1 - self.y0) / cell_m) + 1, int((self.x1 - self.x0) / cell_m) + 1), bool
        )

    def cell_centres(self) -> np.ndarray:
        ys, xs = np.mgrid[0 : self.grid.shape[0], 0 : self.grid.shape[1]]
        return np.stack(
            [self.x0 + (xs.ravel() + 0.5) * self.cell, self.y0 + (ys.ravel() + 0.5) * self.cell], 1
        )

    def _cells(
        self, centre: np.ndarray, length: float, width: float, yaw: float
    ) -> tuple[np.ndarray, np.ndarray]:
        half = 0.5 * np.hypot(length, width)
        ix0 = int(np.floor((centre[0] - half - self.x0) / self.cell))
        iy0 = int(np.floor((centre[1] - half - self.y0) / self.cell))
        n = int(np.ceil(2 * half / self.cell)) + 1
        ys, xs = np.mgrid[iy0 : iy0 + n, ix0 : ix0 + n]
        px = self.x0 + (xs + 0.5) * self.cell - centre[0]
        py = self.y0 + (ys + 0.5) * self.cell - centre[1]
        c, s = np.cos(yaw), np.sin(yaw)
        inside = (np.abs(c * px + s * py) <= length / 2) & (np.abs(-s * px + c * py) <= width / 2)
        return ys[inside], xs[inside]

    def free(self, centre: np.ndarray, length: float, width: float, yaw: float) -> bool:
        ys, xs = self._cells(centre, length, width, yaw)
        h, w = self.grid.shape
        if len(ys) == 0 or ys.min() < 0 or xs.min() < 0 or ys.max() >= h or xs.max() >= w:
            return False
        return not self.grid[ys, xs].any()

    def reserve(self, centre: np.ndarray, length: float, width: float, yaw: float) -> None:
        ys, xs = self._cells(centre, length, width, yaw)
        h, w = self.grid.shape
        ok = (ys >= 0) & (xs >= 0) & (ys < h) & (xs < w)
        self.grid[ys[ok], xs[ok]] = True


# -----------------------------------------------------------------------------------------------
# layouts
def town_layout(rng: np.random.Generator, size_m: float) -> tuple[RoadNetwork, dict]:
    """A jittered grid of blocks 55-85 m wide; a few links are missing so blocks are not all
    alike."""
    spacing = rng.uniform(58.0, 80.0)
    n = max(2, int(round(size_m / spacing)) + 1)
    xs = np.cumsum(np.concatenate([[0.0], rng.uniform(0.8, 1.2, n - 1) * spacing]))
    ys = np.cumsum(np.concatenate([[0.0], rng.uniform(0.8, 1.2, n - 1) * spacing]))
    xs -= xs.mean()
    ys -= ys.mean()
    gx, gy = np.meshgrid(xs, ys)
    nodes = np.stack([gx.ravel(), gy.ravel()], 1) + rng.normal(0, 2.0, (n * n, 2))
    net = RoadNetwork(nodes)
    main_row, main_col = int(rng.integers(n)), int(rng.integers(n))
    for r in range(n):
        for c in range(n):
            i = r * n + c
            if c + 1 < n and (n <= 2 or rng.random() > 0.08 or r == main_row):
                net.add(i, i + 1, 7.0 if r == main_row else rng.choice([4.5, 5.5, 6.0]))
            if r + 1 < n and (n <= 2 or rng.random() > 0.08 or c == main_col):
                net.add(i, i + n, 7.0 if c == main_col else rng.choice([4.5, 5.5, 6.0]))
    return net, {"floors": (2, 7), "frontage_fill": 0.85, "tree_prob": 0.35}


def roundabout_layout(rng: np.random.Generator, size_m: float) -> tuple[RoadNetwork, dict]:
    """A ring of radius ~25 m, 4-5 arms, an outer ring road joining the arms, plus a few spurs."""
    arms = int(rng.integers(4, 6))
    radius = rng.uniform(20.0, 28.0)
    outer = max(0.45 * size_m, radius + 45.0)
    angles = np.sort(
        np.arange(arms) * 2 * np.pi / arms
        + rng.uniform(-0.25, 0.25, arms)
        + rng.uniform(0, 2 * np.pi)
    )
    ring = radius * np.stack([np.cos(angles), np.sin(angles)], 1)
    far_r = outer * rng.uniform(0.9, 1.1, arms)
    far = far_r[:, None] * np.stack([np.cos(angles), np.sin(angles)], 1)
    net = RoadNetwork(np.concatenate([ring, far]))
    for k in range(arms):
        a0, a1 = angles[k], angles[(k + 1) % arms] + (2 * np.pi if k + 1 == arms else 0.0)
        net.add(k, (k + 1) % arms, 5.0, via=arc(np.zeros(2), radius, a0, a1, 6))
        net.add(k, arms + k, rng.choice([5.5, 6.5]))
        r_mid = 0.5 * (far_r[k] + far_r[(k + 1) % arms])
        net.add(arms + k, arms + (k + 1) % arms, 5.0, via=arc(np.zeros(2), r_mid, a0, a1, 5))
    return net, {
        "floors": (2, 9),
        "frontage_fill": 0.75,
        "tree_prob": 0.45,
        "island_m": radius - 5.0,
    }


def bridge_layout(rng: np.random.Generator, size_m: float) -> tuple[RoadNetwork, dict]:
    """A river along x, riverside roads on both banks, one or two bridges and side streets to the
    north."""
    half = size_m / 2
    river_half = rng.uniform(18.0, 28.0)
    bank = river_half + 12.0
    min_gap_m = min(MIN_STREET_GAP_M, size_m / 8)  # tiny test places still find room
    for _ in range(1000):
        xs = np.sort(rng.uniform(-half * 0.9, half * 0.9, 4))
        bridge_x = [xs[1], xs[2]] if size_m > 250 else [0.5 * (xs[1] + xs[2])]
        north_x = np.unique(np.concatenate([[-half, half], bridge_x, [xs[0], xs[3]]]))
        # Redraw streets closer than a block: their carriageways would overlap, and one street's
        # kerb trees would stand on the other's lane (a sensor inside a trunk sees nothing).
        # A draw that is far enough apart is kept as it is, so such worlds do not change.
        if np.diff(north_x).min() >= min_gap_m:
            break
    else:
        raise ValueError(f"bridge place of {size_m} m: no room for its streets")
    nodes = (
        [(x, bank) for x in north_x]
        + [(x, -bank) for x in bridge_x]
        + [(-half, -bank), (half, -bank)]
    )
    nodes += [(x + rng.normal(0, 3), bank + rng.uniform(60.0, 90.0)) for x in north_x[1:-1]]
    net = RoadNetwork(np.asarray(nodes, float))
    m = len(north_x)
    for k in range(m - 1):
        net.add(k, k + 1, 6.5)  # riverside road, north bank
    south = [m + j for j in range(len(bridge_x))] + [m + len(bridge_x), m + len(bridge_x) + 1]
    south_sorted = sorted(south, key=lambda i: net.nodes_m[i, 0])
    for i, j in zip(south_sorted[:-1], south_sorted[1:], strict=True):
        net.add(i, j, 5.5)
    for j, x in enumerate(bridge_x):
        k = int(np.argmin(np.abs(north_x - x)))
        net.add(k, m + j, 6.0, bridge=True)
    for q, k in enumerate(range(1, m - 1)):
        net.add(k, m + len(bridge_x) + 2 + q, 4.5)
    style = {
        "floors": (2, 6),
        "frontage_fill": 0.7,
        "tree_prob": 0.55,
        "river": (-river_half, river_half),
    }
    return net, style


LAYOUTS = {"town": town_layout, "roundabout": roundabout_layout, "bridge": bridge_layout}


# ------------------------------------------------------------------------------------------
# population
def build_world(kind: str, rng: np.random.Generator, size_m: float = 260.0) -> World:
    """A seeded place of type `kind` ('town', 'roundabout', 'bridge') about `size_m` across."""
    if kind not in LAYOUTS:
        raise ValueError(f"unknown place kind {kind!r}; known: {', '.join(PLACE_KINDS)}")
    roads, style = LAYOUTS[kind](rng, size_m)
    terrain = Terrain.random(rng, amplitude_m=0.6 if kind == "bridge" else 1.5)
    lo = roads.nodes_m.min(0) - 70.0
    hi = roads.nodes_m.max(0) + 70.0
    extent = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
    river = style.get("river")

    occ = Occupancy(extent)
    centres = occ.cell_centres()
    clear = roads.clearance(centres)
    reserved = clear < SIDEWALK_M + 0.5
    if river is not None:
        reserved |= (centres[:, 1] > river[0] - 4.0) & (centres[:, 1] < river[1] + 4.0)
    if "island_m" in style:
        reserved |= np.linalg.norm(centres, axis=1) < style["island_m"] + 1.0
    occ.grid |= reserved.reshape(occ.grid.shape)

    static = MeshBuilder(rng)
    _ground(static, roads, terrain, extent, river)
    _curbs(static, roads, terrain, river)
    if "island_m" in style:
        _island(static, rng, terrain, style["island_m"])
    if river is not None:
        _bridges(static, rng, roads, terrain, river)

    buildings: list[MeshParts] = []
    spare: list[MeshParts] = []
    trees: list[tuple[float, ...]] = []
    parking: list[tuple[float, ...]] = []
    spots: list[tuple[float, ...]] = []
    for edge in roads.edges:
        for side in (-1.0, 1.0):
            _frontage(
                rng,
                roads,
                edge,
                side,
                terrain,
                occ,
                style,
                static,
                buildings,
                spare,
                trees,
                parking,
                spots,
                river,
            )
    _background(rng, roads, terrain, occ, style, extent, buildings, trees)
    return World(
        kind=kind,
        extent_m=extent,
        terrain=terrain,
        roads=roads,
        static=static.build(),
        buildings=buildings,
        spare_buildings=spare,
        trees=np.asarray(trees, float).reshape(-1, 6),
        parking=np.asarray(parking, float).reshape(-1, 4),
        sidewalk_spots=np.asarray(spots, float).reshape(-1, 3),
        river_y_m=river,
    )


def _ground(mb: MeshBuilder, roads: RoadNetwork, terrain: Terrain, extent, river) -> None:
    """Terrain grid (2 m cells) over the populated area; asphalt/pavement/grass/water by
    position."""
    x0, x1, y0, y1 = extent
    xs = np.arange(x0, x1 + GROUND_CELL_M, GROUND_CELL_M)
    ys = np.arange(y0, y1 + GROUND_CELL_M, GROUND_CELL_M)
    gx, gy = np.meshgrid(xs, ys)
    z = terrain.height(gx, gy)
    if river is not None:
        centres = np.stack([gx.ravel(), gy.ravel()], 1)
        on_bridge = roads.bridge_clearance(centres).reshape(gx.shape) < 1.5
        in_river = (gy > river[0]) & (gy < river[1]) & ~on_bridge
        z = np.where(in_river, z - RIVER_DEPTH_M, z)
    verts = np.stack([gx.ravel(), gy.ravel(), z.ravel()], 1)
    nx = len(xs)
    r, c = np.mgrid[0 : len(ys) - 1, 0 : nx - 1]
    v00 = (r * nx + c).ravel()
    quads = np.stack([v00, v00 + 1, v00 + nx + 1, v00 + nx], 1)  # (Q, 4)
    cell_xy = verts[quads, :2].mean(1)
    clear = roads.clearance(cell_xy)
    material = np.where(
        clear < 0,
        Material.ASPHALT,
        np.where(clear < SIDEWALK_M + 2.0, Material.PAVEMENT, Material.GRASS),
    )
    if river is not None:
        low = verts[quads, 2].min(1) < terrain.height(cell_xy[:, 0], cell_xy[:, 1]) - 1.0
        material = np.where(low, Material.WATER, material)
    for mat in np.unique(material):
        q = quads[material == mat]
        faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
        mb.add(verts, faces, Material(int(mat)))
    # Skirt: four big flat quads around the populated area, at its mean height.
    zm = float(z.mean())
    big = [
        (x0 - SKIRT_M, x0, y0 - SKIRT_M, y1 + SKIRT_M),
        (x1, x1 + SKIRT_M, y0 - SKIRT_M, y1 + SKIRT_M),
        (x0, x1, y0 - SKIRT_M, y0),
        (x0, x1, y1, y1 + SKIRT_M),
    ]
    for a0, a1, b0, b1 in big:
        v = np.array([[a0, b0, zm], [a1, b0, zm], [a1, b1, zm], [a0, b1, zm]])
        mb.add(v, np.array([[0, 1, 2], [0, 2, 3]]), Material.GRASS)


def _edge_pieces(polyline: np.ndarray, max_len_m: float = 8.0):
    """Yield (start, direction, length) pieces of at most `max_len_m` along a polyline."""
    for p, q in zip(polyline[:-1], polyline[1:], strict=True):
        seg = q - p
        length = float(np.linalg.norm(seg))
        if length < 1e-6:
            continue
        d = seg / length
        n = int(np.ceil(length / max_len_m))
        for k in range(n):
            yield p + d * (k * length / n), d, length / n


def _end_clip(roads: RoadNetwork, node: int) -> float:
    inc = roads.incident(node)
    if len(inc) <= 1:
        return 0.0
    return max(roads.edges[i].half_width_m for i, _ in inc) + SIDEWALK_M


def _curbs(mb: MeshBuilder, roads: RoadNetwork, terrain: Terrain, river) -> None:
    """Raised sidewalks (kerb 0.15 m) on both sides of every edge, cut back at intersections."""
    for e in roads.edges:
        total = e.length_m
        clip_a, clip_b = _end_clip(roads, e.a), _end_clip(roads, e.b)
        s = 0.0
        for start, d, length in _edge_pieces(e.polyline_m):
            lo, hi = max(s, clip_a), min(s + length, total - clip_b)
            s += length
            if hi - lo < 0.5:
                continue
            mid_s = 0.5 * (lo + hi) - (s - length)
            normal = np.array([-d[1], d[0]])
            for side in (-1.0, 1.0):
                c = start + d * mid_s + side * normal * (e.half_width_m + SIDEWALK_M / 2)
                if river is not None and river[0] - 2 < c[1] < river[1] + 2:
                    if e.bridge:  # parapet instead of a sidewalk on the bridge
                        zc = terrain.height(c[0], c[1])
                        mb.box(
                            [c[0], c[1], zc + 0.55],
                            [hi - lo, 0.4, 1.1],
                            np.arctan2(d[1], d[0]),
                            Material.CONCRETE,
                        )
                    continue
                zc = float(terrain.height(c[0], c[1]))
                mb.box(
                    [c[0], c[1], zc + CURB_HEIGHT_M / 2],
                    [hi - lo, SIDEWALK_M, CURB_HEIGHT_M],
                    np.arctan2(d[1], d[0]),
                    Material.PAVEMENT,
                )


def _island(mb: MeshBuilder, rng: np.random.Generator, terrain: Terrain, radius_m: float) -> None:
    """Roundabout island: kerbed disc, bushes, a few trees and a monument."""
    z0 = float(terrain.height(0.0, 0.0))
    mb.cylinder([0.0, 0.0, z0], radius_m, 0.3, Material.CONCRETE, sections=32)
    for a in np.linspace(0, 2 * np.pi, 14, endpoint=False) + rng.uniform(0, 0.4):
        r = radius_m * rng.uniform(0.6, 0.9)
        mb.blob(
            [r * np.cos(a), r * np.sin(a), z0 + 0.9], [1.5, 1.5, 0.8], 0.3, Material.VEGETATION, 0.3
        )
    kind = rng.integers(3)
    if kind == 0:
        mb.box([0.0, 0.0, z0 + 4.0], [2.0, 2.0, 8.0], rng.uniform(0, np.pi), Material.CONCRETE)
    elif kind == 1:
        mb.cylinder([0.0, 0.0, z0], 1.0, 12.0, Material.POLE, sections=12)
    else:
        mb.blob([0.0, 0.0, z0 + 2.5], [3.0, 3.0, 2.5], 0.1, Material.CONCRETE, 0.0)


def _bridges(
    mb: MeshBuilder, rng: np.random.Generator, roads: RoadNetwork, terrain: Terrain, river
) -> None:
    """Deck underside, piers in the water and embankment walls along both banks."""
    for e in roads.edges:
        if not e.bridge:
            continue
        p, q = e.polyline_m[0], e.polyline_m[-1]
        d = (q - p) / np.linalg.norm(q - p)
        yaw = np.arctan2(d[1], d[0])
        centre = 0.5 * (p + q)
        z = float(terrain.height(centre[0], centre[1]))
        span = river[1] - river[0] + 8.0
        mb.box(
            [centre[0], centre[1], z - 0.7],
            [span, 2 * e.half_width_m + 1.0, 1.2],
            yaw,
            Material.CONCRETE,
        )
        for t in np.linspace(-0.3, 0.3, 3):
            pc = centre + d * t * span
            mb.box(
                [pc[0], pc[1], z - RIVER_DEPTH_M / 2 - 0.7],
                [1.5, 2 * e.half_width_m, RIVER_DEPTH_M],
                yaw,
                Material.CONCRETE,
            )
    x0, x1 = roads.nodes_m[:, 0].min() - 70, roads.nodes_m[:, 0].max() + 70
    for y in river:
        for x in np.arange(x0, x1, 10.0):
            c = np.array([x + 5.0, y])
            along = np.stack([np.linspace(x, x + 10.0, 11), np.full(11, y)], 1)
            if roads.bridge_clearance(along).min() < 1.0:  # the wall stops short of the deck
                continue
            z = float(terrain.height(c[0], c[1]))
            mb.box(
                [c[0], c[1], z - RIVER_DEPTH_M / 2 + 0.4],
                [10.0, 0.6, RIVER_DEPTH_M + 0.8],
                0.0,
                Material.WALL,
            )
            if rng.random() < 0.6:  # railing on the embankment
                mb.box([c[0], c[1], z + 0.9], [10.0, 0.1, 0.15], 0.0, Material.POLE)


def _frontage(
    rng,
    roads,
    edge,
    side,
    terrain,
    occ,
    style,
    static,
    buildings,
    spare,
    trees,
    parking,
    spots,
    river,
):
    """Walk one side of an edge: street furniture on the sidewalk, parking by the kerb, lots
    behind."""
    total = edge.length_m
    clip_a, clip_b = _end_clip(roads, edge.a), _end_clip(roads, edge.b)
    hw = edge.half_width_m
    s_acc = 0.0
    for p, q in zip(edge.polyline_m[:-1], edge.polyline_m[1:], strict=True):
        seg_len = float(np.linalg.norm(q - p))
        if seg_len < 1e-6:
            continue
        d = (q - p) / seg_len
        n = side * np.array([-d[1], d[0]])
        yaw = float(np.arctan2(d[1], d[0]))
        lo, hi = max(0.0, clip_a - s_acc), min(seg_len, total - clip_b - s_acc)
        s_acc += seg_len
        if hi - lo < 4.0:
            continue

        def at(s: float, offset: float, p=p, d=d, n=n) -> np.ndarray:
            return p + d * s + n * offset

        def over_river(xy: np.ndarray) -> bool:
            return river is not None and river[0] - 6 < xy[1] < river[1] + 6

        # Street furniture: lamps and trees on the sidewalk, signs now and then.
        s = lo + rng.uniform(2.0, 10.0)
        while s < hi - 2.0:
            xy = at(s, hw + 0.6)
            if not over_river(xy):
                z = float(terrain.height(*xy)) + CURB_HEIGHT_M
                static.cylinder([xy[0], xy[1], z], 0.12, rng.uniform(7.0, 9.0), Material.POLE)
                arm = at(s, hw - 0.8)
                static.box([arm[0], arm[1], z + 7.5], [0.3, 2.6, 0.25], yaw, Material.POLE)
            s += rng.uniform(22.0, 32.0)
        s = lo + rng.uniform(1.0, 6.0)
        while s < hi - 1.0:
            xy = at(s, hw + SIDEWALK_M - 0.9)
            if rng.random() < style["tree_prob"] and not over_river(xy):
                trees.append(
                    (
                        xy[0],
                        xy[1],
                        float(terrain.height(*xy)) + CURB_HEIGHT_M,
                        rng.uniform(2.0, 3.5),
                        rng.uniform(1.8, 3.8),
                        rng.uniform(2.5, 5.0),
                    )
                )
            elif rng.random() < 0.06 and not over_river(xy):
                z = float(terrain.height(*xy)) + CURB_HEIGHT_M
                static.cylinder([xy[0], xy[1], z], 0.05, 2.6, Material.POLE, sections=6)
                static.box([xy[0], xy[1], z + 2.2], [0.05, 0.7, 0.7], yaw, Material.SIGN)
            if rng.random() < 0.5 and not over_river(xy):
                spots.append((xy[0] - n[0] * 1.2, xy[1] - n[1] * 1.2, yaw))
            s += rng.uniform(7.0, 12.0)
        # Parking slots along the kerb (not on bridges, not too close to intersections).
        if hw >= 4.5 and not edge.bridge:
            s = lo + 3.0
            while s < hi - 3.0:
                xy = at(s, hw - 1.1)
                if not over_river(xy):
                    parking.append(
                        (
                            xy[0],
                            xy[1],
                            float(terrain.height(*xy)),
                            yaw + (np.pi if rng.random() < 0.1 else 0.0),
                        )
                    )
                s += rng.uniform(5.6, 7.0)
        # Lots behind the sidewalk: buildings, or an open lot with a wall/fence and a hedge.
        s = lo
        while s < hi - 6.0:
            width = min(rng.uniform(9.0, 26.0), hi - s)
            depth = rng.uniform(9.0, 20.0)
            setback = rng.choice([0.3, 0.5, 1.0, 2.5, 4.0, 6.0])
            centre = at(s + width / 2, hw + SIDEWALK_M + setback + depth / 2)
            if occ.free(centre, width, depth, yaw) and not over_river(centre):
                occ.reserve(centre, width + 1.0, depth + 1.0, yaw)
                z = float(terrain.height(*centre))
                if rng.random() < style["frontage_fill"]:
                    parts = building_mesh(
                        rng, centre, width - 0.8, depth, yaw, z, style["floors"], n
                    )
                    (spare if rng.random() < 0.04 else buildings).append(parts)
                else:
                    _open_lot(
                        static,
                        rng,
                        at(s + width / 2, hw + SIDEWALK_M + 0.3),
                        width,
                        yaw,
                        terrain,
                        trees,
                        centre,
                        depth,
                    )
            s += width + rng.choice([0.0, 0.0, 1.0, 3.0])


def _open_lot(mb: MeshBuilder, rng, front_xy, width, yaw, terrain, trees, centre, depth) -> None:
    z = float(terrain.height(*front_xy))
    kind = rng.integers(3)
    if kind == 0:
        mb.box([front_xy[0], front_xy[1], z + 0.8], [width, 0.3, 1.6], yaw, Material.WALL)
    elif kind == 1:
        mb.box(
            [front_xy[0], front_xy[1], z + 0.9],
            [width, 0.08, 1.8],
            yaw,
            Material.FENCE,
            pass_prob=0.55,
        )
    else:
        mb.blob(
            [front_xy[0], front_xy[1], z + 0.8],
            [width / 2, 0.8, 0.9],
            0.25,
            Material.VEGETATION,
            0.35,
        )
    for _ in range(int(rng.integers(0, 3))):
        xy = centre + rng.uniform(-0.3, 0.3, 2) * np.array([width, depth])
        trees.append(
            (
                xy[0],
                xy[1],
                float(terrain.height(*xy)),
                rng.uniform(2.0, 4.0),
                rng.uniform(2.5, 5.0),
                rng.uniform(3.0, 6.0),
            )
        )


def building_mesh(
    rng: np.random.Generator,
    centre: np.ndarray,
    width_m: float,
    depth_m: float,
    yaw: float,
    z0: float,
    floors: tuple[int, int],
    street_normal: np.ndarray,
) -> MeshParts:
    """One building: main volume (+ L wing or set-back upper storeys), facade relief and roof
    clutter.

    Relief on the street side: balconies on some storeys, an arcade of columns with a recessed
    ground
    floor, or vertical pilasters; glass bands with low reflectivity.
    """
    mb = MeshBuilder(rng)
    n_floors = int(rng.integers(floors[0], floors[1] + 1))
    storey = rng.uniform(2.9, 3.6)
    height = n_floors * storey
    c, s = np.cos(yaw), np.sin(yaw)
    along, inward = np.array([c, s]), -np.asarray(street_normal, float)

    def xy(
        u: float, v: float
    ) -> np.ndarray:  # u along the street, v away from it, from the lot centre
        return centre + along * u + inward * v

    style = rng.integers(4)
    front = -depth_m / 2  # v of the street facade
    # Draw every choice first (fixed order), then build: all volumes stay inside the lot.
    top = int(rng.integers(1, 3)) if style == 2 and n_floors >= 4 else 0  # set-back top storeys
    l_shape = rng.random() < 0.3
    wing_w = width_m * rng.uniform(0.3, 0.5) if l_shape else 0.0
    sign = rng.choice([-1.0, 1.0]) if l_shape else 1.0
    d_main = depth_m * 0.55 if l_shape else depth_m  # an L: front range + a wing along one side
    v_main = front + d_main / 2
    if style == 1 and n_floors >= 3:  # arcade: recessed ground floor behind columns
        g = xy(0.0, v_main + 1.5)
        mb.box(
            [g[0], g[1], z0 + storey / 2], [width_m, d_main - 3.0, storey], yaw, Material.BUILDING
        )
        u = xy(0.0, v_main)
        mb.box(
            [u[0], u[1], z0 + storey + (height - storey) / 2],
            [width_m, d_main, height - storey],
            yaw,
            Material.BUILDING,
        )
        for k in np.arange(-width_m / 2 + 1.0, width_m / 2, 3.5):
            col = xy(k, front + 0.3)
            mb.box([col[0], col[1], z0 + storey / 2], [0.5, 0.5, storey], yaw, Material.CONCRETE)
    else:
        m = xy(0.0, v_main)
        mb.box([m[0], m[1], z0 + height / 2], [width_m, d_main, height], yaw, Material.BUILDING)
    if top:
        t = xy(0.0, v_main + 1.5)
        mb.box(
            [t[0], t[1], z0 + height + top * storey / 2],
            [width_m * 0.8, d_main - 3.0, top * storey],
            yaw,
            Material.BUILDING,
        )
    if l_shape:  # the wing fills the back of the lot on one side, a little lower
        wing_d = depth_m - d_main
        w = xy(sign * (width_m - wing_w) / 2, front + d_main + wing_d / 2)
        mb.box(
            [w[0], w[1], z0 + height * 0.4], [wing_w, wing_d, height * 0.8], yaw, Material.BUILDING
        )
    if style == 0 and n_floors >= 2:  # balconies
        per_row = max(1, int(width_m // 4.5))
        for f in range(1, n_floors):
            for k in range(per_row):
                if rng.random() < 0.7:
                    u = -width_m / 2 + (k + 0.5) * width_m / per_row
                    b = xy(u, front - 0.6)
                    mb.box(
                        [b[0], b[1], z0 + f * storey + 0.5], [2.4, 1.2, 1.0], yaw, Material.CONCRETE
                    )
    elif style == 3:  # pilasters
        for u in np.linspace(-width_m / 2 + 0.4, width_m / 2 - 0.4, max(2, int(width_m // 5))):
            pl = xy(u, front - 0.25)
            mb.box([pl[0], pl[1], z0 + height / 2], [0.6, 0.5, height], yaw, Material.BUILDING)
    for f in range(n_floors):  # glass bands just proud of the facade
        if rng.random() < 0.6:
            g = xy(0.0, front - 0.05)
            mb.box(
                [g[0], g[1], z0 + (f + 0.55) * storey],
                [width_m * 0.8, 0.1, storey * 0.45],
                yaw,
                Material.GLASS,
            )
    for _ in range(int(rng.integers(0, 3))):  # roof boxes: stairwells, plant rooms
        r = xy(rng.uniform(-0.3, 0.3) * width_m, v_main + rng.uniform(-0.2, 0.2) * d_main)
        mb.box(
            [r[0], r[1], z0 + height + 1.2],
            [rng.uniform(2, 5), rng.uniform(2, 5), 2.4],
            yaw,
            Material.BUILDING,
        )
    return mb.build()


def _background(
    rng, roads, terrain, occ, style, extent, buildings, trees, tries: int = 400
) -> None:
    """Fill block interiors and the outskirts: buildings where there is room, else trees."""
    x0, x1, y0, y1 = extent
    starts, ends, _ = roads.segments()
    seg_yaw = np.arctan2(ends[:, 1] - starts[:, 1], ends[:, 0] - starts[:, 0])
    mids = 0.5 * (starts + ends)
    area_factor = (x1 - x0) * (y1 - y0) / 400.0**2  # 400 tries fill a 400 m x 400 m place
    for _ in range(int(tries * max(1.0, area_factor))):
        centre = np.array([rng.uniform(x0 + 10, x1 - 10), rng.uniform(y0 + 10, y1 - 10)])
        nearest = int(np.argmin(np.linalg.norm(mids - centre, axis=1)))
        yaw = float(seg_yaw[nearest])
        w, d = rng.uniform(10.0, 30.0), rng.uniform(10.0, 22.0)
        if occ.free(centre, w + 2, d + 2, yaw):
            occ.reserve(centre, w + 2, d + 2, yaw)
            normal = np.array([-np.sin(yaw), np.cos(yaw)])
            if np.dot(mids[nearest] - centre, normal) < 0:  # the street facade faces the road
                normal = -normal
            buildings.append(
                building_mesh(
                    rng, centre, w, d, yaw, float(terrain.height(*centre)), style["floors"], normal
                )
            )
        elif occ.free(centre, 3, 3, 0.0) and rng.random() < 0.5:
            occ.reserve(centre, 3, 3, 0.0)
            trees.append(
                (
                    centre[0],
                    centre[1],
                    float(terrain.height(*centre)),
                    rng.uniform(2.0, 4.0),
                    rng.uniform(2.5, 5.0),
                    rng.uniform(3.0, 6.0),
                )
            )


def car_arrays(
    centre_xy: np.ndarray, z: float, yaw: float, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Body + cabin boxes of a car, van or SUV."""
    kind = rng.choice(3, p=[0.6, 0.25, 0.15])
    length, width, body_h, cab_h = [
        (4.4, 1.8, 0.8, 0.55),
        (4.8, 1.9, 1.0, 0.7),
        (5.3, 2.0, 1.9, 0.0),
    ][kind]
    length *= rng.uniform(0.92, 1.08)
    c = np.array([centre_xy[0], centre_xy[1], z + 0.3 + body_h / 2])
    out = [box_arrays(c, np.array([length, width, body_h]), yaw)]
    if cab_h > 0:
        shift = -0.1 * length * np.array([np.cos(yaw), np.sin(yaw), 0.0])
        cab = c + shift + np.array([0.0, 0.0, body_h / 2 + cab_h / 2])
        out.append(box_arrays(cab, np.array([length * 0.55, width * 0.92, cab_h]), yaw))
    return out
