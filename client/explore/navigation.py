"""Where a ground robot may drive, from the map it knows: a 2-D plan grid at the robot's height, shortest
paths on it, and the classic frontier cells a global fallback goes to.

Frames: plan cell ``(a, b)`` of a :class:`NavGrid` is lattice column ``(lo[0] + a, lo[1] + b)``; its centre
is ``((lo + (a, b)) + 0.5) * resolution`` metres in the map frame. Layers are lattice ``iz`` indices.

The rule (:func:`nav_grid`): a cell is *passable* when, in the sensor's own view of the map (never a
prediction),

- a voxel of the column near the sensor's height (:data:`SENSOR_BAND` layers up or down) is observed free
  and none of the body slab (from just above the floor to above the sensor) is observed occupied; a
  column left between two beams of a sparse scan (unknown, with at least 6 of its 8 neighbours seen free)
  counts as seen free,
- no observed-occupied column and no wholly unknown column lies within ``clearance`` metres of the cell
  centre (the footprint stands on space the sensor has seen),
- the floor under it is not observed free two layers deep (a hole, a stairwell).

Predictions never make a cell passable: they guide the choice of goal, only observations clear the way.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt
from scipy import ndimage

from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN

__all__ = ["SENSOR_BAND", "NavGrid", "frontier_cells", "grid_distances", "nav_grid", "trace_path"]

SENSOR_BAND = 3  # layers above and below the sensor's whose observation counts as the sensor's height

B = npt.NDArray[np.bool_]
F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]


@dataclass
class NavGrid:
    """A plan grid (see the module docstring).

    Attributes:
        lo: lattice ``(ix, iy)`` of cell ``(0, 0)``.
        resolution: metres per cell.
        passable: ``(nx, ny)`` bool.
        free_at_sensor: ``(nx, ny)`` bool, seen free near the sensor's height (see the module docstring).
        unknown_at_sensor: ``(nx, ny)`` bool, never observed near the sensor's height.
    """

    lo: tuple[int, int]
    resolution: float
    passable: B
    free_at_sensor: B
    unknown_at_sensor: B

    def cell(self, xy: npt.ArrayLike) -> tuple[int, int]:
        """The cell of map-frame ``(x, y)`` metres (it may lie outside the grid)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1)
        return (int(math.floor(p[0] / self.resolution)) - self.lo[0],
                int(math.floor(p[1] / self.resolution)) - self.lo[1])

    def centre(self, cells: npt.ArrayLike) -> F64:
        """Map-frame ``(N, 2)`` metres of cell centres ``(N, 2)``."""
        c = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
        return (c + np.asarray(self.lo) + 0.5) * self.resolution

    def inside(self, cell: tuple[int, int]) -> bool:
        return 0 <= cell[0] < self.passable.shape[0] and 0 <= cell[1] < self.passable.shape[1]


def nav_grid(slab: U8, lo: tuple[int, int, int], resolution: float, sensor_layer: int, floor_layer: int,
             clearance: float) -> NavGrid:
    """The plan grid of a sensor-view box.

    Args:
        slab: ``[z, x, y]`` ternary box of the map's sensor view whose min corner is lattice ``lo``; its
            layers must reach from under ``floor_layer`` to above ``sensor_layer``.
        lo: lattice ``(ix, iy, iz)`` of ``slab[0, 0, 0]``.
        sensor_layer, floor_layer: lattice ``iz`` of the sensor's voxel and of the floor's top voxel
            (the robot's body spans the layers above the floor up to the top of the slab).
        clearance: metres from a cell centre to the nearest obstacle a passable cell keeps (the robot's
            footprint radius with a margin).
    """
    ks, kf = sensor_layer - lo[2], floor_layer - lo[2]
    if not (0 <= kf < ks < slab.shape[0]):
        raise ValueError(f"the slab's layers {lo[2]}..{lo[2] + slab.shape[0] - 1} must hold the floor "
                         f"({floor_layer}) and the sensor ({sensor_layer})")
    body = slab[kf + 1:]
    band = slab[max(kf + 1, ks - SENSOR_BAND):ks + SENSOR_BAND + 1]
    occupied = (body == OCCUPIED).any(axis=0)
    seen_free = (band == FREE).any(axis=0) & ~occupied
    unknown = ~seen_free & ~(band != UNKNOWN).any(axis=0)
    # a column between two beams of a sparse scan: unknown, but most of its neighbours were seen free
    around = ndimage.convolve(seen_free.astype(np.int8), np.ones((3, 3), dtype=np.int8), mode="constant")
    gap = unknown & (around >= 6)
    seen_free |= gap
    unknown &= ~gap
    dist = ndimage.distance_transform_edt(~(occupied | unknown)) * resolution
    # a hole (a stairwell): the floor layer and the one under it seen free; the floor layer alone is
    # carved now and then by a ray grazing it before its return
    hole = (slab[kf] == FREE) & (slab[kf - 1] == FREE) if kf >= 1 else slab[kf] == FREE
    passable = seen_free & (dist > clearance) & ~hole
    return NavGrid((int(lo[0]), int(lo[1])), float(resolution), np.asarray(passable, dtype=bool), seen_free, unknown)


