"""``occdiff explore``: one exploration run in a simulated building; writes the run's JSON and a top-down
picture of its trajectory into ``--out``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from occdiff.client.explore import GAIN_VARIANTS
    from occdiff.eval.explore.serving import SERVER_HELP, add_run_arguments

    parser.add_argument("--world", default="env2", help="env1, env2 or an int seed of a procedural building")
    parser.add_argument("--variant", choices=GAIN_VARIANTS, default=None,
                        help="gain variant (default: sensor with --server none, information otherwise)")
    parser.add_argument("--server", default="none", help=f"predictor: {SERVER_HELP} (default none)")
    add_run_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("explore-run"), help="output folder")
    parser.add_argument("--no-pictures", action="store_true", help="skip the PNG")


def run(args: argparse.Namespace) -> int:
    from occdiff.eval.explore.report import _plot_trajectories
    from occdiff.eval.explore.runs import config_from_args, run_one, settings_from_args
    from occdiff.eval.explore.serving import predictor
    from occdiff.eval.explore.world import explore_world
    from occdiff.shared.errors import ConfigError

    variant = args.variant or ("sensor" if args.server == "none" else "information")
    if variant != "sensor" and args.server == "none":
        raise ConfigError(f"variant {variant!r} needs predictions: give --server", field="server")
    ew = explore_world(args.world, columns=args.columns, seed=args.seed)
    cfg = config_from_args(args, variant)
    settings = settings_from_args(args)
    with predictor(args.server if variant != "sensor" else "none", model=args.model, threads=args.threads) as (client, desc):
        res, _ = run_one(ew, cfg, settings, client)
    res["server"] = desc
    args.out.mkdir(parents=True, exist_ok=True)
    name = f"{ew.world.name}-{variant}"
    (args.out / f"{name}.json").write_text(json.dumps(res))
    if not args.no_pictures:
        _plot_trajectories(args.world, [res], args.out / f"{name}.png")
    p = {k: "-" if v is None else f"{v:.1f}" for k, v in res["path_to"].items()}
    print(f"occdiff explore {ew.world.name} {variant}: {res['stop_reason']} after {res['path_m']:.1f} m, coverage "
          f"{res['coverage_final']:.3f}; path to 50 / 80 / 90 %: {p['50']} / {p['80']} / {p['90']} m; collisions "
          f"{res['collisions']}, dead-end entries {res['dead_end_entries']}, replans {res['replans']}, prediction "
          f"requests {res['prediction_requests']}; planner step median {res['plan_ms']['median']:.0f} ms; "
          f"written to {args.out}/{name}.json", flush=True)
    return 0
