"""``occdiff bench TARGET``: benchmarks that write JSON to ``bench/results/``.

Each target is a module of :mod:`occdiff.bench` exposing ``add_arguments(parser)`` and ``run(args) -> int``
that imports heavy things only inside ``run``; the target's name is the module's with ``-`` for ``_``, and
``python -m occdiff.bench.NAME`` runs the same module through :func:`occdiff.bench.module_main`. Add a
target to :data:`TARGETS`.
"""

from __future__ import annotations

import argparse
import importlib

__all__ = ["TARGETS", "add_arguments", "run"]

# target -> (module, one-line help)
TARGETS: dict[str, tuple[str, str]] = {
    "engine": ("occdiff.bench.engine",
               "diffusion engine: per-step latency, per-sample throughput and GFLOP/s by batch size"),
    "map": ("occdiff.bench.map",
            "robot map vs OctoMap: scan insertion, cube cut, merge, frontier selection, client import time"),
    "transport": ("occdiff.bench.transport",
                  "HTTP and Zenoh against the engine alone: per-request overhead, throughput, overload"),
    "zenoh-rpc": ("occdiff.bench.zenoh_rpc",
                  "Zenoh pub/sub against queryables (session.get) on loopback: round trip and bursts"),
    "protocol": ("occdiff.bench.protocol",
                 "the msgspec codec against the codec it replaced, on the golden messages"),
    "security": ("occdiff.bench.security",
                 "loadtest throughput through an authenticated Zenoh fleet against an open one"),
    "precision": ("occdiff.bench.precision",
                  "a model's held-out predictions in float32 and in bfloat16 on this CPU"),
    "sim": ("occdiff.bench.sim",
            "simulator: a LiDAR scan with numba against pure Python, world, trajectory, cubes"),
    "explore": ("occdiff.bench.explore",
                "exploration planner: one planner step per gain variant on a 40 m x 15 m floor"),
    "ros": ("occdiff.bench.ros",
            "occdiff ros under an OS1-64's load: cloud-to-map latency and dropped clouds"),
    "view": ("occdiff.bench.view",
             "what the live view costs the robot loop: env2's tour with and without it"),
    "card-threshold": ("occdiff.bench.card_threshold",
                       "pick a model card's threshold and default steps on the validation split"),
    "card-heldout": ("occdiff.bench.card_heldout",
                     "a model card's held-out metrics: the model and the two baselines on a dataset split"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name, (module, help_text) in TARGETS.items():
        p = sub.add_parser(name, help=help_text.replace("%", "%%"), description=help_text)  # help is %-formatted
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name and not exc.name.startswith("occdiff"):
                p.set_defaults(_bench_missing=module)
                continue
            raise
        mod.add_arguments(p)
        p.set_defaults(_bench_run=mod.run)


def run(args: argparse.Namespace) -> int:
    if getattr(args, "_bench_missing", None):
        print(f"occdiff bench {args.target}: needs an extra that is not installed (try: pip install 'occdiff[all]')")
        return 2
    return int(args._bench_run(args) or 0)
