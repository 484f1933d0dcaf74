"""Exploration planner benchmark: one planner step (goal choice + path, ``Planner.plan``) on a
40 m x 15 m floor (a corridor along the middle, six rooms on each side with open doors), for every gain
variant, at poses spread over the floor after the robot has mapped it from the corridor. Medians and
maxima over the poses and ``--repeats`` rounds, in one run on this machine.

    python -m occdiff.bench.explore --json bench/results/explore-planner-cpu.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.bench import module_main, write_json
from occdiff.shared.machine import describe_machine

TARGET_MS = 200.0




def floor_world() -> Any:
    """40 m x 15 m: a 3 m corridor at y 6-9 m, rooms of 6.6 m x 6 m on both sides, 1 m doors, 2.6 m ceiling."""
    from occdiff.sim.world import ChunkedGrid, World

    lo, hi = (-40, -40, -22), (440, 190, 32)
    g = ChunkedGrid(lo, tuple(b - a for a, b in zip(lo, hi, strict=True)))
    g.paint_box(-2, 402, -2, 152, -1, 0)
    g.paint_box(-2, 402, -2, 152, 26, 27)
    for box in ((-2, 0, -2, 152), (400, 402, -2, 152), (-2, 402, -2, 0), (-2, 402, 150, 152)):
        g.paint_box(*box, 0, 26)
    free = np.zeros((hi[0] - lo[0], hi[1] - lo[1]), dtype=bool)
    free[40:440, 40:190] = True
    for y0, y1 in ((59, 61), (89, 91)):  # corridor walls with a door per room
        for r in range(6):
            x0, x1 = r * 66 + 2, r * 66 + 66
            d = x0 + 28
            g.paint_box(x0, d, y0, y1, 0, 26)
            g.paint_box(d + 10, x1, y0, y1, 0, 26)
            free[x0 + 40:d + 40, y0 + 40:y1 + 40] = False
            free[d + 50:x1 + 40, y0 + 40:y1 + 40] = False
    for r in range(1, 6):  # walls between rooms
        x = r * 66
        g.paint_box(x, x + 2, 0, 59, 0, 26)
        g.paint_box(x, x + 2, 91, 150, 0, 26)
        free[x + 40:x + 42, 40:99] = False
        free[x + 40:x + 42, 131:190] = False
    return World.from_grid("floor-40x15", g, free_2d=free, floor_z=0.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--columns", type=int, default=1024, help="LiDAR columns of the mapping scans")


def run(args: argparse.Namespace) -> int:
    from occdiff.client.explore import ExploreConfig, PredictionLayer
    from occdiff.client.explore.planner import Planner
    from occdiff.client.mapping import OccupancyMap
    from occdiff.sim.lidar import Lidar

    world = floor_world()
    lidar = Lidar(columns=args.columns, seed=0)
    occ = OccupancyMap(0.1)
    drive = [np.array([x, 7.5, 0.0, 0.0]) for x in np.arange(1.0, 39.5, 0.5)]
    for pose in drive:  # the robot drove the corridor; the rooms are seen through their doors
        pts, origin = lidar.scan(world, pose)
        occ.insert_scan(pts, origin)
    layer = PredictionLayer()  # predictions: the truth's cubes around the corridor (what a model would add)
    from occdiff.shared.cube import DEFAULT_GEOMETRY, OCCUPIED

    for x in np.arange(3.2, 40.0, 6.4):
        for y in (3.0, 12.0):
            origin = DEFAULT_GEOMETRY.origin_for_center((x, y, 1.0))
            truth = world.cube(origin) == OCCUPIED
            layer.add(origin, np.stack([truth, truth, truth]))
            occ.merge(origin, DEFAULT_GEOMETRY, np.stack([truth, truth, truth]))
    poses = [np.array([x, 7.5, 0.0, 0.0]) for x in (2.0, 10.0, 20.0, 30.0, 38.0)]
    out: dict[str, Any] = {"machine": describe_machine(("numba",)), "world": world.name, "map_observed_voxels": occ.n_observed,
                           "target_ms": TARGET_MS, "repeats": args.repeats, "variants": {}}
    for variant in ("sensor", "blocked", "expected", "information"):
        planner = Planner(ExploreConfig(variant=variant))  # type: ignore[arg-type]
        planner.plan(occ, poses[0], layer)  # compile the kernels
        totals, parts = [], []
        for _ in range(args.repeats):
            for p in poses:
                t = time.perf_counter()
                step = planner.plan(occ, p, layer)
                totals.append((time.perf_counter() - t) * 1e3)
                parts.append(step.timings_ms)
        out["variants"][variant] = {
            "median_ms": float(np.median(totals)), "max_ms": float(np.max(totals)), "n": len(totals),
            "parts_median_ms": {k: float(np.median([d[k] for d in parts])) for k in parts[0]},
            "meets_target": bool(np.max(totals) <= TARGET_MS)}
        print(f"{variant}: planner step median {np.median(totals):.1f} ms, max {np.max(totals):.1f} ms", flush=True)
    if args.json is not None:
        write_json(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__.splitlines()[0]))
