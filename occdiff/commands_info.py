"""``occdiff info``: version, installed extras and the default cube geometry."""

from __future__ import annotations

import argparse
import importlib.util
import json

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")


def run(args: argparse.Namespace) -> int:
    from occdiff import __version__
    from occdiff.shared.cube import DEFAULT_GEOMETRY

    extras = {name: importlib.util.find_spec(mod) is not None
              for name, mod in (("server", "torch"), ("client", "httpx"), ("zenoh", "zenoh"), ("maps", "pyoctomap"),
                                ("view", "rerun"))}
    info = {"version": __version__, "extras": extras, "default_geometry": DEFAULT_GEOMETRY.to_dict()}
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"occdiff {__version__}")
        for k, v in extras.items():
            print(f"  {k:8s} {'installed' if v else 'missing'}")
        g = DEFAULT_GEOMETRY
        print(f"  cube     {g.shape} [z, x, y] at {g.voxel_size} m, {g.z_below} m below / {g.z_above:.1f} m above centre")
    return 0
