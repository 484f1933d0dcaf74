"""``occdiff data``: generate and inspect simulated datasets.

    occdiff data generate --worlds N --out DIR [--seed S --cubes-per-world K --workers W ...]
    occdiff data info DIR
"""

from __future__ import annotations

import argparse
import json

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="data_command", metavar="ACTION")
    g = sub.add_parser("generate", help="simulate runs through procedural buildings and write cube shards")
    g.add_argument("--worlds", type=int, required=True, help="number of procedural buildings (all splits)")
    g.add_argument("--out", required=True, help="dataset directory to create")
    g.add_argument("--seed", type=int, default=0, help="base seed; world w is make_world(seed*1e6 + w)")
    g.add_argument("--cubes-per-world", type=int, default=60)
    g.add_argument("--workers", type=int, default=1, help="worker processes (output does not depend on it)")
    g.add_argument("--val-fraction", type=float, default=0.1)
    g.add_argument("--test-fraction", type=float, default=0.1)
    g.add_argument("--max-poses", type=int, default=100, help="poses driven per world (0.5 m apart)")
    g.add_argument("--rc-fraction", type=float, default=0.4)
    g.add_argument("--fc-fraction", type=float, default=0.4)
    g.add_argument("--shard-size", type=int, default=256, help="cubes per shard file")
    g.add_argument("--range-noise", type=float, default=0.02, help="LiDAR range noise std, metres")
    g.add_argument("--yaw-deg", type=_range, default=(0.0, 0.0), metavar="LO[,HI]",
                   help="rotate each building by a yaw drawn from [LO, HI] degrees before scanning (default 0)")
    g.add_argument("--shear-deg", type=_range, default=(0.0, 0.0), metavar="LO[,HI]",
                   help="lean each building's walls along y by a shear drawn from [LO, HI] degrees, so corners meet "
                        "at other angles than 90 (non-Manhattan; |shear| <= 35; default 0)")
    g.add_argument("--sensor-height", type=_range, default=(0.9, 1.1), metavar="LO[,HI]",
                   help="LiDAR height above the floor per world, metres (default 0.9,1.1)")
    g.add_argument("--source-voxel", type=_range, default=(0.1, 0.1), metavar="LO[,HI]",
                   help="resample each building as a map of this resolution would hold it, metres (default 0.1)")
    g.add_argument("--dropout", type=_range, default=(0.0, 0.0), metavar="LO[,HI]",
                   help="fraction of LiDAR rays that return nothing, per world (default 0)")
    g.add_argument("--glass", type=_range, default=(0.0, 0.0), metavar="LO[,HI]",
                   help="share of the walls' 1 m panes, 0.9-2.0 m above the floor, that are windows whose returns "
                        "are lost, per world (default 0)")
    g.add_argument("--pose-noise", type=_range, default=(0.0, 0.0), metavar="LO[,HI]",
                   help="localisation error per scan: std of its shift on each axis, metres, drawn per world from "
                        "[LO, HI] (at most 0.5; default 0)")
    g.add_argument("--angle-noise", type=_range, default=(0.0, 0.0), metavar="LO[,HI]",
                   help="localisation error per scan: std of its heading, degrees (half that on roll and pitch), "
                        "drawn per world from [LO, HI] (at most 10; default 0)")
    g.add_argument("--occupied-only", type=float, default=0.0,
                   help="fraction of cubes whose observation has no free space (default 0)")
    g.add_argument("--cube-anchor-height", type=float, default=None, metavar="M",
                   help="cut every cube as if the sensor stood M metres above the floor (centre at the floor's "
                        "surface plus M), whatever its height (default: around the sensor)")
    g.add_argument("--no-progress", action="store_true")
    i = sub.add_parser("info", help="print a dataset's manifest summary")
    i.add_argument("dir")
    i.add_argument("--json", action="store_true", help="print the whole manifest")


def _range(text: str) -> tuple[float, float]:
    """``"A"`` -> ``(A, A)``, ``"A,B"`` -> ``(A, B)``."""
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or LO,HI, got {text!r}") from None
    if len(vals) not in (1, 2):
        raise argparse.ArgumentTypeError(f"expected a number or LO,HI, got {text!r}")
    return (vals[0], vals[-1])


def run(args: argparse.Namespace) -> int:
    from occdiff.sim import dataset
    from occdiff.sim.shards import read_manifest

    if args.data_command == "generate":
        params = dataset.DatasetParams(cubes_per_world=args.cubes_per_world, rc_fraction=args.rc_fraction,
                                       fc_fraction=args.fc_fraction, max_poses=args.max_poses,
                                       range_noise=args.range_noise, yaw_deg=args.yaw_deg, shear_deg=args.shear_deg,
                                       sensor_height=args.sensor_height, source_voxel=args.source_voxel,
                                       dropout=args.dropout, glass=args.glass, occupied_only=args.occupied_only,
                                       pose_noise=args.pose_noise, angle_noise=args.angle_noise,
                                       cube_anchor_height=args.cube_anchor_height)
        m = dataset.generate(args.out, args.worlds, seed=args.seed, params=params, workers=args.workers,
                             val_fraction=args.val_fraction, test_fraction=args.test_fraction,
                             shard_size=args.shard_size, progress=not args.no_progress)
        _summary(m, args.out)
        return 0
    if args.data_command == "info":
        m = read_manifest(args.dir)
        if args.json:
            print(json.dumps(m, indent=1))
        else:
            _summary(m, args.dir)
        return 0
    print("occdiff data: choose an action: generate, info")
    return 2


def _summary(m: dict, where: str) -> None:  # type: ignore[type-arg]
    print(f"{where}: {m['format']}, generator v{m['generator_version']}, truth v{m.get('truth_version', 1)}, seed {m['seed']}, {m['n_worlds']} worlds")
    for s, d in m["splits"].items():
        unk = ", ".join(f"{k} {v:.2f}" for k, v in d["unknown_fraction_mean"].items() if v is not None)
        print(f"  {s:5s}: {len(d['world_ids'])} worlds, {d['n']} cubes {d['counts']}, unknown fraction {unk}")
    print(f"  took {m['seconds']['total']:.0f} s ({m['seconds']['per_world_median']:.1f} s per world, median)")
