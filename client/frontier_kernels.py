"""Numba kernels of the frontier search (imported lazily by :mod:`occdiff.client.frontiers`).

All coordinates here are continuous voxel units of the block: voxel ``(x, y, z)`` of a block
``[z, x, y]`` spans ``[x, x + 1) x [y, y + 1) x [z, z + 1)``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["dijkstra_dense", "edges_clear", "volumetric_counts", "volumetric_weighted"]

_UNKNOWN = 0
_FREE = 1
_OCCUPIED = 2


@numba.njit(cache=True, inline="always")
def _cell_ok(passable, cx, cy):  # type: ignore[no-untyped-def]
    return 0 <= cx < passable.shape[0] and 0 <= cy < passable.shape[1] and passable[cx, cy]


@numba.njit(cache=True, nogil=True)
def edges_clear(passable, xy, pairs):  # type: ignore[no-untyped-def]
    """For each vertex pair ``(i, j)`` of ``pairs`` (E, 2): is every cell the straight segment between
    ``xy[i]`` and ``xy[j]`` (continuous cell units, (V, 2)) passes through passable? An exact 2D
    traversal; where the segment crosses a cell corner both side cells must be passable too."""
    out = np.zeros(pairs.shape[0], dtype=np.bool_)
    for e in range(pairs.shape[0]):
        x0 = xy[pairs[e, 0], 0]
        y0 = xy[pairs[e, 0], 1]
        x1 = xy[pairs[e, 1], 0]
        y1 = xy[pairs[e, 1], 1]
        cx = int(math.floor(x0))
        cy = int(math.floor(y0))
        ex = int(math.floor(x1))
        ey = int(math.floor(y1))
        dx = x1 - x0
        dy = y1 - y0
        sx = 1 if dx > 0 else (-1 if dx < 0 else 0)
        sy = 1 if dy > 0 else (-1 if dy < 0 else 0)
        tx = ((cx + (sx > 0)) - x0) / dx if sx != 0 else np.inf
        ty = ((cy + (sy > 0)) - y0) / dy if sy != 0 else np.inf
        ddx = abs(1.0 / dx) if sx != 0 else np.inf
        ddy = abs(1.0 / dy) if sy != 0 else np.inf
        ok = _cell_ok(passable, cx, cy)
        budget = abs(ex - cx) + abs(ey - cy) + 2
        while ok and (cx != ex or cy != ey) and budget > 0:
            budget -= 1
            if tx < ty - 1e-9:
                cx += sx
                tx += ddx
            elif ty < tx - 1e-9:
                cy += sy
                ty += ddy
            else:  # through a corner: both side cells count
                ok = _cell_ok(passable, cx + sx, cy) and _cell_ok(passable, cx, cy + sy)
                cx += sx
                cy += sy
                tx += ddx
                ty += ddy
            ok = ok and _cell_ok(passable, cx, cy)
        out[e] = ok
    return out


@numba.njit(cache=True, nogil=True)
def dijkstra_dense(weights, root):  # type: ignore[no-untyped-def]
    """Shortest path lengths and predecessors from ``root`` over a dense (V, V) weight matrix
    (``inf`` = no edge). O(V^2), which is the fastest choice at a few hundred vertices."""
    n = weights.shape[0]
    dist = np.full(n, np.inf)
    pred = np.full(n, -1, dtype=np.int64)
    done = np.zeros(n, dtype=np.bool_)
    dist[root] = 0.0
    for _ in range(n):
        u = -1
        best = np.inf
        for v in range(n):
            if not done[v] and dist[v] < best:
                best = dist[v]
                u = v
        if u < 0:
            break
        done[u] = True
        for v in range(n):
            w = weights[u, v]
            if w < np.inf and best + w < dist[v]:
                dist[v] = best + w
                pred[v] = u
    return dist, pred


@numba.njit(cache=True, nogil=True)
def volumetric_counts(block, origins, dirs, max_t):  # type: ignore[no-untyped-def]
    """Unknown, free and occupied voxels seen from each origin (continuous voxel units ``(V, 3)``
    as ``(x, y, z)``) along unit ``dirs`` (R, 3), each voxel counted once per origin. A ray stops
    after the first occupied voxel, at ``max_t`` voxels, or when it leaves the block. Returns (V, 3)."""
    weights = np.zeros((1, 1, 1), dtype=np.float32)
    return _volumetric(block, weights, False, origins, dirs, max_t)[0]


@numba.njit(cache=True, nogil=True)
def volumetric_weighted(block, weights, origins, dirs, max_t):  # type: ignore[no-untyped-def]
    """As :func:`volumetric_counts`, and the sum of ``weights`` (float32, the block's shape) over the
    unknown voxels each origin sees: ``(counts (V, 3), unknown_sum (V,))``."""
    return _volumetric(block, weights, True, origins, dirs, max_t)


@numba.njit(cache=True, nogil=True)
def _volumetric(block, weights, weighted, origins, dirs, max_t):  # type: ignore[no-untyped-def]
    nz, nx, ny = block.shape
    seen = np.full(block.shape, -1, dtype=np.int16)  # vertex ids < 32767 (max_vertices is checked)
    out = np.zeros((origins.shape[0], 3), dtype=np.int64)
    wsum = np.zeros(origins.shape[0], dtype=np.float64)
    for v in range(origins.shape[0]):
        ox = origins[v, 0]
        oy = origins[v, 1]
        oz = origins[v, 2]
        for r in range(dirs.shape[0]):
            dx = dirs[r, 0]
            dy = dirs[r, 1]
            dz = dirs[r, 2]
            ix = int(math.floor(ox))
            iy = int(math.floor(oy))
            iz = int(math.floor(oz))
            sx = 1 if dx > 0 else (-1 if dx < 0 else 0)
            sy = 1 if dy > 0 else (-1 if dy < 0 else 0)
            sz = 1 if dz > 0 else (-1 if dz < 0 else 0)
            tx = ((ix + (sx > 0)) - ox) / dx if sx != 0 else np.inf
            ty = ((iy + (sy > 0)) - oy) / dy if sy != 0 else np.inf
            tz = ((iz + (sz > 0)) - oz) / dz if sz != 0 else np.inf
            ddx = abs(1.0 / dx) if sx != 0 else np.inf
            ddy = abs(1.0 / dy) if sy != 0 else np.inf
            ddz = abs(1.0 / dz) if sz != 0 else np.inf
            t = 0.0
            while t <= max_t:
                if ix < 0 or iy < 0 or iz < 0 or ix >= nx or iy >= ny or iz >= nz:
                    break
                state = block[iz, ix, iy]
                if seen[iz, ix, iy] != v:
                    seen[iz, ix, iy] = v
                    out[v, state] += 1
                    if weighted and state == _UNKNOWN:
                        wsum[v] += weights[iz, ix, iy]
                if state == _OCCUPIED:
                    break
                if tx < ty and tx < tz:
                    t = tx
                    tx += ddx
                    ix += sx
                elif ty < tz:
                    t = ty
                    ty += ddy
                    iy += sy
                else:
                    t = tz
                    tz += ddz
                    iz += sz
    return out, wsum