@numba.njit(cache=True, nogil=True)
def _dijkstra8(passable, si, sj):  # type: ignore[no-untyped-def]
    nx, ny = passable.shape
    dist = np.full((nx, ny), np.inf)
    pred = np.full((nx, ny), -1, dtype=np.int64)
    dist[si, sj] = 0.0
    heap = [(0.0, si * ny + sj)]
    diag = math.sqrt(2.0)
    while len(heap) > 0:
        d, c = heapq.heappop(heap)
        i = c // ny
        j = c % ny
        if d > dist[i, j]:
            continue
        for di in range(-1, 2):
            for dj in range(-1, 2):
                if di == 0 and dj == 0:
                    continue
                a = i + di
                b = j + dj
                if a < 0 or b < 0 or a >= nx or b >= ny or not passable[a, b]:
                    continue
                if di != 0 and dj != 0 and not (passable[i + di, j] and passable[i, j + dj]):
                    continue  # no corner cutting past an obstacle
                nd = d + (diag if di != 0 and dj != 0 else 1.0)
                if nd < dist[a, b]:
                    dist[a, b] = nd
                    pred[a, b] = c
                    heapq.heappush(heap, (nd, a * ny + b))
    return dist, pred


def grid_distances(grid: NavGrid, start: tuple[int, int]) -> tuple[F64, npt.NDArray[np.int64]]:
    """Shortest 8-connected path lengths (metres) from ``start`` over passable cells, and each cell's
    predecessor (flat index ``a * ny + b``, -1 for the start and unreached cells). The start counts as
    passable (the robot stands where it stands)."""
    passable = grid.passable.copy()
    if not grid.inside(start):
        raise ValueError(f"start cell {start} lies outside the plan grid {passable.shape}")
    passable[start] = True
    dist, pred = _dijkstra8(passable, int(start[0]), int(start[1]))
    return dist * grid.resolution, pred


def trace_path(pred: npt.NDArray[np.int64], goal: tuple[int, int]) -> npt.NDArray[np.int64]:
    """Cells ``(N, 2)`` from the start to ``goal`` along ``pred`` (empty when ``goal`` was not reached)."""
    ny = pred.shape[1]
    cells = [goal]
    c = int(pred[goal])
    if c < 0:
        return np.zeros((0, 2), dtype=np.int64)
    while c >= 0:
        cells.append((c // ny, c % ny))
        c = int(pred[c // ny, c % ny])
    return np.asarray(cells[::-1], dtype=np.int64)


def frontier_cells(grid: NavGrid, blocked_unknown: B | None = None) -> B:
    """Classic frontier cells at the sensor's height: observed free with an unknown 4-neighbour.

    ``blocked_unknown``: ``(nx, ny)`` bool, unknown cells that do not count (e.g. predicted walls): a
    free cell whose only unknown neighbours are blocked is no frontier.
    """
    unknown = grid.unknown_at_sensor if blocked_unknown is None else grid.unknown_at_sensor & ~blocked_unknown
    near = np.zeros_like(unknown)
    near[1:] |= unknown[:-1]
    near[:-1] |= unknown[1:]
    near[:, 1:] |= unknown[:, :-1]
    near[:, :-1] |= unknown[:, 1:]
    return grid.free_at_sensor & near
