"""``occdiff eval slab``: how much whole-cube IoU depends on the floor slab no sensor can see.

Procedural floors are one or two voxels thick, drawn at random per building; a LiDAR above the floor sees
only the top voxel. This experiment drives the simulated robot through held-out buildings, cuts a
robot-centric cube every ``--every`` poses, and scores the sensor-only cube and the geometric completion
(:mod:`occdiff.eval.baselines`, no learning) against the truth in two ways:

- ``all_voxels``: every voxel inside the world, the voxel under the floor's surface included (how truth
  was scored before :attr:`occdiff.sim.world.World.hide_under_floor`);
- ``known``: the truth as :meth:`World.cube` gives it, that voxel unknown and unscored.

Both are pooled IoU of occupied voxels over the cubes of a building. Each row also counts the geometric
completion's false occupied voxels (known truth) in columns without a floor voxel, i.e. outside the building,
and inside it. The JSON has one row per building with its slab thickness, and the machine it ran on::

    occdiff eval slab --seed 990000000 --seed 990000001 --json reports/floor-slab.json
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_arguments", "run", "slab_rows"]


def slab_rows(seeds: list[int], *, poses: int = 220, every: int = 4, sensor_height: float = 1.0,
              columns: int = 1024) -> list[dict[str, Any]]:
    """One row per building seed: its slab, cubes, and BL / GEO IoU under both scorings."""
    from occdiff.eval.baselines import geometric_completion, sensor_only
    from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN
    from occdiff.shared.metrics import counts_to_metrics, occupancy_counts
    from occdiff.sim.buildings import make_world
    from occdiff.sim.lidar import Lidar
    from occdiff.sim.observe import Observer
    from occdiff.sim.trajectory import trajectory

    geo = DEFAULT_GEOMETRY
    rows = []
    for seed in seeds:
        world = make_world(int(seed))
        lidar = Lidar(columns=columns, mount_height=sensor_height, max_range=7.0, seed=int(seed))
        obs, rng = Observer(world), np.random.default_rng(int(seed))
        counts = {f"{m}_{s}": Counter() for m in ("sensor_only", "geometric") for s in ("all_voxels", "known")}
        n, false_in, false_out, outside_share = 0, 0, 0, 0.0
        for i, pose in enumerate(trajectory(world, seed=int(seed))[:poses]):
            scan = lidar.cast(world, pose, rng=rng)
            obs.integrate(scan.endpoints, scan.origin, hit=scan.hit)
            if i % every:
                continue
            origin = geo.origin_for_center(scan.origin)
            truth, observed = world.cube(origin, geo), obs.cube(origin, geo)
            true_occ = world.occupied_block(
                origin, (geo.nx, geo.ny, geo.nz)).transpose(2, 0, 1)  # the slab's second voxel included
            n += 1
            # columns with no floor voxel: outside the building (beyond its outer walls, or a stairwell)
            outside = ~world.occupied_block((origin[0], origin[1], world.floor_k), (geo.nx, geo.ny, 1))[None, :, :, 0]
            outside_share += float(outside.mean())
            geometric = geometric_completion(observed)
            false = geometric & (truth == FREE)
            false_out += int(np.count_nonzero(false & outside))
            false_in += int(np.count_nonzero(false & ~outside))
            for m, pred in (("sensor_only", sensor_only(observed)), ("geometric", geometric)):
                counts[f"{m}_all_voxels"].update(occupancy_counts(pred, true_occ))
                counts[f"{m}_known"].update(occupancy_counts(pred, truth == OCCUPIED, region=truth != UNKNOWN))
        ious = {k: round(counts_to_metrics(c["tp"], c["fp"], c["fn"])["iou"], 4) for k, c in counts.items()}
        rows.append({"seed": int(seed), "slab_voxels": int(world.meta.get("slab", 0)), "cubes": n,
                     "outside_column_share": round(outside_share / max(n, 1), 3),
                     "geometric_false_outside": false_out, "geometric_false_inside": false_in, **ious})
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, action="append", required=True, help="a building seed (repeat)")
    p.add_argument("--poses", type=int, default=220, help="poses of each building's tour driven (default 220)")
    p.add_argument("--every", type=int, default=4, help="a cube every N poses (default 4)")
    p.add_argument("--sensor-height", type=float, default=1.0, help="LiDAR height above the floor, m (default 1.0)")
    p.add_argument("--json", type=Path, default=None, help="write the rows and the machine here")


def run(args: argparse.Namespace) -> int:
    from occdiff.shared.errors import DataError
    from occdiff.shared.machine import describe_machine

    if args.poses < 1 or args.every < 1:
        raise DataError("--poses and --every must be at least 1", field="poses")
    if not 0.0 < args.sensor_height < 2.3:
        raise DataError(f"--sensor-height must be in (0, 2.3) m, got {args.sensor_height}", field="sensor_height")
    t0 = time.perf_counter()
    rows = slab_rows(args.seed, poses=args.poses, every=args.every, sensor_height=args.sensor_height)
    for r in rows:
        print(f"seed {r['seed']} slab {r['slab_voxels']} ({r['cubes']} RC cubes): "
              f"all voxels sensor-only {r['sensor_only_all_voxels']:.3f} geometric {r['geometric_all_voxels']:.3f} | "
              f"known truth sensor-only {r['sensor_only_known']:.3f} geometric {r['geometric_known']:.3f} | "
              f"geometric's false voxels outside the building {r['geometric_false_outside']:,} of "
              f"{r['geometric_false_outside'] + r['geometric_false_inside']:,}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows, "poses": args.poses, "every": args.every,
                                         "sensor_height_m": args.sensor_height, "seconds": round(time.perf_counter() - t0, 1),
                                         "machine": describe_machine()}, indent=1) + "\n")
    return 0
