"""Worlds, sessions and routes of the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from helios_lpr.simulation import build_world, make_session
from helios_lpr.simulation.mesh import Material, MeshBuilder
from helios_lpr.simulation.raycast import Scene, cast
from helios_lpr.simulation.session import make_route, session_path


def _low_furniture_clearance_m(world) -> float:
    """Distance from the lanes to the nearest pole, sign, wall or fence below the lamp arms."""
    from helios_lpr.simulation.world import low_furniture_xy_m

    return float(world.roads.clearance(low_furniture_xy_m(world)).min())


@pytest.fixture(scope="module")
def town():
    return build_world("town", np.random.default_rng(5), size_m=140.0)


@pytest.mark.parametrize("kind", ["town", "roundabout", "bridge"])
def test_every_place_kind_has_city_contents(kind):
    world = build_world(kind, np.random.default_rng(1), size_m=160.0)
    materials = set(np.unique(world.static.material).tolist())
    assert {Material.ASPHALT, Material.PAVEMENT, Material.POLE} <= materials
    assert len(world.buildings) >= 10 and len(world.trees) >= 10 and len(world.parking) >= 10
    heights = [b.vertices[:, 2].max() - b.vertices[:, 2].min() for b in world.buildings]
    assert np.ptp(heights) > 6.0  # varied heights
    # nothing built on a carriageway: every building vertex is off the road (balconies may overhang
    # the 3 m sidewalk)
    vertices = np.concatenate([b.vertices for b in world.buildings + world.spare_buildings])
    assert world.roads.clearance(vertices[:, :2]).min() > 2.5
    assert world.roads.clearance(world.trees[:, :2]).min() > 0.0  # trees stand off the lanes
    assert _low_furniture_clearance_m(world) > 0.0
    if kind == "bridge":
        assert Material.WATER in materials and any(e.bridge for e in world.roads.edges)
    # every node is reachable (routes can go anywhere)
    seen, todo = {0}, [0]
    while todo:
        for _, other in world.roads.incident(todo.pop()):
            if other not in seen:
                seen.add(other)
                todo.append(other)
    assert len(seen) == len(world.roads.nodes_m)


@pytest.mark.parametrize("seed", [1, 4])
def test_bridge_places_keep_trees_and_walls_off_the_lanes(seed):
    # These two seeds used to draw side streets 3-7 m apart (overlapping carriageways), and a
    # route then drove through a kerb tree of the other street: a frame inside a trunk, no points.
    from helios_lpr.simulation.world import MIN_STREET_GAP_M

    world = build_world("bridge", np.random.default_rng([seed, 99]), size_m=260.0)
    river_side = world.roads.nodes_m[:, 1] > world.river_y_m[1]
    bank_y = world.roads.nodes_m[river_side, 1].min()
    street_x = np.sort(world.roads.nodes_m[np.isclose(world.roads.nodes_m[:, 1], bank_y), 0])
    assert np.diff(street_x).min() >= MIN_STREET_GAP_M
    assert world.roads.clearance(world.trees[:, :2]).min() > 0.0
    assert _low_furniture_clearance_m(world) > 0.0  # embankment walls used to reach the deck


def test_same_seed_same_world_and_new_seed_new_world():
    a = build_world("roundabout", np.random.default_rng(3), size_m=150.0)
    b = build_world("roundabout", np.random.default_rng(3), size_m=150.0)
    c = build_world("roundabout", np.random.default_rng(4), size_m=150.0)
    np.testing.assert_array_equal(a.static.vertices, b.static.vertices)
    assert len(a.buildings) == len(b.buildings)
    assert a.static.vertices.shape != c.static.vertices.shape or not np.allclose(
        a.static.vertices, c.static.vertices
    )


def test_unknown_place_kind_is_rejected():
    with pytest.raises(ValueError, match="unknown place kind"):
        build_world("desert", np.random.default_rng(0))


def test_sessions_move_parked_cars_and_keep_the_static_world(town):
    s0 = make_session(town, 0, np.random.default_rng(10))
    s1 = make_session(town, 1, np.random.default_rng(11))
    n_static = len(town.static)
    np.testing.assert_array_equal(
        s0.parts.vertices[: len(town.static.vertices)], town.static.vertices
    )
    cars0 = s0.parts.vertices[s0.parts.faces[s0.parts.material == Material.CAR]].mean(1)[:, :2]
    cars1 = s1.parts.vertices[s1.parts.faces[s1.parts.material == Material.CAR]].mean(1)[:, :2]
    assert len(cars0) > 0 and len(cars1) > 0
    # per car face centre: is there a car face of the other session within 0.5 m? most are not
    d = np.linalg.norm(cars0[:, None, :] - cars1[None, ::12, :], axis=-1).min(1)
    assert np.mean(d > 0.5) > 0.4
    assert len(s0.parts) > n_static


def test_later_sessions_revisit_the_first_in_the_opposite_direction(town):
    rng = np.random.default_rng(2)
    first = session_path(town.roads, 0, 250.0, rng, None)
    r0 = make_route(town, first, rng)
    r1 = make_route(town, session_path(town.roads, 1, 250.0, rng, first), rng)
    p0, p1 = r0.positions_m[:, :2], r1.positions_m[:, :2]
    h0 = np.arctan2(r0.poses[:, 1, 0], r0.poses[:, 0, 0])
    h1 = np.arctan2(r1.poses[:, 1, 0], r1.poses[:, 0, 0])
    d = np.linalg.norm(p1[:, None] - p0[None], axis=-1)  # (T1, T0)
    near = d.min(1) < 6.0
    assert 0.2 < near.mean() < 1.0  # partial overlap
    dh = np.abs(np.angle(np.exp(1j * (h1[near] - h0[d[near].argmin(1)]))))
    assert np.mean(dh > np.deg2rad(150)) > 0.5  # driven the other way
    # right-hand lanes: opposite directions are offset to different sides of the centreline
    assert np.median(d[near].min(1)) > 1.0


def test_route_poses_are_rigid_and_follow_the_terrain(town):
    rng = np.random.default_rng(0)
    route = make_route(town, session_path(town.roads, 0, 120.0, rng, None), rng)
    rot = route.poses[:, :3, :3]
    np.testing.assert_allclose(
        rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9
    )
    xyz = route.positions_m
    np.testing.assert_allclose(xyz[:, 2], town.terrain.height(xyz[:, 0], xyz[:, 1]), atol=1e-9)
    step = np.linalg.norm(np.diff(xyz[:, :2], axis=0), axis=1)
    assert 0.5 < np.median(step) < 1.1  # 10 Hz at 5-11 m/s


def test_porous_faces_let_about_their_share_of_rays_through():
    mb = MeshBuilder(np.random.default_rng(0))
    screen = np.array([[10.0, -25, -25], [10.0, 25, -25], [10.0, 25, 25], [10.0, -25, 25]])
    mb.add(
        screen, np.array([[0, 1, 2], [0, 2, 3]]), Material.VEGETATION, pass_prob=0.5
    )  # one leafy layer
    mb.box(
        [20.0, 0.0, 0.0], [0.1, 50.0, 50.0], 0.0, Material.FENCE, pass_prob=0.5
    )  # two faces: 0.25 pass
    mb.box([30.0, 0.0, 0.0], [0.1, 50.0, 50.0], 0.0, Material.BUILDING)  # wall behind
    scene = Scene(mb.build())
    n = 20_000
    directions = np.tile([1.0, 0.0, 0.0], (n, 1))
    hits = cast([scene], np.zeros((n, 3)), directions, np.random.default_rng(1))
    assert np.mean(hits.distance_m > 15.0) == pytest.approx(0.5, abs=0.03)
    assert np.mean(hits.distance_m > 25.0) == pytest.approx(0.125, abs=0.02)
    assert set(np.unique(hits.material).tolist()) == {
        Material.VEGETATION,
        Material.FENCE,
        Material.BUILDING,
    }
    np.testing.assert_allclose(hits.cos_incidence, 1.0, atol=1e-5)


def test_no_car_is_parked_where_the_session_drives(town):
    rng = np.random.default_rng(4)
    route = make_route(town, session_path(town.roads, 0, 200.0, rng, None), rng)
    session = make_session(town, 0, np.random.default_rng(5), route.positions_m[:, :2])
    parts = session.parts
    car_xy = parts.vertices[parts.faces[parts.material == Material.CAR]].mean(1)[:, :2]
    gap = np.linalg.norm(car_xy[:, None] - route.positions_m[None, :, :2], axis=-1).min(1)
    assert len(car_xy) > 0 and gap.min() > 1.2  # the ego (1.9 m wide) never drives through a car
