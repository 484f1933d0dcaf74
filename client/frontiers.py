"""Frontier identification and ranking, GBPlanner-style (paper, III-B and Eq. 1; gbplanner_ros ground-robot config).

Around the robot, in the map's known free space:

1. **Graph.** Vertices are collision-free positions at the sensor's height: the voxel is known free
   and a robot-sized box around it holds no occupied voxel (nor unknown ones, if
   ``unknown_as_occupied``). One vertex is drawn at random in every ``vertex_spacing`` square cell
   within ``max_distance`` of the robot (at most ``max_vertices``, the nearest kept); the robot is the
   root. Edges join vertices at most ``edge_max`` apart whose straight segment stays collision-free.
2. **Shortest paths** from the root (Dijkstra over edge lengths).
3. **Volumetric gain** of each reachable vertex: rays cast from it through a sensor model
   (:class:`GainSensor`) count each voxel they meet once, weighted 60 unknown, 0 free, 0 occupied;
   a ray stops at the first occupied voxel.
4. **Exploration gain**, Eq. 1: ``exp(-lambda_direction * S) * sum_j VolumetricGain(v_j) *
   exp(-lambda_distance * D(v_1, v_j))`` over the vertices ``v_j`` of the shortest path from the root
   to the vertex, ``D`` the path length to ``v_j`` and ``S`` the angle (radians) between the direction
   from the root to the vertex and the exploration direction (0 when none is given).
5. **Frontiers**: reachable vertices (not the root) whose unknown fraction is at least
   ``min_unknown_fraction``, within ``max_distance`` of the robot; ranked by exploration gain, kept
   greedily if at least ``min_separation`` (the paper's d_m) from every better one, at most ``n_max``
   (n_max).

:func:`find_frontiers` works on any ternary block (usable on its own, e.g. for exploration);
:func:`select_frontiers` cuts the block out of an :class:`~occdiff.client.mapping.map.OccupancyMap`.
Everything is in the map frame, metres, unless a name says voxels.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from occdiff.client.checks import (
    check_fields,
    check_positive,
    finite,
    instance_of,
    integer,
    number_in,
    positive,
)
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import ConfigError, GeometryError

if TYPE_CHECKING:
    from occdiff.client.mapping.map import OccupancyMap, View

__all__ = ["Frontier", "FrontierConfig", "FrontierResult", "GainSensor", "find_frontiers", "select_frontiers"]

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class GainSensor:
    """The sensor model volumetric gain is counted through: rays spread over a full turn in azimuth
    and ``vfov_deg`` in elevation (the OS1-64's 33.2 degrees by default), ``range_m`` long.

    Attributes:
        range_m: ray length, metres (5 m: within it a vertex's view is what a prediction cube around
            a frontier would cover).
        vfov_deg: vertical field of view, degrees, centred on the horizontal.
        n_azimuth, n_elevation: rays per vertex ``n_azimuth * n_elevation``.
        unknown_weight, free_weight, occupied_weight: GBPlanner's voxel weights (60, 0, 0).
    """

    range_m: float = positive(5.0)
    vfov_deg: float = number_in(33.2, 0, 180, high_open=True)
    n_azimuth: int = positive(36, integer=True)
    n_elevation: int = positive(8, integer=True)
    unknown_weight: float = finite(60.0)
    free_weight: float = finite(0.0)
    occupied_weight: float = finite(0.0)

    def __post_init__(self) -> None:
        check_fields(self)

    def directions(self) -> F64:
        """Unit ray directions ``(n_azimuth * n_elevation, 3)``."""
        half = math.radians(self.vfov_deg) / 2
        elev = np.linspace(-half, half, self.n_elevation) if self.n_elevation > 1 else np.zeros(1)
        az = np.arange(self.n_azimuth) * (2 * math.pi / self.n_azimuth)
        e, a = np.meshgrid(elev, az, indexing="ij")
        return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)


@dataclass(frozen=True)
class FrontierConfig:
    """Settings of the frontier search (defaults: GBPlanner's ground-robot values, from gbplanner_ros, where
    it gives them, the paper's 7 m, and choices stated here).

    Attributes:
        max_distance: metres; vertices and frontiers lie within this of the robot (paper: 7 m).
        vertex_spacing: metres; one random vertex per square cell of this size.
        max_vertices: at most this many vertices, the robot included (GBPlanner: 500).
        edge_max: metres; longest edge (GBPlanner: 3 m).
        robot_half_extent: metres ``(x, y, z)``; the clearance box around a vertex.
        unknown_as_occupied: treat unknown voxels in the clearance box as obstacles.
        gain: the volumetric gain's sensor model.
        lambda_distance: Eq. 1's gamma_D, per metre of path (GBPlanner: 0.07).
        lambda_direction: Eq. 1's gamma_S, per radian of deviation from the exploration direction
            (GBPlanner: 0.3).
        min_unknown_fraction: a vertex is a frontier when at least this fraction of the voxels it
            sees is unknown (GBPlanner: 0.05).
        min_separation: metres; the paper's d_m (3 m: frontier cubes 6.4 m wide overlap by at most half).
        n_max: the paper's n_max, frontiers returned at most (3: a CPU server answers about three
            cubes per prediction round).
        seed: seed of the vertex sampling (the result is deterministic for a given map and seed).
    """

    max_distance: float = positive(7.0)
    vertex_spacing: float = positive(0.5)
    max_vertices: int = number_in(500, 1, 32767, integer=True)  # the gain kernel stamps voxels with int16 vertex ids
    edge_max: float = positive(3.0)
    robot_half_extent: tuple[float, float, float] = (0.3, 0.3, 0.3)
    unknown_as_occupied: bool = False
    gain: GainSensor = instance_of(GainSensor, default_factory=GainSensor)
    lambda_distance: float = positive(0.07, allow_zero=True)
    lambda_direction: float = positive(0.3, allow_zero=True)
    min_unknown_fraction: float = number_in(0.05, 0, 1)
    min_separation: float = positive(3.0, allow_zero=True)
    n_max: int = positive(3, integer=True)
    seed: int = integer(0)

    def __post_init__(self) -> None:
        check_fields(self)
        ext = self.robot_half_extent
        if len(ext) != 3:
            raise ConfigError(f"robot_half_extent must be three numbers (x, y, z), got {ext!r}",
                              field="robot_half_extent")
        for v in ext:
            check_positive("robot_half_extent", v, allow_zero=True)

    def block_half_extent(self, resolution: float) -> tuple[int, int]:
        """Voxels ``(horizontal, vertical)`` a block around the robot needs on each side."""
        hx = max(self.robot_half_extent[0], self.robot_half_extent[1])
        horiz = math.ceil((self.max_distance + max(self.gain.range_m, hx)) / resolution) + 2
        reach = self.gain.range_m * math.sin(math.radians(self.gain.vfov_deg) / 2)
        vert = math.ceil(max(reach, self.robot_half_extent[2]) / resolution) + 2
        return horiz, vert


@dataclass(frozen=True)
class Frontier:
    """One selected frontier vertex.

    Attributes:
        position: ``(3,)`` metres, map frame (at the sensor's height).
        exploration_gain: Eq. 1.
        volumetric_gain: weighted voxel count from this vertex.
        unknown_fraction: unknown share of the voxels its rays met.
        path_length: metres along the graph from the robot.
        vertex: index into :attr:`FrontierResult.vertices`.
    """

    position: F64
    exploration_gain: float
    volumetric_gain: float
    unknown_fraction: float
    path_length: float
    vertex: int


@dataclass
class FrontierResult:
    """Frontiers, best first, and the graph behind them (for figures: vertices gray, frontiers yellow).

    Per-vertex arrays are ``(V,)``; unreachable vertices have ``path_length = inf`` and zero gains.
    """

    frontiers: list[Frontier]
    vertices: F64  # (V, 3) metres; vertex 0 is the robot
    edges: npt.NDArray[np.int64]  # (E, 2) collision-free vertex pairs
    path_length: F64
    predecessor: npt.NDArray[np.int64]  # (V,) on the shortest path tree, -1 for the root and unreachable
    volumetric_gain: F64
    unknown_fraction: F64
    exploration_gain: F64
    is_frontier: npt.NDArray[np.bool_]  # passed the unknown-fraction and distance tests
    timings_ms: dict[str, float]

    @property
    def positions(self) -> F64:
        """``(K, 3)`` metres of the selected frontiers, best first."""
        return np.array([f.position for f in self.frontiers]).reshape(-1, 3)


def _box_any(mask: npt.NDArray[np.bool_], hx: int, hy: int) -> npt.NDArray[np.bool_]:
    """True where the ``(2 hx + 1) x (2 hy + 1)`` window around a cell holds a True (integral image)."""
    nx, ny = mask.shape
    s = np.zeros((nx + 1, ny + 1), dtype=np.int32)
    s[1:, 1:] = mask.astype(np.int32).cumsum(0).cumsum(1)
    x0 = np.clip(np.arange(nx) - hx, 0, nx)
    x1 = np.clip(np.arange(nx) + hx + 1, 0, nx)
    y0 = np.clip(np.arange(ny) - hy, 0, ny)
    y1 = np.clip(np.arange(ny) + hy + 1, 0, ny)
    total = s[x1][:, y1] - s[x0][:, y1] - s[x1][:, y0] + s[x0][:, y0]
    return total > 0


def _exploration_direction(direction: Any) -> F64 | None:
    if direction is None:
        return None
    d = np.asarray(direction, dtype=np.float64).reshape(-1)
    if d.shape == (1,):
        d = np.array([math.cos(d[0]), math.sin(d[0])])
    if d.shape not in ((2,), (3,)) or not np.all(np.isfinite(d)) or np.hypot(d[0], d[1]) == 0:
        raise GeometryError("exploration_direction must be a yaw (radians) or a non-vertical 2D/3D vector",
                            field="exploration_direction")
    return d[:2] / np.hypot(d[0], d[1])


def find_frontiers(block: Any, block_origin: Any, resolution: float, robot_position: Any,
                   config: FrontierConfig | None = None, exploration_direction: Any = None, *,
                   unknown_weights: Any = None) -> FrontierResult:
    """Frontiers in a ternary block.

    Args:
        block: ``[z, x, y]`` uint8 ternary voxels (UNKNOWN / FREE / OCCUPIED), the map around the robot.
        block_origin: lattice index ``(ix, iy, iz)`` of the block's min corner.
        resolution: voxel edge, metres.
        robot_position: ``(3,)`` sensor position, metres, map frame; must lie inside the block.
        config: search settings.
        exploration_direction: yaw (radians) or vector of the preferred exploration direction, or
            ``None`` (no direction term).
        unknown_weights: ``[z, x, y]`` float array of the block's shape, or ``None``: a factor on
            ``gain.unknown_weight`` per unknown voxel (e.g. a predicted probability of being free), so
            an unknown voxel a ray meets adds ``unknown_weight * unknown_weights[voxel]`` to the
            volumetric gain instead of ``unknown_weight``; the unknown fraction still counts voxels.
    """
    cfg = config if config is not None else FrontierConfig()
    t_start = time.perf_counter()
    grid = np.asarray(block)
    if grid.ndim != 3 or grid.dtype != np.uint8:
        raise GeometryError(f"block must be a [z, x, y] uint8 ternary array, got {grid.dtype} {grid.shape}",
                            field="block")
    org = np.asarray(block_origin, dtype=np.int64).reshape(3)
    robot = np.asarray(robot_position, dtype=np.float64).reshape(-1)
    if robot.shape != (3,) or not np.all(np.isfinite(robot)):
        raise GeometryError(f"robot_position must be three finite numbers, got {robot_position!r}",
                            field="robot_position")
    direction = _exploration_direction(exploration_direction)
    res = float(resolution)
    nz, nx, ny = grid.shape
    # continuous block voxel coordinates (x, y, z) of the robot
    rv = robot / res - org[[0, 1, 2]]
    rx, ry, rz = (int(math.floor(c)) for c in rv)
    if not (0 <= rx < nx and 0 <= ry < ny and 0 <= rz < nz):
        raise GeometryError("robot_position lies outside the block", field="robot_position")

    # ---- 1. vertices: known free at the sensor's height, clear of obstacles in a robot-sized box
    hx, hy, hz = (int(math.ceil(e / res - 1e-9)) for e in cfg.robot_half_extent)
    slab = grid[max(0, rz - hz):min(nz, rz + hz + 1)]
    obstacle = (slab == OCCUPIED).any(axis=0)
    if cfg.unknown_as_occupied:
        obstacle |= (slab == UNKNOWN).any(axis=0)
    passable = (grid[rz] == FREE) & ~_box_any(obstacle, hx, hy)
    passable[rx, ry] = True  # the robot stands where it stands
    gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    ccx, ccy = gx + 0.5 - rv[0], gy + 0.5 - rv[1]
    near = (ccx * ccx + ccy * ccy) <= (cfg.max_distance / res) ** 2
    cand = np.flatnonzero(passable & near)
    cand = cand[cand != rx * ny + ry]  # the robot's cell is the root already
    rng = np.random.default_rng(cfg.seed)
    cand = cand[rng.permutation(len(cand))]
    cell = max(1, int(round(cfg.vertex_spacing / res)))
    cx, cy = cand // ny, cand % ny
    _, first = np.unique((cx // cell) * (ny // cell + 1) + cy // cell, return_index=True)
    picked = cand[first]
    pd = np.hypot(picked // ny + 0.5 - rv[0], picked % ny + 0.5 - rv[1])
    picked = picked[np.argsort(pd, kind="stable")][: cfg.max_vertices - 1]
    vxy = np.concatenate([rv[None, :2], np.stack([picked // ny + 0.5, picked % ny + 0.5], axis=1)])
    n_v = len(vxy)
    vertices = np.column_stack([(vxy + org[:2]) * res, np.full(n_v, robot[2])])
    vertices[0] = robot
    t_graph = time.perf_counter()

    from occdiff.client import frontier_kernels as fk

    # ---- 2. edges and shortest paths
    diff = vertices[:, None, :2] - vertices[None, :, :2]
    length = np.hypot(diff[..., 0], diff[..., 1])
    ii, jj = np.nonzero(np.triu(length <= cfg.edge_max, k=1))
    pairs = np.stack([ii, jj], axis=1).astype(np.int64)
    clear = fk.edges_clear(passable, vxy, pairs) if len(pairs) else np.zeros(0, dtype=bool)
    edges = pairs[clear]
    weights = np.full((n_v, n_v), np.inf)
    weights[edges[:, 0], edges[:, 1]] = length[edges[:, 0], edges[:, 1]]
    weights[edges[:, 1], edges[:, 0]] = length[edges[:, 0], edges[:, 1]]
    dist, pred = fk.dijkstra_dense(weights, 0)
    reach = np.isfinite(dist)
    t_paths = time.perf_counter()

    # ---- 3. volumetric gain
    g = cfg.gain
    origins = np.column_stack([vxy[reach], np.full(int(reach.sum()), rv[2])])
    vol = np.zeros(n_v)
    unknown_frac = np.zeros(n_v)
    if unknown_weights is None:
        counts = fk.volumetric_counts(grid, origins, g.directions(), g.range_m / res)
        vol[reach] = counts @ np.array([g.unknown_weight, g.free_weight, g.occupied_weight])
    else:
        uw = np.ascontiguousarray(unknown_weights, dtype=np.float32)
        if uw.shape != grid.shape:
            raise GeometryError(f"unknown_weights must have the block's shape {grid.shape}, got {uw.shape}",
                                field="unknown_weights")
        counts, unknown_sum = fk.volumetric_weighted(grid, uw, origins, g.directions(), g.range_m / res)
        vol[reach] = g.unknown_weight * unknown_sum + counts @ np.array([0.0, g.free_weight, g.occupied_weight])
    unknown_frac[reach] = counts[:, 0] / np.maximum(counts.sum(axis=1), 1)
    t_gain = time.perf_counter()

    # ---- 4. exploration gain (Eq. 1), accumulated down the shortest-path tree
    path_gain = np.zeros(n_v)
    order = np.argsort(dist, kind="stable")
    for v in order[: int(reach.sum())]:
        own = vol[v] * math.exp(-cfg.lambda_distance * dist[v])
        path_gain[v] = own if pred[v] < 0 else path_gain[pred[v]] + own
    deviation = np.zeros(n_v)
    if direction is not None:
        heading = vertices[:, :2] - robot[:2]
        norm = np.hypot(heading[:, 0], heading[:, 1])
        cosang = (heading @ direction) / np.where(norm > 0, norm, 1.0)
        deviation = np.where(norm > 0, np.arccos(np.clip(cosang, -1.0, 1.0)), 0.0)
    explore = np.where(reach, np.exp(-cfg.lambda_direction * deviation) * path_gain, 0.0)

    # ---- 5. frontiers: unknown enough, near enough; best first, d_m apart, at most n_max
    euclid = np.hypot(vertices[:, 0] - robot[0], vertices[:, 1] - robot[1])
    is_frontier = reach & (unknown_frac >= cfg.min_unknown_fraction) & (euclid <= cfg.max_distance)
    is_frontier[0] = False
    chosen: list[int] = []
    for v in np.flatnonzero(is_frontier)[np.argsort(-explore[is_frontier], kind="stable")]:
        if len(chosen) >= cfg.n_max:
            break
        if all(np.hypot(*(vertices[v, :2] - vertices[c, :2])) >= cfg.min_separation for c in chosen):
            chosen.append(int(v))
    frontiers = [Frontier(vertices[v].copy(), float(explore[v]), float(vol[v]), float(unknown_frac[v]),
                          float(dist[v]), v) for v in chosen]
    t_end = time.perf_counter()
    timings = {"vertices": (t_graph - t_start) * 1e3, "paths": (t_paths - t_graph) * 1e3,
               "gain": (t_gain - t_paths) * 1e3, "rank": (t_end - t_gain) * 1e3, "total": (t_end - t_start) * 1e3}
    return FrontierResult(frontiers, vertices, edges, dist, pred, vol, unknown_frac, explore, is_frontier, timings)


def select_frontiers(occupancy_map: OccupancyMap, robot_position: Any, config: FrontierConfig | None = None,
                     exploration_direction: Any = None, view: View = "sensor") -> FrontierResult:
    """:func:`find_frontiers` on the block of ``occupancy_map`` around ``robot_position`` (metres).

    ``view="sensor"`` counts unknown space as the sensor left it (predictions do not hide frontiers);
    ``"merged"`` treats merged predictions as known. The cut's time is included in ``timings_ms``.
    """
    cfg = config if config is not None else FrontierConfig()
    t0 = time.perf_counter()
    res = occupancy_map.resolution
    horiz, vert = cfg.block_half_extent(res)
    rv = occupancy_map.voxel_index(robot_position)[0]
    lo = (int(rv[0]) - horiz, int(rv[1]) - horiz, int(rv[2]) - vert)
    block = occupancy_map.cut_box(lo, (2 * vert + 1, 2 * horiz + 1, 2 * horiz + 1), view)
    t_cut = (time.perf_counter() - t0) * 1e3
    result = find_frontiers(block, lo, res, robot_position, cfg, exploration_direction)
    result.timings_ms["cut"] = t_cut
    result.timings_ms["total"] += t_cut
    return result
