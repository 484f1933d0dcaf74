"""``occdiff eval TARGET ...``: the evaluation commands, one target per experiment.

:data:`TARGETS` is the dispatch table: target name -> (module, one-line help). A target module
exposes ``add_arguments(parser)`` and ``run(args) -> int``, like a top-level subcommand, and keeps
heavy imports (torch, matplotlib) inside ``run``. Add a target by adding a line here.
"""

from __future__ import annotations

import argparse
import importlib

__all__ = ["TARGETS", "add_arguments", "run"]

TARGETS: dict[str, tuple[str, str]] = {
    "heldout": ("occdiff.eval.heldout",
                "held-out metrics (IoU, precision, recall, F1, Chamfer, kernel distance) of the baselines "
                "and optionally a model, per cube kind"),
    "tune-geo": ("occdiff.eval.tune", "tune the geometric-completion baseline on a validation split"),
    "paper": ("occdiff.eval.paper.command", "the paper's experiments (Table I, Table II, Fig. 6, Fig. 7) as a report"),
    "robustness": ("occdiff.eval.robustness",
                   "IoU, sample diversity and calibration of models on held-out variant datasets (rotated, "
                   "other sensor heights, occupied-only, coarser maps), side by side"),
    "calibrate": ("occdiff.eval.calibrate",
                  "fit a model's calibration maps (probability cube, sample frequency) on held-out cubes and "
                  "store them on its card"),
    "threshold": ("occdiff.eval.threshold",
                  "choose a model card's threshold for K samples merged by PMM on validation cubes and store it "
                  "on its card"),
    "slab": ("occdiff.eval.slab",
             "sensor-only and geometric IoU of held-out buildings scored with and without the voxel under the "
             "floor's surface, which no sensor sees"),
    "explore": ("occdiff.eval.explore.compare",
                "prediction-aware exploration against the sensor-only planner on the same worlds and budgets: "
                "coverage curves, path to 50 / 80 / 90 % coverage, trajectories, a report"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="eval_target", metavar="TARGET", required=True)
    for name, (module, help_text) in TARGETS.items():
        mod = importlib.import_module(module)
        p = sub.add_parser(name, help=help_text.replace("%", "%%"), description=help_text)  # help is %-formatted
        mod.add_arguments(p)
        p.set_defaults(_eval_run=mod.run)


def run(args: argparse.Namespace) -> int:
    return int(args._eval_run(args) or 0)
