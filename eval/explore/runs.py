"""One exploration run in simulation, scored against the truth: coverage as the robot drives, collisions,
turnarounds (dead-end entries), replans, prediction requests, planner time."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from occdiff.client.explore import ExploreConfig, Explorer
from occdiff.client.robot import PmmProbability, RobotConfig
from occdiff.eval.explore.world import ExploreWorld

__all__ = ["COVERAGE_LEVELS", "RunSettings", "config_from_args", "dead_end_entries", "path_to", "run_one",
           "settings_from_args"]

COVERAGE_LEVELS = (0.5, 0.8, 0.9)
TURNAROUND_DEG = 135.0  # a heading change this sharp between two moves: the robot turned back


@dataclass(frozen=True)
class RunSettings:
    """What one run asks of the predictor (ignored without one).

    Attributes:
        predict_every: poses between prediction rounds.
        rc_samples, fc_samples: samples per robot-centric / frontier-centric cube (default: the robot's,
            :class:`~occdiff.client.robot.RobotConfig`).
        n_frontiers: frontier-centric cubes per round at most.
        steps, sampler: asked of the server (None: its defaults, the model card's).
        deadline_s: a round's budget, seconds.
        pmm_probability: ``P(m | d)`` of the robot's PMM merge (:class:`~occdiff.client.robot.RobotConfig`).
    """

    predict_every: int = 8
    rc_samples: int = RobotConfig.rc_samples
    fc_samples: int = RobotConfig.fc_samples
    n_frontiers: int = 2
    steps: int | None = None
    sampler: str | None = None
    deadline_s: float = 300.0
    pmm_probability: PmmProbability = RobotConfig.pmm_probability


def settings_from_args(args: Any) -> RunSettings:
    """The :class:`RunSettings` of the shared run flags (``--predict-every``, ``--samples``; see
    :func:`occdiff.eval.explore.serving.add_run_arguments`)."""
    kw = {} if args.samples is None else {"rc_samples": args.samples, "fc_samples": args.samples}
    return RunSettings(predict_every=args.predict_every, pmm_probability=args.pmm_probability, **kw)


def config_from_args(args: Any, variant: str, *, seed: int | None = None) -> ExploreConfig:
    """The :class:`ExploreConfig` of ``variant`` under the shared run flags (``--budget``,
    ``--coverage-target``, ``--block-agreement``, and ``--seed`` unless ``seed`` is given)."""
    return ExploreConfig(variant=variant, path_budget_m=args.budget, coverage_target=args.coverage_target,  # type: ignore[arg-type]
                         block_agreement=args.block_agreement, seed=args.seed if seed is None else seed)


def robot_config(settings: RunSettings, *, client: bool, seed: int) -> RobotConfig:
    from occdiff.client.frontiers import FrontierConfig

    return RobotConfig(merge=("pmm",), pmm_probability=settings.pmm_probability,
                       predict_every=settings.predict_every if client else 0,
                       rc_samples=settings.rc_samples, fc_samples=settings.fc_samples,
                       frontier=FrontierConfig(n_max=settings.n_frontiers, seed=seed), steps=settings.steps,
                       sampler=settings.sampler, deadline_s=settings.deadline_s, metrics_every=0, drain_s=0.0,
                       snapshots=0, seed=seed)


def dead_end_entries(poses: list[list[float]]) -> int:
    """Turnarounds: moves whose heading differs from the previous move's by more than :data:`TURNAROUND_DEG`."""
    n = 0
    for a, b in zip(poses[1:], poses[2:], strict=False):
        d = abs((b[3] - a[3] + math.pi) % (2 * math.pi) - math.pi)
        if math.degrees(d) > TURNAROUND_DEG:
            n += 1
    return n


def path_to(coverage: list[float], along: list[float], level: float) -> float | None:
    """The first ``along`` value (path length, seconds) at which ``coverage`` reaches ``level``."""
    for c, x in zip(coverage, along, strict=True):
        if c >= level:
            return float(x)
    return None


def run_one(ew: ExploreWorld, config: ExploreConfig, settings: RunSettings, client: Any = None,
            *, progress: Any = None) -> tuple[dict[str, Any], Explorer]:
    """Explore ``ew`` once; returns the run's JSON-ready result and the explorer (its map, for pictures)."""
    t0 = time.monotonic()
    explorer = Explorer(ew.world.name, ew.start, ew.sense, config,
                        robot_config(settings, client=client is not None, seed=config.seed), client)
    coverage: list[float] = []
    volume: list[float] = []
    collisions = 0

    def observe(ex: Explorer) -> bool:
        nonlocal collisions
        poses = ex.record.poses
        if len(poses) > 1 and ew.collides(np.asarray(poses[-2]), np.asarray(poses[-1])):
            collisions += 1
        frac, m3 = ew.coverage(ex.map)
        coverage.append(round(frac, 5))
        volume.append(round(m3, 3))
        if progress is not None:
            progress(ex, frac)
        return config.coverage_target is not None and frac >= config.coverage_target

    rec = explorer.run(observe)
    tap = explorer.tap
    plan = np.asarray(rec.plan_ms) if rec.plan_ms else np.zeros(1)
    out = {
        "world": ew.world.name, "variant": config.variant, "seed": config.seed,
        "explorable_m3": round(ew.explorable_m3, 3), "stop_reason": rec.stop_reason,
        "poses": len(rec.poses), "path_m": round(explorer.driven, 3),
        "coverage_final": coverage[-1] if coverage else 0.0,
        "path_to": {f"{int(lv * 100)}": path_to(coverage, rec.path_length, lv) for lv in COVERAGE_LEVELS},
        "time_to_s": {f"{int(lv * 100)}": path_to(coverage, rec.wall_s, lv) for lv in COVERAGE_LEVELS},
        "collisions": collisions, "dead_end_entries": dead_end_entries(rec.poses),
        "replans": rec.replans, "blocked_replans": rec.blocked,
        "goals": {k: sum(1 for g in rec.goals if g["kind"] == k) for k in ("local", "global", "none")},
        "prediction_requests": tap.submitted if tap is not None else 0,
        "predictions_merged": tap.succeeded if tap is not None else 0,
        "plan_ms": {"median": float(np.median(plan)), "p90": float(np.percentile(plan, 90)),
                    "max": float(plan.max()), "n": len(rec.plan_ms)},
        "wall_s": round(time.monotonic() - t0, 2),
        "series": {"path_m": [round(v, 3) for v in rec.path_length], "wall_s": [round(v, 3) for v in rec.wall_s],
                   "coverage": coverage, "observed_m3": volume},
        "trajectory": [[round(v, 3) for v in p] for p in rec.poses],
    }
    explorer.loop.close()
    return out, explorer
