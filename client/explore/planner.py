"""One planner step of exploration: pick the next goal and a path to it, from the robot's map.

1. **Plan grid** (:func:`~occdiff.client.explore.navigation.nav_grid`) over the map's extent at the
   robot's height, from the sensor view only, and shortest paths from the robot on it.
2. **Local goal**: the GBPlanner-style frontiers around the robot
   (:func:`~occdiff.client.frontiers.find_frontiers`, Eq. 1), on the block and unknown-voxel weights of
   the gain variant (:func:`~occdiff.client.explore.gain.gain_inputs`); the best-ranked one with a
   passable cell within ``snap_radius`` becomes the goal.
3. **Global goal**, when no local frontier is reachable (GBPlanner's global planner, simplified): the
   nearest passable cell (by path) within ``snap_radius`` of a cluster of classic frontier cells; for the
   prediction-aware variants an unknown cell the merged map calls occupied opens no frontier, unless no
   other frontier is left (a wrong prediction must not end the exploration).
4. **Path**: the shortest 8-connected path on the plan grid, as cell centres in metres.

Goals the robot has already reached ``max_goal_visits`` times are passed over (frontiers that no view
from there can clear, e.g. space behind a railing). Everything is in the map frame, metres.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from occdiff.client.checks import check_fields, instance_of, integer, number_in, one_of, positive
from occdiff.client.explore.gain import (
    GAIN_VARIANTS,
    GainVariant,
    PredictionLayer,
    gain_inputs,
    predicted_walls,
)
from occdiff.client.explore.navigation import NavGrid, frontier_cells, grid_distances, nav_grid, trace_path
from occdiff.client.frontiers import FrontierConfig, FrontierResult, find_frontiers
from occdiff.client.mapping import OccupancyMap
from occdiff.shared.errors import ConfigError

__all__ = ["ExploreConfig", "PlanStep", "Planner"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ExploreConfig:
    """Settings of exploration. Built once at the entry point.

    Attributes:
        variant: the gain variant (:mod:`occdiff.client.explore.gain`).
        frontier: the local frontier search (GBPlanner's settings; ``n_max`` candidates are tried in turn).
        clearance: metres a passable cell keeps from obstacles and unseen space (footprint radius plus a
            margin).
        min_clearance: the clearance of a second try when no goal is left at ``clearance`` (at most
            ``clearance``; just over the footprint radius).
        mount_height: the sensor above the floor, metres.
        body_above_sensor: metres; the robot's body reaches this far above the sensor.
        step_m: metres between poses (one scan each).
        replan_every: poses driven between planner steps (a blocked path replans at once).
        snap_radius: metres; a goal is the passable cell nearest a frontier within this.
        min_frontier_cells: a global frontier needs this many frontier cells within ``snap_radius``.
        max_goal_visits: a goal already reached this often is passed over.
        keep_goal: a frontier near the goal being driven to stays the goal while its exploration gain is
            at least this share of the best one's.
        max_extent: metres; the plan grid reaches at most this far from the robot in x and y.
        prior_free: the probability of being free of an unknown voxel no prediction covers
            (``"expected"``, ``"information"``).
        disagreement_weight: weight of the samples' disagreement (``"information"``).
        block_agreement: what counts as a predicted wall for the prediction-aware variants: None, the
            merged map's PMM belief above its threshold; a number in (0, 1], at least that share of the
            newest cube's samples calling the voxel occupied
            (:func:`~occdiff.client.explore.gain.predicted_walls`).
        coverage_target: stop when the caller's coverage reaches this fraction (None: never).
        path_budget_m: stop after this many metres driven.
        max_poses: stop after this many poses.
        seed: seeds the frontier search's vertex sampling (with the pose index).
    """

    variant: GainVariant = one_of("sensor", GAIN_VARIANTS)
    frontier: FrontierConfig = instance_of(
        FrontierConfig, default_factory=lambda: FrontierConfig(n_max=6, min_unknown_fraction=0.1))
    clearance: float = positive(0.4)
    min_clearance: float = positive(0.32)
    mount_height: float = positive(1.0)
    body_above_sensor: float = positive(0.3, allow_zero=True)
    step_m: float = positive(0.5)
    replan_every: int = positive(4, integer=True)
    snap_radius: float = positive(1.0)
    min_frontier_cells: int = positive(6, integer=True)
    max_goal_visits: int = positive(2, integer=True)
    keep_goal: float = positive(0.5, allow_zero=True)
    max_extent: float = positive(60.0)
    prior_free: float = number_in(0.9, 0, 1)
    disagreement_weight: float = positive(1.0, allow_zero=True)
    block_agreement: float | None = number_in(None, 0, 1, low_open=True, optional=True)
    coverage_target: float | None = number_in(0.9, 0, 1, low_open=True, optional=True)
    path_budget_m: float = positive(200.0)
    max_poses: int = positive(2000, integer=True)
    seed: int = integer(0)

    def __post_init__(self) -> None:
        check_fields(self)
        if self.min_clearance > self.clearance:
            raise ConfigError(f"min_clearance {self.min_clearance!r} must not exceed clearance {self.clearance!r}",
                              field="min_clearance")

    @property
    def uses_predictions(self) -> bool:
        return self.variant != "sensor"


@dataclass
class PlanStep:
    """One planner step's answer.

    Attributes:
        goal: ``(2,)`` metres, or None when no frontier is left.
        kind: ``"local"`` (a GBPlanner frontier), ``"global"`` (a classic frontier cluster) or ``"none"``.
        path: ``(N, 2)`` metres from the robot's cell to the goal (cell centres).
        path_length: metres along ``path``.
        frontiers: the local frontier search (for pictures), or None.
        timings_ms: ``grid``, ``paths``, ``frontiers``, ``global``, ``total``.
    """

    goal: F64 | None
    kind: Literal["local", "global", "none"]
    path: F64
    path_length: float
    frontiers: FrontierResult | None
    timings_ms: dict[str, float]


class Planner:
    """Goal choice and path planning on an :class:`OccupancyMap` (see the module docstring)."""

    def __init__(self, config: ExploreConfig | None = None) -> None:
        self.config = config if config is not None else ExploreConfig()
        self.visits: list[tuple[float, float, int]] = []  # goals reached: (x, y, times)
        self.steps = 0
        self.clearance = self.config.clearance  # of the last step (and of the drive along its path)
        self.goal: F64 | None = None  # the goal being driven to
        self.last_grid: NavGrid | None = None

    # ------------------------------------------------------------------ goal bookkeeping
    def reached(self, xy: npt.ArrayLike) -> None:
        """Tell the planner the robot reached a goal at ``xy`` metres."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1)
        self.goal = None
        for i, (x, y, n) in enumerate(self.visits):
            if math.hypot(p[0] - x, p[1] - y) <= self.config.snap_radius:
                self.visits[i] = (x, y, n + 1)
                return
        self.visits.append((float(p[0]), float(p[1]), 1))

    def _worn_out(self, xy: npt.ArrayLike) -> bool:
        p = np.asarray(xy, dtype=np.float64).reshape(-1)
        return any(n >= self.config.max_goal_visits and math.hypot(p[0] - x, p[1] - y) <= self.config.snap_radius
                   for x, y, n in self.visits)

    # ------------------------------------------------------------------ the grid
    def layers(self, occupancy_map: OccupancyMap, pose: npt.ArrayLike) -> tuple[int, int, int]:
        """Lattice ``(floor, sensor, top)`` layers of a robot pose ``(x, y, z, yaw)`` (z: the floor)."""
        p = np.asarray(pose, dtype=np.float64).reshape(-1)
        res = occupancy_map.resolution
        floor = int(math.floor(p[2] / res + 1e-9)) - 1  # the floor's top voxel lies just under the contact
        sensor = int(math.floor((p[2] + self.config.mount_height) / res))
        top = int(math.floor((p[2] + self.config.mount_height + self.config.body_above_sensor) / res))
        return floor, sensor, top

    def grid(self, occupancy_map: OccupancyMap, pose: npt.ArrayLike,
             box: tuple[tuple[int, int], tuple[int, int]] | None = None) -> NavGrid:
        """The plan grid around ``pose``: over the map's extent (at most ``max_extent`` from the robot),
        or over the lattice box ``((ix0, iy0), (ix1, iy1))`` (half-open) when given."""
        cfg = self.config
        res = occupancy_map.resolution
        p = np.asarray(pose, dtype=np.float64).reshape(-1)
        floor, sensor, top = self.layers(occupancy_map, p)
        if box is None:
            c = np.floor(p[:2] / res).astype(np.int64)
            r = int(math.ceil(cfg.max_extent / res))
            lo_xy, hi_xy = c - r, c + r + 1
            bounds = occupancy_map.bounds()
            if bounds is not None:
                lo_xy = np.maximum(lo_xy, np.asarray(bounds[0][:2]))
                hi_xy = np.minimum(hi_xy, np.asarray(bounds[1][:2]))
            lo_xy, hi_xy = np.minimum(lo_xy, c - 1), np.maximum(hi_xy, c + 2)
        else:
            lo_xy, hi_xy = np.asarray(box[0]), np.asarray(box[1])
        lo = (int(lo_xy[0]), int(lo_xy[1]), floor - 1)
        shape = (top - floor + 2, int(hi_xy[0] - lo_xy[0]), int(hi_xy[1] - lo_xy[1]))
        slab = occupancy_map.cut_box(lo, shape, "sensor")
        return nav_grid(slab, lo, res, sensor, floor, self.clearance)

    def local_grid(self, occupancy_map: OccupancyMap, pose: npt.ArrayLike, radius: float) -> NavGrid:
        """The plan grid of the square ``radius`` metres (plus the clearance) around ``pose``, as the map is now."""
        res = occupancy_map.resolution
        a = np.asarray(pose, dtype=np.float64).reshape(-1)[:2]
        pad = radius + self.clearance + 4 * res
        lo = np.floor((a - pad) / res).astype(np.int64)
        hi = np.floor((a + pad) / res).astype(np.int64) + 1
        return self.grid(occupancy_map, pose, box=((int(lo[0]), int(lo[1])), (int(hi[0]), int(hi[1]))))

    @staticmethod
    def segment_clear(grid: NavGrid, a: npt.ArrayLike, b: npt.ArrayLike) -> bool:
        """Whether the straight drive from ``a`` to ``b`` ``(x, y)`` metres stays on passable cells of
        ``grid`` (the start cell excepted: the robot stands there)."""
        pa = np.asarray(a, dtype=np.float64).reshape(-1)[:2]
        pb = np.asarray(b, dtype=np.float64).reshape(-1)[:2]
        start = grid.cell(pa)
        n = max(2, int(math.ceil(np.hypot(*(pb - pa)) / (grid.resolution / 3))) + 1)
        for t in np.linspace(0.0, 1.0, n)[1:]:
            c = grid.cell(pa + t * (pb - pa))
            if c != start and not (grid.inside(c) and grid.passable[c]):
                return False
        return True

    # ------------------------------------------------------------------ one step
    def plan(self, occupancy_map: OccupancyMap, pose: npt.ArrayLike,
             layer: PredictionLayer | None = None) -> PlanStep:
        """Goal and path from ``pose`` ``(x, y, z, yaw)`` (z: the floor under the robot); when none is left
        at ``clearance``, once more at ``min_clearance`` (a door that noise narrowed must not trap the robot)."""
        self.clearance = self.config.clearance
        step = self._plan(occupancy_map, pose, layer)
        if step.goal is None and self.config.min_clearance < self.config.clearance:
            first_ms = step.timings_ms["total"]
            self.clearance = self.config.min_clearance
            self.steps -= 1  # the same step, sampled alike
            step = self._plan(occupancy_map, pose, layer)
            step.timings_ms["total"] += first_ms
        return step

    def _plan(self, occupancy_map: OccupancyMap, pose: npt.ArrayLike, layer: PredictionLayer | None) -> PlanStep:
        cfg = self.config
        t0 = time.perf_counter()
        p = np.asarray(pose, dtype=np.float64).reshape(-1)
        res = occupancy_map.resolution
        tm: dict[str, float] = {}
        grid = self.grid(occupancy_map, p)
        self.last_grid = grid
        start = grid.cell(p[:2])
        t1 = time.perf_counter()
        tm["grid"] = (t1 - t0) * 1e3
        dist, pred = grid_distances(grid, start)
        reach = np.isfinite(dist)
        t2 = time.perf_counter()
        tm["paths"] = (t2 - t1) * 1e3
        snap = int(math.ceil(cfg.snap_radius / res))

        def snap_goal(xy: F64, within: float = math.inf) -> tuple[int, int] | None:
            c = grid.cell(xy)
            a0, a1 = max(c[0] - snap, 0), min(c[0] + snap + 1, dist.shape[0])
            b0, b1 = max(c[1] - snap, 0), min(c[1] + snap + 1, dist.shape[1])
            if a0 >= a1 or b0 >= b1:
                return None
            sub = reach[a0:a1, b0:b1]
            if not sub.any():
                return None
            ii, jj = np.nonzero(sub)
            d = np.hypot(ii + a0 - c[0], jj + b0 - c[1])
            ok = (d <= snap) & (dist[ii + a0, jj + b0] <= within)
            if not ok.any():
                return None
            k = int(np.argmin(np.where(ok, d, np.inf)))
            return int(ii[k] + a0), int(jj[k] + b0)

        # ---- local: GBPlanner-style frontiers around the robot
        sensor_pos = np.array([p[0], p[1], p[2] + cfg.mount_height])
        fcfg = cfg.frontier
        fcfg = dataclasses.replace(fcfg, seed=(cfg.seed * 100_003 + self.steps) % (1 << 31))
        horiz, vert = fcfg.block_half_extent(res)
        rv = occupancy_map.voxel_index(sensor_pos)[0]
        lo = (int(rv[0]) - horiz, int(rv[1]) - horiz, int(rv[2]) - vert)
        shape = (2 * vert + 1, 2 * horiz + 1, 2 * horiz + 1)
        sensor_block = occupancy_map.cut_box(lo, shape, "sensor")
        merged_block = freq = covered = None
        by_samples = cfg.block_agreement is not None
        if by_samples and layer is None:
            layer = PredictionLayer()  # nothing predicted yet: no predicted wall
        if cfg.uses_predictions:
            if not by_samples:
                merged_block = occupancy_map.cut_box(lo, shape, "merged")
            if layer is not None and (by_samples or cfg.variant in ("expected", "information")):
                freq, covered = layer.paste(lo, shape)
        block, weights = gain_inputs(cfg.variant, sensor_block, merged_block, freq, covered,
                                     prior_free=cfg.prior_free, disagreement_weight=cfg.disagreement_weight,
                                     agreement=cfg.block_agreement)
        frontiers = find_frontiers(block, lo, res, sensor_pos, fcfg, exploration_direction=float(p[3]),
                                   unknown_weights=weights)
        t3 = time.perf_counter()
        tm["frontiers"] = (t3 - t2) * 1e3
        self.steps += 1
        goal: tuple[int, int] | None = None
        kind: Literal["local", "global", "none"] = "none"
        # a frontier near the goal being driven to keeps it while its gain is within ``keep_goal`` of the
        # best one (replanning every few poses would otherwise swing between near-equal frontiers)
        ranked = list(frontiers.frontiers)
        if self.goal is not None and ranked:
            best = ranked[0].exploration_gain
            keep = [f for f in ranked if np.hypot(*(f.position[:2] - self.goal)) <= cfg.snap_radius
                    and f.exploration_gain >= cfg.keep_goal * best]
            ranked = keep[:1] + [f for f in ranked if not keep or f is not keep[0]]
        for f in ranked:
            if self._worn_out(f.position[:2]):
                continue
            # the cell must be about as far along the plan grid as along the graph (not behind a wall)
            c = snap_goal(f.position[:2], within=f.path_length + 2 * cfg.snap_radius + 1.0)
            if c is not None and c != start:
                goal, kind = c, "local"
                break
        # ---- global: the nearest cluster of classic frontier cells; with predictions, first those that do
        # not open onto a predicted wall, then (a prediction may be wrong) any
        blocked_options: list[npt.NDArray[np.bool_] | None] = [None]
        if goal is None and cfg.uses_predictions:
            _, sensor_layer, _ = self.layers(occupancy_map, p)
            ring_lo, ring_shape = (grid.lo[0], grid.lo[1], sensor_layer), (1, *grid.passable.shape)
            ring = ring_freq = ring_cov = None
            if by_samples and layer is not None:
                ring_freq, ring_cov = layer.paste(ring_lo, ring_shape)
            else:
                ring = occupancy_map.cut_box(ring_lo, ring_shape, "merged")
            walls = predicted_walls(np.ones(ring_shape, dtype=bool), ring, ring_freq, ring_cov, cfg.block_agreement)
            blocked_options.insert(0, walls[0] & grid.unknown_at_sensor)
        for blocked in blocked_options:
            if goal is not None:
                break
            cells = frontier_cells(grid, blocked)
            k = 2 * snap + 1
            density = ndimage.uniform_filter(cells.astype(np.float32), size=k, mode="constant") * k * k
            valid = cells & (density >= cfg.min_frontier_cells - 0.5)
            if valid.any():
                near = ndimage.distance_transform_edt(~valid) * res <= cfg.snap_radius
                cand = reach & near
                cand[start] = False
                if self.goal is not None:
                    g = grid.cell(self.goal)
                    if grid.inside(g) and cand[g]:
                        dist_rank = np.where(cand, dist, np.inf)
                        dist_rank[g] = -1.0  # still a frontier: keep driving to it
                        cand_order = np.argsort(dist_rank, axis=None)
                    else:
                        cand_order = None
                else:
                    cand_order = None
                order = cand_order if cand_order is not None else np.argsort(np.where(cand, dist, np.inf), axis=None)
                for flat in order[: int(cand.sum())]:
                    c = (int(flat // dist.shape[1]), int(flat % dist.shape[1]))
                    if not self._worn_out(grid.centre([c])[0]):
                        goal, kind = c, "global"
                        break
        tm["global"] = (time.perf_counter() - t3) * 1e3
        if goal is None:
            self.goal = None
            tm["total"] = (time.perf_counter() - t0) * 1e3
            return PlanStep(None, "none", np.zeros((0, 2)), 0.0, frontiers, tm)
        self.goal = grid.centre([goal])[0]
        cells_path = trace_path(pred, goal)
        path = grid.centre(cells_path)
        path[0] = p[:2]
        tm["total"] = (time.perf_counter() - t0) * 1e3
        return PlanStep(grid.centre([goal])[0], kind, path, float(dist[goal]), frontiers, tm)
