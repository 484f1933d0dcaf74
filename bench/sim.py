"""Simulator benchmark: one OS1-64-like scan (64 x 1024 rays, 7 m) with the numba traversal, against a
pure-Python Amanatides-Woo traversal of the same rays (timed on a subsample and scaled), plus the other
steps a dataset world costs: building a world, a trajectory, inserting a scan into the observer, cutting
cubes. Medians over ``--repeats`` rounds, in one run on this machine.

    python -m occdiff.bench.sim --json bench/results/sim-cpu.json
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.bench import module_main, write_json
from occdiff.shared.machine import describe_machine


def python_traversal(world: Any, origin: np.ndarray, dirs: np.ndarray, max_range: float) -> list[float]:
    """Plain-Python exact traversal (one ``world.occupied`` lookup per voxel, no numba): the baseline."""
    vs = world.voxel_size
    out = []
    for d in dirs:
        p = origin / vs
        v = [math.floor(c) for c in p]
        step = [1 if c > 0 else -1 if c < 0 else 0 for c in d]
        tmax = [((v[a] + (step[a] > 0)) - p[a]) / d[a] if d[a] else math.inf for a in range(3)]
        tdel = [abs(1.0 / d[a]) if d[a] else math.inf for a in range(3)]
        t, hit = 0.0, math.inf
        while t * vs <= max_range:
            if world.occupied(np.array(v))[()]:
                hit = t * vs
                break
            a = int(np.argmin(tmax))
            t = tmax[a]
            tmax[a] += tdel[a]
            v[a] += step[a]
        out.append(hit)
    return out


def timed(fn: Any, repeats: int) -> tuple[float, Any]:
    ts, res = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        res = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), res


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--python-rays", type=int, default=300, help="rays timed with the pure-Python baseline")
    parser.add_argument("--json", type=Path, default=None)


def run(args: argparse.Namespace) -> int:
    from occdiff.shared.cube import DEFAULT_GEOMETRY
    from occdiff.sim.buildings import make_world
    from occdiff.sim.lidar import Lidar
    from occdiff.sim.observe import Observer
    from occdiff.sim.raycast import cast
    from occdiff.sim.trajectory import trajectory

    t_world, world = timed(lambda: make_world(3), args.repeats)
    t_traj, poses = timed(lambda: trajectory(world), args.repeats)
    lidar = Lidar(range_noise=0.02, seed=0)
    lidar.cast(world, poses[0])  # compile / load the numba cache
    picks = poses[np.linspace(5, len(poses) - 1, args.repeats).astype(int)]
    scan_ts, cast_ts, integ_ts, cube_ts = [], [], [], []
    obs = Observer(world)
    for p in picks:
        origin = p[:3] + np.array([0, 0, lidar.mount_height])
        d = lidar.directions(float(p[3]))
        t = time.perf_counter()
        cast(world, origin, d, lidar.max_range)
        cast_ts.append(time.perf_counter() - t)
        t = time.perf_counter()
        s = lidar.cast(world, p)
        scan_ts.append(time.perf_counter() - t)
        t = time.perf_counter()
        obs.integrate(s.endpoints, s.origin, hit=s.hit)
        integ_ts.append(time.perf_counter() - t)
        o = DEFAULT_GEOMETRY.origin_for_center(s.origin)
        t = time.perf_counter()
        world.cube(o)
        obs.cube(o)
        cube_ts.append(time.perf_counter() - t)
    # the pure-Python baseline on a subsample of one scan's rays, checked against numba on the same rays
    p = picks[len(picks) // 2]
    origin = p[:3] + np.array([0, 0, lidar.mount_height])
    d = lidar.directions(float(p[3]))
    sub = d[np.random.default_rng(0).choice(len(d), args.python_rays, replace=False)]
    t = time.perf_counter()
    ref = python_traversal(world, origin, sub, lidar.max_range)
    t_py = (time.perf_counter() - t) * len(d) / len(sub)
    got = cast(world, origin, sub, lidar.max_range)[:, 0]
    agree = float(np.mean(np.isclose(np.asarray(ref), got, atol=1e-9) | (np.isinf(ref) & np.isinf(got))))
    res = {
        "machine": describe_machine(("numba",)),
        "world": {"name": world.name, "bounds": world.bounds, "occupied_voxels": world.n_occupied,
                  "store_bytes": world.nbytes, "build_s_median": t_world},
        "trajectory": {"poses": len(poses), "s_median": t_traj},
        "scan_rays": lidar.n_rays,
        "numba_traversal_ms_median": statistics.median(cast_ts) * 1e3,
        "lidar_scan_ms_median": statistics.median(scan_ts) * 1e3,
        "python_traversal_ms_per_scan_extrapolated": t_py * 1e3,
        "speedup_numba_vs_python": t_py / statistics.median(cast_ts),
        "python_vs_numba_agreement": agree,
        "observer_integrate_ms_median": statistics.median(integ_ts) * 1e3,
        "cut_truth_and_observed_cube_ms_median": statistics.median(cube_ts) * 1e3,
        "repeats": args.repeats,
    }
    print(json.dumps(res, indent=1))
    if args.json:
        write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__.split("\n\n")[0]))
