"""Pre-flight check of a simulation preset, without ray casting: how close does any session route
come to a tree trunk or to low street furniture (poles, signs, walls, fences)?

A route through such an object puts the sensor inside it, and that frame returns no point (the
SimHeLiPR Bridge bug of docs/BENCHMARK.md 5.3). Plans every place of the preset (about 10 min of
one core for `paper`), so run it before a long `helios simulate`.

    python scripts/check_routes_clear.py --preset paper --seed 0
"""

from __future__ import annotations

import argparse

import numpy as np


def closest_obstacle_m(plan) -> float:
    """Smallest horizontal distance from a route position of the place to a trunk or low
    furniture."""
    from scipy.spatial import cKDTree

    from helios_lpr.simulation.world import low_furniture_xy_m

    world = plan.world
    tree = cKDTree(np.concatenate([world.trees[:, :2], low_furniture_xy_m(world)]))
    return min(float(tree.query(r.positions_m[:, :2])[0].min()) for r in plan.routes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--min-m", type=float, default=1.0, help="fail below this distance")
    args = parser.parse_args()

    from helios_lpr.simulation.dataset import plan_place
    from helios_lpr.simulation.presets import get_preset

    spec = get_preset(args.preset)
    worst = np.inf
    for i, place in enumerate(spec.places):
        d = closest_obstacle_m(plan_place(place, i, args.seed, spec.keyframe_m))
        worst = min(worst, d)
        print(f"{place.name} ({place.kind}): closest trunk or furniture to a route {d:.2f} m")
    print(f"closest over the preset: {worst:.2f} m")
    if worst < args.min_m:
        raise SystemExit(f"a route passes within {worst:.2f} m of an obstacle (< {args.min_m} m)")


if __name__ == "__main__":
    main()
