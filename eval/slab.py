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
and inside it, and of the outside ones those in the columns that touch the building (``*_behind_outer_wall``:
an outer wall drawn one voxel too thick). The JSON has one row per building with its slab thickness, and the machine it ran on::

    occdiff eval slab --seed 990000000 --seed 990000001 --json reports/floor-slab.json

With ``--model DIR`` the model's ``--samples`` samples (its card's steps, DDPM) merged as PMM merges them
(:func:`occdiff.eval.robustness.pmm_vote`) are scored beside them (``model_*``), with their false voxels split
the same way; and every method is also scored on the known truth inside the building only (``*_inside``:
the columns with a floor voxel), which says how much of a deficit against sensor-only lies beyond the outer
walls, where a procedural building has nothing and no sensor inside can tell where it ends.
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
              columns: int = 1024, engine: Any = None, samples: int = 5) -> list[dict[str, Any]]:
    """One row per building seed: its slab, cubes, and BL / GEO (and with ``engine``, an
    :class:`~occdiff.server.engine.Engine`, the model's PMM of ``samples`` samples) IoU under both scorings
    and inside the building."""
    from scipy import ndimage

    from occdiff.eval.baselines import geometric_completion, sensor_only
    from occdiff.eval.robustness import pmm_vote, predict_cubes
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
        methods = ("sensor_only", "geometric") + (("model",) if engine is not None else ())
        counts = {f"{m}_{s}": Counter() for m in methods for s in ("all_voxels", "known", "inside")}
        false_split = {m: [0, 0, 0] for m in methods[1:]}  # outside, inside, outside next to the building
        n, outside_share = 0, 0.0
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
            # outside columns that touch the building (8-neighbours): the voxel right behind an outer wall
            behind = outside & ndimage.binary_dilation(~outside[0], structure=np.ones((3, 3), dtype=bool))[None]
            preds = {"sensor_only": sensor_only(observed), "geometric": geometric_completion(observed)}
            if engine is not None:
                (_, masks, _), = predict_cubes(engine, observed[None], samples=samples, steps=engine.default_steps,
                                               sampler="ddpm", seed=int(seed) + i)
                preds["model"] = pmm_vote(observed, masks)
            known = truth != UNKNOWN
            inside = known & ~np.broadcast_to(outside, truth.shape)
            for m, pred in preds.items():
                counts[f"{m}_all_voxels"].update(occupancy_counts(pred, true_occ))
                counts[f"{m}_known"].update(occupancy_counts(pred, truth == OCCUPIED, region=known))
                counts[f"{m}_inside"].update(occupancy_counts(pred, truth == OCCUPIED, region=inside))
                if m in false_split:
                    false = pred & (truth == FREE)
                    false_split[m][0] += int(np.count_nonzero(false & outside))
                    false_split[m][1] += int(np.count_nonzero(false & ~outside))
                    false_split[m][2] += int(np.count_nonzero(false & behind))
        ious = {k: round(counts_to_metrics(c["tp"], c["fp"], c["fn"])["iou"], 4) for k, c in counts.items()}
        split = {f"{m}_false_{where}": v[j] for m, v in false_split.items()
                 for j, where in enumerate(("outside", "inside", "behind_outer_wall"))}
        rows.append({"seed": int(seed), "slab_voxels": int(world.meta.get("slab", 0)), "cubes": n,
                     "outside_column_share": round(outside_share / max(n, 1), 3), **split, **ious})
    return rows


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, action="append", required=True, help="a building seed (repeat)")
    p.add_argument("--poses", type=int, default=220, help="poses of each building's tour driven (default 220)")
    p.add_argument("--every", type=int, default=4, help="a cube every N poses (default 4)")
    p.add_argument("--sensor-height", type=float, default=1.0, help="LiDAR height above the floor, m (default 1.0)")
    p.add_argument("--model", type=Path, default=None, metavar="DIR",
                   help="also score this model's samples merged by PMM (its card's steps)")
    p.add_argument("--samples", type=int, default=5, help="samples per cube with --model (default 5)")
    p.add_argument("--threads", type=int, default=None, help="torch threads with --model")
    p.add_argument("--json", type=Path, default=None, help="write the rows and the machine here")


def run(args: argparse.Namespace) -> int:
    from occdiff.shared.errors import DataError
    from occdiff.shared.machine import describe_machine

    if args.poses < 1 or args.every < 1:
        raise DataError("--poses and --every must be at least 1", field="poses")
    if not 0.0 < args.sensor_height < 2.3:
        raise DataError(f"--sensor-height must be in (0, 2.3) m, got {args.sensor_height}", field="sensor_height")
    if args.samples < 1:
        raise DataError(f"--samples must be at least 1, got {args.samples}", field="samples")
    t0 = time.perf_counter()
    engine = None
    if args.model is not None:
        from occdiff.server.engine import Engine

        engine = Engine.from_dir(args.model, device="cpu", threads=args.threads, max_batch_samples=20)
    rows = slab_rows(args.seed, poses=args.poses, every=args.every, sensor_height=args.sensor_height,
                     engine=engine, samples=args.samples)
    for r in rows:
        print(f"seed {r['seed']} slab {r['slab_voxels']} ({r['cubes']} RC cubes): "
              f"all voxels sensor-only {r['sensor_only_all_voxels']:.3f} geometric {r['geometric_all_voxels']:.3f} | "
              f"known truth sensor-only {r['sensor_only_known']:.3f} geometric {r['geometric_known']:.3f} | "
              f"geometric's false voxels outside the building {r['geometric_false_outside']:,} of "
              f"{r['geometric_false_outside'] + r['geometric_false_inside']:,}"
              + (f" | model known {r['model_known']:.3f}, inside the building: sensor-only "
                 f"{r['sensor_only_inside']:.3f} geometric {r['geometric_inside']:.3f} model {r['model_inside']:.3f}; "
                 f"model's false voxels outside {r['model_false_outside']:,} of "
                 f"{r['model_false_outside'] + r['model_false_inside']:,}, "
                 f"{r['model_false_behind_outer_wall']:,} of them right behind an outer wall" if engine is not None else ""))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc: dict[str, Any] = {"rows": rows, "poses": args.poses, "every": args.every,
                               "sensor_height_m": args.sensor_height, "seconds": round(time.perf_counter() - t0, 1),
                               "machine": describe_machine()}
        if engine is not None:
            doc.update(model=str(args.model), model_id=engine.model_id, samples=args.samples,
                       steps=engine.default_steps, sampler="ddpm")
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
    return 0
