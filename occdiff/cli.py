"""The ``occdiff`` command line: one entry point, one subcommand per job.

Each subcommand lives in the package that owns it, in a module that exposes
``add_arguments(parser)`` and ``run(args) -> int``. Those modules import only light things at
module level (argparse, typing); heavy imports (torch, zenoh, fastapi) happen inside ``run`` so that
``occdiff --help`` stays fast and works with only the base install.

Errors from the project's tree are printed as one readable line and exit with status 2; anything
else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from types import ModuleType

from occdiff import __version__
from occdiff.shared.errors import OccdiffError

__all__ = ["COMMANDS", "build_parser", "main", "run_guarded"]

# name -> (module, one-line help). Packages add their subcommands here.
COMMANDS: dict[str, tuple[str, str]] = {
    "info": ("occdiff.commands_info", "show version, installed extras and the default cube geometry"),
    "data": ("occdiff.sim.data_cli", "generate and inspect simulated training/evaluation datasets"),
    "router": ("occdiff.commands_router", "run a standalone Zenoh router for servers and robots"),
    "security": ("occdiff.commands_security", "make a fleet's Zenoh credentials and access control (security init)"),
    "train": ("occdiff.train.trainer", "train the occupancy diffusion U-Net on a dataset of cubes"),
    "serve": ("occdiff.server.serve", "run the prediction server (HTTP and Zenoh, batched diffusion)"),
    "loadtest": ("occdiff.client.loadtest", "drive a prediction server with simulated robots and report latency"),
    "robot": ("occdiff.client.robot_cli", "run the online robot loop (simulated world or recording) against a server"),
    "ros": ("occdiff.client.ros2.cli", "run the robot loop on a live ROS 2 robot over rmw_zenoh (no ROS install needed)"),
    "explore": ("occdiff.eval.explore.command",
                "explore a simulated building (GBPlanner-style goals, optional prediction-aware gain); writes JSON + PNG"),
    "demo": ("occdiff.demo", "start a server in-process and drive a simulated robot through env2; writes a report"),
    "eval": ("occdiff.eval.cli", "evaluation: held-out metrics, baseline tuning, the paper's experiments"),
    "bench": ("occdiff.commands_bench", "benchmarks writing JSON to bench/results/ (occdiff bench --help lists them)"),
}


# commands that open Zenoh sessions (the ROS 2 node, the clients of a prediction server, an in-process
# server's): Zenoh's own log (a refused certificate or password, an unreachable router) is printed at
# warning level (Zenoh writes it to stdout); RUST_LOG overrides the level
_ZENOH_COMMANDS = frozenset({"router", "serve", "robot", "loadtest", "ros", "explore", "demo"})


def _zenoh_log() -> None:
    try:
        import zenoh
    except ImportError:
        return
    zenoh.init_log_from_env_or("warn")


def _load(module: str) -> ModuleType | None:
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        # an extra that is not installed (e.g. torch for `serve` on a robot): say so instead of crashing
        if exc.name and not exc.name.startswith("occdiff"):
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="occdiff",
        description="Diffusion-based 3D occupancy prediction: a batched prediction server and a robot-side map client.",
    )
    parser.add_argument("--version", action="version", version=f"occdiff {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        mod = _load(module)
        p = sub.add_parser(name, help=help_text.replace("%", "%%"), description=help_text)  # help is %-formatted
        if mod is None:
            p.set_defaults(_missing=module)
            continue
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if getattr(args, "_missing", None):
        print(f"occdiff {args.command}: this command needs an extra that is not installed "
              f"(try: pip install 'occdiff[all]')", file=sys.stderr)
        return 2
    if args.command in _ZENOH_COMMANDS:
        _zenoh_log()
    return run_guarded(f"occdiff {args.command}", args._run, args)


def run_guarded(prog: str, run: Callable[[argparse.Namespace], int | None], args: argparse.Namespace) -> int:
    """``run(args)`` as a command line runs it: an error of the project's tree is one line on stderr,
    prefixed with ``prog``, and status 2; Ctrl-C is status 130. Also the ``python -m`` entry of a benchmark
    (:func:`occdiff.bench.module_main`)."""
    try:
        return int(run(args) or 0)
    except OccdiffError as exc:
        where = f" (field {exc.field})" if exc.field else ""
        print(f"{prog}: error: {exc.message}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
