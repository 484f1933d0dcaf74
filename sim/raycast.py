"""Exact voxel ray traversal (Amanatides & Woo, 1987) against a world's chunk store, in numba.

Units: everything here is in voxel units in the world's *local* lattice (global index minus
``world.lo``); :func:`cast` converts from and to metres in the map frame. Voxel ``v`` spans ``[v, v + 1)``.
The traversal visits every voxel a ray passes through, in order, so the first occupied one is the exact
first hit; the returned distance is where the ray enters that voxel.
"""

from __future__ import annotations

import numba
import numpy as np
import numpy.typing as npt

from occdiff.sim.world import CHUNK, World

__all__ = ["cast", "cast_local"]

_SHIFT = 4  # log2(CHUNK)
_MASK = CHUNK - 1
assert 1 << _SHIFT == CHUNK


@numba.njit(cache=True, inline="always")
def _axis_init(o: float, d: float, t0: float, size: int) -> tuple[int, int, float, float]:
    """Start voxel, step, first boundary crossing and crossing interval along one axis."""
    p = o + d * t0
    v = int(np.floor(p))
    # entering through a face at t0 > 0 going down: the voxel below that face
    if t0 > 0.0 and d < 0.0 and p == np.floor(p):
        v -= 1
    v = min(max(v, 0), size - 1)
    if d > 0.0:
        return v, 1, (v + 1 - o) / d, 1.0 / d
    if d < 0.0:
        return v, -1, (v - o) / d, -1.0 / d
    return v, 0, np.inf, np.inf


@numba.njit(cache=True)
def cast_local(index: np.ndarray, pool: np.ndarray, shape: np.ndarray, origin: np.ndarray, dirs: np.ndarray,
               max_t: float) -> np.ndarray:
    """``(N, 2)``: per ray, the distance (voxel units) where it enters its first occupied voxel, and where it
    reaches that voxel's mid-plane (half a voxel past the entered face, at most 1.5 voxel units along the
    ray); ``inf`` if nothing is hit within ``max_t``.

    ``origin`` (3,) float64 local voxel units; ``dirs`` (N, 3) float64 unit vectors; ``shape`` (3,) int64.
    A ray starting inside an occupied voxel hits at 0.
    """
    n = dirs.shape[0]
    out = np.full((n, 2), np.inf)
    si, sj, sk = shape[0], shape[1], shape[2]
    for r in range(n):
        o = origin
        d = dirs[r]
        # clip the ray to the world box [0, shape]
        t0 = 0.0
        t1 = max_t
        ok = True
        for a in range(3):
            s = float(shape[a])
            if d[a] == 0.0:
                if o[a] < 0.0 or o[a] >= s:
                    ok = False
            else:
                ta = (0.0 - o[a]) / d[a]
                tb = (s - o[a]) / d[a]
                if ta > tb:
                    ta, tb = tb, ta
                t0 = max(t0, ta)
                t1 = min(t1, tb)
        if not ok or t0 > t1:
            continue
        i, si_, tmx, tdx = _axis_init(o[0], d[0], t0, si)
        j, sj_, tmy, tdy = _axis_init(o[1], d[1], t0, sj)
        k, sk_, tmz, tdz = _axis_init(o[2], d[2], t0, sk)
        t = t0
        ax = 0  # the axis whose face the ray last crossed
        if t0 > 0.0:
            for a in range(3):
                if d[a] != 0.0 and (((0.0 - o[a]) / d[a] == t0) or ((float(shape[a]) - o[a]) / d[a] == t0)):
                    ax = a
        # the chunk row is looked up only when the ray crosses into another chunk
        ci, cj, ck = -1, -1, -1
        row = -1
        while True:
            if (i >> _SHIFT) != ci or (j >> _SHIFT) != cj or (k >> _SHIFT) != ck:
                ci, cj, ck = i >> _SHIFT, j >> _SHIFT, k >> _SHIFT
                row = index[ci, cj, ck]
            if row >= 0 and pool[row, i & _MASK, j & _MASK, k & _MASK] != 0:
                out[r, 0] = t
                # depth to the hit voxel's mid-plane across the entered face (at most 1.5 voxels along a
                # grazing ray, which runs on inside the same surface)
                half = 0.5 / abs(d[ax]) if d[ax] != 0.0 else np.inf
                out[r, 1] = t + min(half, 1.5)
                break
            if tmx < tmy and tmx < tmz:
                t = tmx
                ax = 0
                tmx += tdx
                i += si_
            elif tmy < tmz:
                t = tmy
                ax = 1
                tmy += tdy
                j += sj_
            else:
                t = tmz
                ax = 2
                tmz += tdz
                k += sk_
            if i < 0 or i >= si or j < 0 or j >= sj or k < 0 or k >= sk or t > t1:
                break  # the ray left the world box, or ran past max_t
    return out


def cast(world: World, origin: npt.ArrayLike, dirs: npt.ArrayLike, max_range: float) -> npt.NDArray[np.float64]:
    """``(N, 2)`` metres: entry and mid-voxel range of each ray's first hit (see :func:`cast_local`), from
    ``origin`` (3,) metres, map frame, along unit ``dirs`` (N, 3); ``inf`` where nothing is hit within
    ``max_range`` metres."""
    vs = world.voxel_size
    o = np.asarray(origin, dtype=np.float64) / vs - np.asarray(world.lo, dtype=np.float64)
    d = np.ascontiguousarray(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
    shape = np.asarray(world.hi, dtype=np.int64) - np.asarray(world.lo, dtype=np.int64)
    t = cast_local(world.index, world.pool, shape, o, d, float(max_range) / vs)
    out: npt.NDArray[np.float64] = np.asarray(t, dtype=np.float64) * vs
    return out
