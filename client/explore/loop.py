"""The exploration loop: plan, drive a few poses scanning at each, ask for predictions as the online loop
does, merge them, replan; stop at the caller's coverage target, the path budget or when no frontier is left.

Mapping, prediction rounds (RC at the robot, FC at the GBPlanner frontiers) and merging are
:class:`~occdiff.client.robot.RobotLoop`'s, fed one :class:`~occdiff.client.scans.Frame` per pose; the loop
waits for each round before the next pose (lock-step), so a run depends only on its seed, not on how fast
the server answers. Goals and paths are :class:`~occdiff.client.explore.planner.Planner`'s.

The loop knows only its map. The scans come from ``sense(pose) -> (points, origin)``; the caller's
``observe(explorer) -> bool`` runs after every pose (scoring against a ground truth, collision checks)
and stops the run by returning True.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.client.explore.gain import PredictionLayer, PredictionTap
from occdiff.client.explore.planner import ExploreConfig, Planner, PlanStep
from occdiff.client.robot import RobotConfig, RobotLoop
from occdiff.client.scans import Frame
from occdiff.shared.errors import ConfigError, TransportError

__all__ = ["MAX_IDLE_STEPS", "ExploreRecord", "Explorer", "Sense"]

MAX_IDLE_STEPS = 50  # planner steps in a row without a move before the run gives up

F64 = npt.NDArray[np.float64]
Sense = Callable[[F64], tuple[npt.NDArray[np.float32], F64]]


class _DrivenSource:
    """The frames a :class:`RobotLoop` is fed by hand (it never iterates them)."""

    def __init__(self, name: str) -> None:
        self.name = name
        self.count = 0

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[Frame]:
        return iter(())


@dataclass
class ExploreRecord:
    """What a run did, pose by pose and step by step (metres, seconds, milliseconds)."""

    poses: list[list[float]] = field(default_factory=list)  # (x, y, z, yaw) of every scan
    path_length: list[float] = field(default_factory=list)  # metres driven before each scan
    wall_s: list[float] = field(default_factory=list)  # seconds since the start at each scan
    goals: list[dict[str, Any]] = field(default_factory=list)  # each planner step's goal
    plan_ms: list[float] = field(default_factory=list)
    replans: int = 0  # planner steps after the first
    blocked: int = 0  # replans because the path ahead was no longer passable
    stop_reason: str = ""


class Explorer:
    """One exploration run (see the module docstring).

    Args:
        name: a name for reports.
        start: the first pose ``(x, y, z, yaw)``, z the floor under the robot.
        sense: the sensor.
        config: exploration settings.
        robot: the online loop's settings (prediction rounds, samples, merge); its ``lidar``,
            ``metrics_every`` and ``snapshots`` are not used.
        client: a :class:`~occdiff.client.transports.client.PredictionClient` (None: sensor only). The
            explorer does not close it.
    """

    def __init__(self, name: str, start: npt.ArrayLike, sense: Sense, config: ExploreConfig | None = None,
                 robot: RobotConfig | None = None, client: Any = None) -> None:
        self.config = cfg = config if config is not None else ExploreConfig()
        if cfg.uses_predictions and client is None:
            raise ConfigError(f"gain variant {cfg.variant!r} needs predictions: give a server", field="variant")
        pose = np.asarray(start, dtype=np.float64).reshape(-1)
        if pose.shape != (4,) or not np.all(np.isfinite(pose)):
            raise ConfigError(f"start must be four finite numbers (x, y, z, yaw), got {start!r}", field="start")
        self.name = name
        self.pose = pose
        self.sense = sense
        self.layer = PredictionLayer()
        self.tap = PredictionTap(client, self.layer) if client is not None else None
        rcfg = robot if robot is not None else RobotConfig(predict_every=0 if client is None else 8)
        self.robot_config = rcfg
        self._source = _DrivenSource(name)
        self.loop = RobotLoop(self._source, self.tap, rcfg)
        self.map = self.loop.primary
        self.planner = Planner(cfg)
        self.record = ExploreRecord()
        self.driven = 0.0
        self.last_plan: PlanStep | None = None
        self._t0 = time.monotonic()

    # ------------------------------------------------------------------ one pose
    def scan(self) -> None:
        """Scan at the current pose, map it and run the prediction round if one is due (and wait for it)."""
        points, origin = self.sense(self.pose)
        i = self._source.count
        self._source.count += 1
        self.loop.process(Frame(i, float(i), points, origin, float(self.pose[3])))
        if self.loop.in_flight() and not self.loop.drain(self.robot_config.deadline_s):
            raise TransportError(f"{self.name}: a prediction round did not finish within "
                                 f"{self.robot_config.deadline_s:g} s")
        r = self.record
        r.poses.append([float(v) for v in self.pose])
        r.path_length.append(self.driven)
        r.wall_s.append(time.monotonic() - self._t0)

    def wait_for_model(self, timeout_s: float = 120.0) -> None:
        """Before the first pose: wait for the server's model description (predictions need its cube)."""
        if self.tap is None or self.robot_config.predict_every == 0:
            return
        end = time.monotonic() + timeout_s
        while self.loop.geometry is None:
            self.loop.drain(0.0)
            if self.loop.status == "disabled":
                raise TransportError(f"predictions disabled: {self.loop.events[-1]['reason']}")
            if time.monotonic() > end:
                raise TransportError(f"the prediction server did not describe its model within {timeout_s:g} s")
            time.sleep(0.05)

    def _move(self, target: F64) -> None:
        d = target - self.pose[:2]
        step = float(np.hypot(d[0], d[1]))
        yaw = math.atan2(d[1], d[0]) if step > 1e-9 else float(self.pose[3])
        self.pose = np.array([target[0], target[1], self.pose[2], yaw])
        self.driven += step

    def _drive(self, step: PlanStep, observe: Callable[[Explorer], bool] | None) -> bool | None:
        """Drive up to ``replan_every`` poses along ``step.path``: each move goes to the farthest point of
        the path at most ``step_m`` further along whose straight segment is passable in the map as it is
        after the last scan. Returns whether the robot moved (None: ``observe`` stopped the run)."""
        cfg, r = self.config, self.record
        path = step.path
        s = _arclength(path)
        at = 0.0
        moved = False
        for _ in range(cfg.replan_every):
            if at >= s[-1] - 1e-9:
                self.planner.reached(path[-1])
                break
            grid = self.planner.local_grid(self.map, self.pose, cfg.step_m)
            ahead = np.flatnonzero((s > at + 1e-9) & (s <= at + cfg.step_m + 1e-9))
            target = None
            for k in ahead[::-1]:
                if self.planner.segment_clear(grid, self.pose[:2], path[k]):
                    target = int(k)
                    break
            if target is None:
                r.blocked += 1
                break
            self._move(path[target])
            at = float(s[target])
            moved = True
            self.scan()
            if observe is not None and observe(self):
                return None
            if self.driven >= cfg.path_budget_m or len(r.poses) >= cfg.max_poses:
                break
        else:
            if at >= s[-1] - 1e-9:
                self.planner.reached(path[-1])
        return moved

    # ------------------------------------------------------------------ the run
    def run(self, observe: Callable[[Explorer], bool] | None = None) -> ExploreRecord:
        """Explore until a stop rule fires; returns :attr:`record` (``stop_reason`` says which)."""
        cfg, r = self.config, self.record
        self.wait_for_model()
        self.scan()
        if observe is not None and observe(self):
            r.stop_reason = "coverage target"
            return r
        idle = 0
        while True:
            if self.driven >= cfg.path_budget_m:
                r.stop_reason = "path budget"
                break
            if len(r.poses) >= cfg.max_poses:
                r.stop_reason = "pose limit"
                break
            step = self.planner.plan(self.map, self.pose, self.layer)
            self.last_plan = step
            r.plan_ms.append(step.timings_ms["total"])
            if r.goals:
                r.replans += 1
            r.goals.append({"pose": len(r.poses) - 1, "kind": step.kind,
                            "goal": None if step.goal is None else [round(float(v), 3) for v in step.goal],
                            "path_m": round(step.path_length, 3),
                            "frontiers": len(step.frontiers.frontiers) if step.frontiers is not None else 0})
            if step.goal is None:
                r.stop_reason = "no frontier left"
                break
            moved = self._drive(step, observe)
            if moved is None:
                r.stop_reason = "coverage target"
                break
            idle = 0 if moved else idle + 1
            if not moved:  # nothing drivable towards it: count it as a visit, so it wears out
                self.planner.reached(step.goal)
            if idle >= MAX_IDLE_STEPS:
                r.stop_reason = "stuck"
                break
        return r


def _arclength(path: F64) -> F64:
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))]) if len(path) > 1 else np.zeros(1)
