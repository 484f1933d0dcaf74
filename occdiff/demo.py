"""``occdiff demo``: the whole system on one machine in a few minutes.

1. Starts a prediction server in this process with the shipped ``cpu`` model
   (``models/occdiff-cpu``): the real engine, batcher, HTTP app on uvicorn and a Zenoh router-mode
   session, both on loopback at free ports.
2. Connects a robot client to it (Zenoh first, HTTP as the fallback).
3. Drives the simulated robot through ``env2`` (a square of four hallways) with the simulated
   OS1-64, mapping every scan and asking for robot-centric and frontier-centric predictions,
   merged with PMM (and, side by side, OSMM into a second map fed the same scans and predictions).
4. Writes the report folder (default ``demo-report/``): Fig.-1-like pictures, metrics JSON,
   timings, a README.md summary.

The prediction load is sized for a 2-core CPU (see :data:`FULL` / :data:`QUICK`; run times:
``bench/results/runtimes.md``).

This module lives in the top-level ``occdiff`` package because it is the one place that imports
both halves (the client never imports the server).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from occdiff.client.view import add_view_argument

__all__ = ["FULL", "QUICK", "DemoPlan", "add_arguments", "run"]


@dataclass(frozen=True)
class DemoPlan:
    """How much the demo does (the knobs that decide its run time on a CPU).

    Attributes:
        max_poses: poses of the tour driven (None: all of it; env2's tour is ~280 poses 0.5 m apart).
        columns: LiDAR columns per revolution (64 beams each).
        predict_every: poses between prediction rounds.
        rc_samples, fc_samples: samples per robot-centric / frontier-centric cube.
        n_frontiers: frontier-centric cubes per round at most (the paper's n_max).
        steps: diffusion steps per sample; None = the model card's default steps and sampler (the
            settings its card was tuned with); a number = that many DDIM steps.
        metrics_every: poses between evaluations against ground truth.
        snapshots: Fig.-1-like snapshots taken during the run.
        deadline_s: request budget, seconds.
        drain_s: seconds to wait at the end for predictions in flight.
        pace_s: least seconds per pose (the robot's speed: 0.5 m per pose / pace_s).
    """

    max_poses: int | None
    columns: int
    predict_every: int
    rc_samples: int
    fc_samples: int
    n_frontiers: int
    steps: int | None
    metrics_every: int
    snapshots: int
    deadline_s: float
    drain_s: float
    pace_s: float | None


# One round = 1 RC cube + up to 2 FC cubes, 5 samples each (the quick plan: 3), 15 samples. Odd counts: with
# PMM's symmetric +/- votes an even split sums to log-odds 0, which OctoMap's ">= threshold" rule calls occupied.
# The default model's samples differ, and its vote gains from the fourth and fifth (its card). The robot drives
# 0.5 m per 0.3 s and a new round goes out as soon as the last one is merged, so rounds pace themselves to the
# server (times on a 2-core CPU: bench/results/runtimes.md). By default the card's own steps and sampler are used
# (the default model: 2 DDPM steps).
FULL = DemoPlan(max_poses=None, columns=1024, predict_every=4, rc_samples=5, fc_samples=5, n_frontiers=2, steps=None,
                metrics_every=15, snapshots=4, deadline_s=40.0, drain_s=20.0, pace_s=0.3)
QUICK = DemoPlan(max_poses=24, columns=512, predict_every=4, rc_samples=3, fc_samples=3, n_frontiers=1, steps=None,
                 metrics_every=6, snapshots=2, deadline_s=20.0, drain_s=20.0, pace_s=0.3)

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("demo-report"), help="report folder (default demo-report/)")
    parser.add_argument("--model", type=Path, default=None, help="model dir (default: the shipped models/occdiff-cpu)")
    parser.add_argument("--world", default="env2", help="env1, env2 or an int seed of a procedural building")
    parser.add_argument("--quick", action="store_true",
                        help=f"a short run ({QUICK.max_poses} poses): for tests and a first look")
    parser.add_argument("--max-poses", type=int, default=None, help="drive at most this many poses")
    parser.add_argument("--steps", type=int, default=None, help="diffusion steps per sample (default: the model card's steps and sampler)")
    parser.add_argument("--merge", choices=("pmm", "osmm", "both"), default="both",
                        help="merge method(s); both: PMM is the primary map, OSMM beside it (default)")
    parser.add_argument("--threads", type=int, default=1, help="server CPU threads (default 1: the robot needs one)")
    parser.add_argument("--no-pictures", action="store_true", help="skip the PNG pictures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_view_argument(parser)


def _plan(args: argparse.Namespace) -> DemoPlan:
    plan = QUICK if args.quick else FULL
    if args.max_poses is not None:
        plan = dataclasses.replace(plan, max_poses=args.max_poses)
    if args.steps is not None:
        plan = dataclasses.replace(plan, steps=args.steps)
    return plan


def run(args: argparse.Namespace) -> int:
    from occdiff.client.frontiers import FrontierConfig
    from occdiff.client.report import write_report
    from occdiff.client.robot import RobotConfig, RobotLoop
    from occdiff.client.scans import LidarSettings
    from occdiff.client.transports import ClientConfig, PredictionClient
    from occdiff.client.view import open_view
    from occdiff.model.unet import default_model_dir
    from occdiff.shared.errors import ConfigError
    from occdiff.sim.buildings import make_world
    from occdiff.testing import InProcessServer

    t_start = time.monotonic()
    plan = _plan(args)
    if args.max_poses is not None and args.max_poses < 1:
        raise ConfigError(f"--max-poses must be >= 1, got {args.max_poses}", field="max_poses")
    if args.threads is not None and args.threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {args.threads}", field="threads")
    model_dir = args.model if args.model is not None else default_model_dir()
    view = open_view(args.view, command="occdiff demo", linger=True)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # never reach for a model hub
    # the engine thread holds the CPU: switch often so the front-ends and the robot loop still get the GIL
    sys.setswitchinterval(0.0005)
    merge = ("pmm", "osmm") if args.merge == "both" else (args.merge,)
    print(f"occdiff demo: loading the model from {model_dir} and starting the server ...", flush=True)
    world = make_world(args.world)
    server = InProcessServer(model_dir, threads=args.threads, max_batch_samples=12)
    card = server.engine.card
    if plan.steps is None:
        sampler, steps = None, card.default_steps  # None: the server's default sampler
    else:
        sampler = "ddim" if "ddim" in card.samplers else None
        steps = min(plan.steps, card.max_steps)
    cfg = RobotConfig(merge=merge, predict_every=plan.predict_every, rc_samples=plan.rc_samples,
                      fc_samples=plan.fc_samples, frontier=FrontierConfig(n_max=plan.n_frontiers), steps=steps,
                      sampler=sampler, deadline_s=plan.deadline_s, metrics_every=plan.metrics_every,
                      drain_s=plan.drain_s, snapshots=plan.snapshots, region_geometry=card.cube_geometry,
                      lidar=LidarSettings(columns=plan.columns), max_poses=plan.max_poses, pace_s=plan.pace_s)
    with view, server:
        t_ready = time.monotonic() - t_start
        print(f"occdiff demo: server ready in {t_ready:.1f} s (HTTP {server.http_url}, Zenoh {server.zenoh_endpoint},"
              f" model {card.model_id}); driving {world.name}", flush=True)
        ccfg = ClientConfig(robot_id="demo-robot", zenoh=(server.zenoh_endpoint,), http=(server.http_url,),
                            deadline_s=plan.deadline_s)
        with PredictionClient(ccfg) as client, RobotLoop(world, client, cfg) as loop:
            view.attach(loop)
            t_loop = time.monotonic()
            loop.run(progress=not args.no_progress, description=f"demo {world.name}")
            loop_s = time.monotonic() - t_loop
            stats = dict(client.stats)
    notes = [f"server: in-process, HTTP {server.http_url} + Zenoh router {server.zenoh_endpoint}, model "
             f"`{card.model_id}` ({card.preset}, {card.model_type}, {card.prediction_type}), CPU, "
             f"{args.threads} thread(s); ready after {t_ready:.1f} s",
             f"plan: {'quick' if args.quick else 'full'}: poses {plan.max_poses or 'whole tour'}, LiDAR 64 x "
             f"{plan.columns}, a round every {plan.predict_every} poses = 1 RC cube x {plan.rc_samples} samples + "
             f"up to {plan.n_frontiers} FC cubes x {plan.fc_samples} samples, {steps} {sampler or 'default'} steps"
             + (f", at most one pose every {plan.pace_s} s" if plan.pace_s else ""),
             f"robot loop: {loop_s:.1f} s; client transport counters: {stats}", view.describe()]
    files = write_report(loop, args.out, title=f"occdiff demo: {world.name}", notes=notes,
                         pictures=not args.no_pictures, wall_s=time.monotonic() - t_start)
    print(f"occdiff demo: report in {args.out}/ ({', '.join(p.name for p in files.values())}); "
          f"total {time.monotonic() - t_start:.1f} s", flush=True)
    view.linger()
    return 0

