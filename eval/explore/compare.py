"""``occdiff eval explore``: prediction-aware exploration against the sensor-only planner, side by side on
the same worlds, seeds and budgets; writes ``runs/*.json``, ``results.json``, PNGs and ``README.md`` into
``--out`` (default ``reports/explore/``).

Each (world, variant) run is written as soon as it ends and is not run again while its file is there
(``--fresh`` runs everything again), so an interrupted comparison goes on where it stopped; the report
is made from whatever runs are there (``--report-only``: no new runs).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "parse_seeds", "run", "run_comparison"]

DEFAULT_WORLDS = "heldout8,env1,env2"
DEFAULT_VARIANTS = "sensor,blocked,expected,information"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from occdiff.eval.explore.serving import SERVER_HELP, add_run_arguments

    parser.add_argument("--out", type=Path, default=Path("reports/explore"), help="report folder")
    parser.add_argument("--worlds", default=DEFAULT_WORLDS,
                        help=f"comma-separated: env1, env2, procedural seeds, heldoutN (the held-out buildings), valN (validation "
                             f"buildings, to choose settings on) (default {DEFAULT_WORLDS})")
    parser.add_argument("--variants", default=DEFAULT_VARIANTS,
                        help=f"gain variants (default {DEFAULT_VARIANTS}); sensor runs without predictions")
    parser.add_argument("--server", default="inprocess", help=f"predictor of the prediction-aware variants: {SERVER_HELP}")
    add_run_arguments(parser)
    parser.add_argument("--seeds", default=None, metavar="LIST",
                        help="comma-separated run seeds, each world run once per seed (default: --seed); a "
                             "building's saving is the mean over its seeds")
    parser.add_argument("--fresh", action="store_true", help="run every (world, variant) again")
    parser.add_argument("--report-only", action="store_true", help="write the report from the runs there")


def run_comparison(args: argparse.Namespace, *, progress: bool = True) -> dict[str, Any]:
    from occdiff.eval.explore.report import case_name
    from occdiff.eval.explore.runs import config_from_args, run_one, settings_from_args
    from occdiff.eval.explore.serving import predictor
    from occdiff.eval.explore.world import explore_world, world_names
    from occdiff.shared.errors import ConfigError

    worlds = world_names(args.worlds)
    seeds = parse_seeds(args.seeds, args.seed)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    out: Path = args.out
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    settings = settings_from_args(args)
    configs = {(v, sd): config_from_args(args, v, seed=sd)  # bad settings fail here, before any run
               for v in variants for sd in seeds}
    todo = [(w, sd, v) for w in worlds for sd in seeds for v in variants
            if args.fresh or not (runs_dir / f"{case_name(w, sd)}-{v}.json").is_file()]
    need_server = any(v != "sensor" for _, _, v in todo) and not args.report_only
    if need_server and args.server == "none":
        raise ConfigError("prediction-aware variants need a server: give --server or --variants sensor",
                          field="server")
    t0 = time.monotonic()
    server_desc: dict[str, Any] = {"server": "none"}
    if todo and not args.report_only:
        with predictor(args.server if need_server else "none", model=args.model, threads=args.threads) as (client, desc):
            server_desc = desc
            for w, sd, v in todo:
                ew = explore_world(w, columns=args.columns, seed=sd)
                res, _ = run_one(ew, configs[(v, sd)], settings, client if v != "sensor" else None)
                res["server"] = desc if v != "sensor" else {"server": "none"}
                (runs_dir / f"{case_name(w, sd)}-{v}.json").write_text(json.dumps(res))
                if progress:
                    p80 = res["path_to"]["80"]
                    print(f"explore {case_name(w, sd)} {v}: {res['stop_reason']}, {res['path_m']:.1f} m, coverage "
                          f"{res['coverage_final']:.3f}, 80 % at {'-' if p80 is None else f'{p80:.1f}'} m, collisions "
                          f"{res['collisions']}, {res['wall_s']:.0f} s", flush=True)
    from occdiff.eval.explore.report import write_report

    command = "occdiff " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
    keep = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
            if not k.startswith("_") and isinstance(v, str | int | float | bool | Path | None)}
    keep["samples"] = settings.rc_samples  # resolved (None on the command line: the robot's default)
    return write_report(out, worlds, variants, settings=keep, server=server_desc, command=command,
                        wall_s=time.monotonic() - t0, seeds=seeds)


def parse_seeds(spec: str | None, default: int) -> tuple[int, ...]:
    """``"0,1,2"`` as distinct ints in order (None: just ``default``)."""
    from occdiff.shared.errors import ConfigError

    if spec is None:
        return (int(default),)
    parts = [p.strip() for p in spec.split(",") if p.strip()]
    try:
        seeds = tuple(int(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--seeds must be comma-separated integers, got {spec!r}", field="seeds") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError(f"--seeds needs distinct non-negative integers, got {spec!r}", field="seeds")
    return seeds


def run(args: argparse.Namespace) -> int:
    run_comparison(args)
    return 0
