"""Collision-free robot paths through a world, with a pose every ~0.5 m.

``trajectory(world) -> (N, 4)`` float64 poses ``(x, y, z, yaw)``: metres in the map frame, z the floor under
the robot (add the LiDAR's mount height for the sensor), yaw radians, the direction of travel.

The path follows ``world.meta["waypoints"]`` (procedural worlds: a depth-first tour of the corridor graph
with detours through open doors; ``env1``: down the hallway, round the right turn, to the end and back;
``env2``: one loop of the square). Each leg is a straight segment when the robot's footprint clears it,
otherwise a shortest path on the plan grid that prefers the middle of free space. Clearance: every pose
keeps ``robot_radius`` metres from any wall, furniture, railing or stairwell (``world.free_2d``).
Worlds without waypoints (loaded maps) get a greedy tour over far-apart navigable points.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from occdiff.shared.errors import DataError
from occdiff.sim.world import World

__all__ = ["clearance_map", "is_collision_free", "trajectory"]

FloatArray = npt.NDArray[np.float64]


def clearance_map(world: World) -> FloatArray:
    """Distance (metres) from each plan cell's centre to the nearest non-navigable cell; 0 off the plan."""
    if world.free_2d is None:
        raise DataError(f"world {world.name!r} has no navigable plan (free_2d)")
    dist: FloatArray = np.asarray(ndimage.distance_transform_edt(world.free_2d), dtype=np.float64)
    out: FloatArray = dist * float(world.voxel_size)
    return out


def is_collision_free(world: World, poses: npt.ArrayLike, robot_radius: float = 0.3) -> bool:
    """Whether every pose's (x, y) keeps ``robot_radius`` metres of clearance."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 4)
    return bool(np.all(_clear_at(world, clearance_map(world), p[:, :2]) >= robot_radius))


def _clear_at(world: World, clear: FloatArray, xy: FloatArray) -> FloatArray:
    ij = np.floor(xy / world.voxel_size).astype(np.int64) - np.asarray(world.lo[:2])
    ok = np.all((ij >= 0) & (ij < np.asarray(clear.shape)), axis=1)
    out = np.zeros(len(xy))
    out[ok] = clear[ij[ok, 0], ij[ok, 1]]
    return out


def _grid_path(nav: npt.NDArray[np.bool_], clear: FloatArray, a: tuple[int, int], b: tuple[int, int],
               pad: int = 40) -> list[tuple[int, int]] | None:
    """A* on the 8-connected cells of ``nav`` inside the box around ``a``, ``b`` (+ ``pad``); cost favours
    clearance so paths keep to the middle of corridors and doors."""
    i0, i1 = max(min(a[0], b[0]) - pad, 0), min(max(a[0], b[0]) + pad + 1, nav.shape[0])
    j0, j1 = max(min(a[1], b[1]) - pad, 0), min(max(a[1], b[1]) + pad + 1, nav.shape[1])
    sub = nav[i0:i1, j0:j1]
    penalty = 1.0 + 0.5 / np.maximum(clear[i0:i1, j0:j1], 0.05)
    start, goal = (a[0] - i0, a[1] - j0), (b[0] - i0, b[1] - j0)
    if not (sub[start] and sub[goal]):
        return None
    best = {start: 0.0}
    came: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(0.0, 0.0, start)]
    steps = [(di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    while heap:
        _, g, c = heapq.heappop(heap)
        if c == goal:
            path = [c]
            while c in came:
                c = came[c]
                path.append(c)
            return [(p[0] + i0, p[1] + j0) for p in reversed(path)]
        if g > best.get(c, math.inf):
            continue
        for di, dj, ln in steps:
            n = (c[0] + di, c[1] + dj)
            if not (0 <= n[0] < sub.shape[0] and 0 <= n[1] < sub.shape[1]) or not sub[n]:
                continue
            ng = g + ln * float(penalty[n])
            if ng < best.get(n, math.inf):
                best[n] = ng
                came[n] = c
                heapq.heappush(heap, (ng + math.hypot(goal[0] - n[0], goal[1] - n[1]), ng, n))
    return None


def _snap(nav: npt.NDArray[np.bool_], cell: tuple[int, int]) -> tuple[int, int] | None:
    """The navigable cell nearest ``cell`` (within 1.5 m)."""
    i, j = cell
    r = 15
    i0, j0 = max(i - r, 0), max(j - r, 0)
    sub = nav[i0:i + r + 1, j0:j + r + 1]
    idx = np.argwhere(sub)
    if len(idx) == 0:
        return None
    d = np.hypot(idx[:, 0] + i0 - i, idx[:, 1] + j0 - j)
    n = int(np.argmin(d))
    return (int(idx[n, 0] + i0), int(idx[n, 1] + j0))


def _default_waypoints(world: World, nav: npt.NDArray[np.bool_], rng: np.random.Generator) -> list[list[float]]:
    """Far-apart navigable points (farthest-point sampling, ~6 m apart), visited greedily nearest-first."""
    cells = np.argwhere(nav)
    if len(cells) == 0:
        raise DataError(f"world {world.name!r} has no cell a robot can stand on")
    pts = [cells[int(rng.integers(len(cells)))]]
    dmin = np.hypot(*(cells - pts[0]).T)
    while len(pts) < 40 and dmin.max() * world.voxel_size > 6.0:
        pts.append(cells[int(np.argmax(dmin))])
        dmin = np.minimum(dmin, np.hypot(*(cells - pts[-1]).T))
    order = [0]
    left = set(range(1, len(pts)))
    while left:
        last = pts[order[-1]]
        n = min(left, key=lambda q: float(np.hypot(*(pts[q] - last))))
        order.append(n)
        left.remove(n)
    lo = np.asarray(world.lo[:2])
    return [list(((pts[n] + lo + 0.5) * world.voxel_size).tolist()) for n in order]


def trajectory(world: World, *, spacing: float = 0.5, robot_radius: float = 0.3,
               seed: int = 0) -> FloatArray:
    """Poses ``(N, 4)`` ``(x, y, z, yaw)`` every ``spacing`` metres along a collision-free tour of ``world``."""
    if not (spacing > 0 and math.isfinite(spacing)):
        raise DataError(f"spacing must be a positive number of metres, got {spacing!r}")
    clear = clearance_map(world)
    nav = clear >= robot_radius
    vs = world.voxel_size
    lo = np.asarray(world.lo[:2])
    wps = world.meta.get("waypoints") or _default_waypoints(world, nav, np.random.default_rng(seed))
    cells: list[tuple[int, int]] = []
    for wp in wps:
        c = tuple(int(v) for v in (np.floor(np.asarray(wp[:2]) / vs) - lo))
        snapped = _snap(nav, (c[0], c[1]))
        if snapped is not None:
            cells.append(snapped)
    if len(cells) < 2:
        raise DataError(f"world {world.name!r}: fewer than two reachable waypoints")
    # the polyline, leg by leg, as cell-centre points
    poly: list[FloatArray] = [np.asarray(cells[0], dtype=np.float64)]
    a = cells[0]  # where the robot is: legs to unreachable waypoints (behind closed doors) are skipped
    for b in cells[1:]:
        if a == b:
            continue
        n = max(int(math.hypot(b[0] - a[0], b[1] - a[1]) * 2), 2)
        li = np.round(np.linspace(a, b, n + 1)).astype(np.int64)
        if nav[li[:, 0], li[:, 1]].all():
            poly.append(np.asarray(b, dtype=np.float64))
            a = b
            continue
        path = _grid_path(nav, clear, a, b) or _grid_path(nav, clear, a, b, pad=200)
        if path is None:
            continue
        poly.extend(np.asarray(path[1:], dtype=np.float64))
        a = b
    xy = (np.asarray(poly) + lo + 0.5) * vs
    # resample by arc length
    seg = np.hypot(*np.diff(xy, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-9])
    xy = xy[keep]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    if s[-1] < spacing:
        raise DataError(f"world {world.name!r}: tour shorter than one pose spacing")
    t = np.arange(0.0, s[-1] + 1e-9, spacing)
    px, py = np.interp(t, s, xy[:, 0]), np.interp(t, s, xy[:, 1])
    # heading: direction to the next pose (a short look-ahead smooths grid-path staircases)
    ahead = np.interp(np.minimum(t + spacing, s[-1]), s, xy[:, 0]), np.interp(np.minimum(t + spacing, s[-1]), s, xy[:, 1])
    yaw = np.arctan2(ahead[1] - py, ahead[0] - px)
    if len(yaw) > 1:
        yaw[-1] = yaw[-2]
    poses = np.stack([px, py, np.full_like(px, world.floor_z), yaw], axis=1)
    # interpolation between two navigable cells can cut a corner by a hair: nudge such poses to a clear cell
    bad = _clear_at(world, clear, poses[:, :2]) < robot_radius
    for m in np.nonzero(bad)[0]:
        n = int(m)
        c = tuple(int(v) for v in (np.floor(poses[n, :2] / vs) - lo))
        sn = _snap(nav, (c[0], c[1]))
        if sn is not None:
            poses[n, :2] = (np.asarray(sn) + lo + 0.5) * vs
    return poses
