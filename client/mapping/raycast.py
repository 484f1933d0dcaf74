"""Scan insertion: OctoMap's ``insertPointCloud`` as a numba kernel over the chunk store.

This module imports numba at import time; the map imports it lazily, on the first scan, so that
``import occdiff.client`` stays light. Kernels are compiled with ``cache=True``.

Semantics, those of OctoMap 1.10 (``computeUpdate`` + ``computeRayKeys``), including its float32
arithmetic (points and origin are float32 ``point3d``; the traversal's ``tMax``/``tDelta`` are double):

1. For every point within ``max_range`` of the origin (or every point when ``max_range < 0``) the
   voxel holding it gets one *hit* update, however many points fall in it.
2. Every voxel a beam passes through before its end voxel gets one *miss* update, unless it got a
   hit in step 1 ("prefer occupied cells over free ones"), however many beams cross it. A beam longer
   than ``max_range`` is cut to ``origin + direction * max_range`` and leaves no hit. The origin's
   voxel is free space unless a beam ends in it.
3. An update adds the log-odds and clamps; the merged layer gets the same update from its own value.

OctoMap builds two key sets per scan; here a per-voxel byte ``stamp`` equal to the scan's counter
says "already updated in this scan", which is the same thing without hashing.

The kernel can stop early when the chunk table or the pools must grow (numba cannot reallocate the
caller's arrays); it saves its place in ``progress`` and the caller grows the store and calls again.
Restarting a beam is harmless: the voxels it already updated carry this scan's stamp.

Performance note: the per-voxel work is written out inside the one kernel on purpose. Moving it
into a helper that takes the arrays (even ``inline="always"``) made numba reference-count every
array on every call, which cost ten times the traversal itself.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["DONE", "NEED_CHUNKS", "NEED_TABLE", "insert_scan_kernel"]

DONE = 0
NEED_TABLE = 1
NEED_CHUNKS = 2
_OBSERVED = np.uint8(1)
_DBL_MAX = 1.7976931348623157e308


@numba.njit(cache=True)
def _new_chunk(table, n_chunks, chunk_coords, cx, cy, cz, tlo):  # type: ignore[no-untyped-def]
    """Create the chunk at table cell ``(cx, cy, cz)``; its id, or ``-NEED_CHUNKS`` if the pools are full."""
    cid = n_chunks[0]
    if cid >= chunk_coords.shape[0]:
        return np.int64(-NEED_CHUNKS)
    table[cx, cy, cz] = cid
    chunk_coords[cid, 0] = cx + tlo[0]
    chunk_coords[cid, 1] = cy + tlo[1]
    chunk_coords[cid, 2] = cz + tlo[2]
    n_chunks[0] = cid + 1
    return np.int64(cid)


@numba.njit(cache=True, inline="always")
def _clamped(v, upd, lmin, lmax):  # type: ignore[no-untyped-def]
    # OctoMap's updateNode: no-op at a bound in the update's direction, else add and clamp
    if (upd >= 0 and v >= lmax) or (upd <= 0 and v <= lmin):
        return v
    v = v + upd
    if v < lmin:
        return lmin
    if v > lmax:
        return lmax
    return v


@numba.njit(cache=True, inline="always")
def _key(rf, c):  # type: ignore[no-untyped-def]
    # OctoMap's coordToKey minus tree_max_val: floor(resolution_factor * double(float coordinate))
    return np.int64(math.floor(rf * np.float64(c)))


@numba.njit(cache=True, inline="always")
def _axis_setup(k, o, d, res):  # type: ignore[no-untyped-def]
    """Step, tMax, tDelta of one axis, exactly as computeRayKeys computes them."""
    if d > 0.0:
        s = 1
    elif d < 0.0:
        s = -1
    else:
        return 0, _DBL_MAX, _DBL_MAX
    border = (np.float64(k) + 0.5) * res + np.float64(np.float32(s * res * 0.5))
    return s, (border - np.float64(o)) / np.float64(d), res / abs(np.float64(d))


@numba.njit(cache=True, nogil=True)
def insert_scan_kernel(points, origin, max_range, res, rf, table, tlo, n_chunks, chunk_coords, sensor, merged,  # type: ignore[no-untyped-def]
                       flags, stamp, cur, hit, miss, lmin, lmax, progress):
    """Insert one scan. ``points`` (N, 3) float32 and ``origin`` (3,) float32, metres, map frame.

    ``max_range`` metres (< 0: unlimited); ``res`` the voxel size and ``rf = 1 / res``; ``hit``,
    ``miss``, ``lmin``, ``lmax`` float32 log-odds. ``progress`` int64 (8,): in: ``[0]`` phase (0 hits,
    1 beams) and ``[1]`` index to resume at; out: ``[2]`` status (DONE / NEED_TABLE / NEED_CHUNKS),
    ``[3:6]`` the chunk that was missing, ``[6]`` hit updates, ``[7]`` miss updates so far.
    """
    n = points.shape[0]
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    okx = _key(rf, ox)
    oky = _key(rf, oy)
    okz = _key(rf, oz)
    limited = max_range >= 0.0
    mr32 = np.float32(max_range)
    ntx, nty, ntz = table.shape
    tx0, ty0, tz0 = tlo[0], tlo[1], tlo[2]
    start = progress[1]
    n_hit = 0
    n_miss = 0
    lcx = lcy = lcz = np.int64(-1 << 40)  # no chunk cached yet
    base = np.int64(0)
    if progress[0] == 0:
        for i in range(start, n):
            px = points[i, 0]
            py = points[i, 1]
            pz = points[i, 2]
            if limited:
                dx = px - ox
                dy = py - oy
                dz = pz - oz
                if math.sqrt(np.float64(dx * dx + dy * dy + dz * dz)) > max_range:
                    continue
            kx = _key(rf, px)
            ky = _key(rf, py)
            kz = _key(rf, pz)
            # ---- voxel slot (see the module note); the last chunk is cached
            cx = (kx >> 4) - tx0
            cy = (ky >> 4) - ty0
            cz = (kz >> 4) - tz0
            if cx != lcx or cy != lcy or cz != lcz:
                status = DONE
                cid = np.int64(-1)
                if cx < 0 or cy < 0 or cz < 0 or cx >= ntx or cy >= nty or cz >= ntz:
                    status = NEED_TABLE
                else:
                    cid = np.int64(table[cx, cy, cz])
                    if cid < 0:
                        cid = _new_chunk(table, n_chunks, chunk_coords, cx, cy, cz, tlo)
                        if cid < 0:
                            status = NEED_CHUNKS
                if status != DONE:
                    progress[0] = 0
                    progress[1] = i
                    progress[2] = status
                    progress[3] = kx >> 4
                    progress[4] = ky >> 4
                    progress[5] = kz >> 4
                    progress[6] += n_hit
                    progress[7] += n_miss
                    return
                lcx, lcy, lcz = cx, cy, cz
                base = cid * 4096
            f = base + (((kz & 15) << 8) | ((kx & 15) << 4) | (ky & 15))
            # ---- hit update
            if stamp[f] != cur:
                stamp[f] = cur
                sensor[f] = _clamped(sensor[f], hit, lmin, lmax)
                merged[f] = _clamped(merged[f], hit, lmin, lmax)
                flags[f] |= _OBSERVED
                n_hit += 1
        start = 0
    for i in range(start, n):
        ex = points[i, 0]
        ey = points[i, 1]
        ez = points[i, 2]
        if limited:
            dx = ex - ox
            dy = ey - oy
            dz = ez - oz
            norm = math.sqrt(np.float64(dx * dx + dy * dy + dz * dz))
            if norm > max_range:
                # OctoMap: (p - origin).normalized(), then origin + direction * (float) maxrange
                ln = np.float32(norm)
                ex = ox + (dx / ln) * mr32
                ey = oy + (dy / ln) * mr32
                ez = oz + (dz / ln) * mr32
        ekx = _key(rf, ex)
        eky = _key(rf, ey)
        ekz = _key(rf, ez)
        if okx == ekx and oky == eky and okz == ekz:
            continue  # same cell: no free space (the hit, if any, was done above)
        dx = ex - ox
        dy = ey - oy
        dz = ez - oz
        length = np.float32(math.sqrt(np.float64(dx * dx + dy * dy + dz * dz)))
        if length == 0:
            # the cells differ but the squared float32 difference underflows (a subnormal coordinate
            # next to 0): OctoMap's direction is then +-inf along that axis, so its ray frees the
            # origin's cell and steps into the end's; the largest component as the length does the same
            length = max(abs(dx), max(abs(dy), abs(dz)))
        length64 = np.float64(length)
        sx, tmx, tdx = _axis_setup(okx, ox, dx / length, res)
        sy, tmy, tdy = _axis_setup(oky, oy, dy / length, res)
        sz, tmz, tdz = _axis_setup(okz, oz, dz / length, res)
        kx, ky, kz = okx, oky, okz
        # flat-index steps along x, y, z inside a chunk, and the local coordinate that means "entered
        # a new chunk" after a step (0 going up, 15 going down)
        fx, fy, fz = sx * 16, sy, sz * 256
        wx = 0 if sx > 0 else 15
        wy = 0 if sy > 0 else 15
        wz = 0 if sz > 0 else 15
        # a beam visits at most |dk|_1 + 1 voxels; the budget only guards against looping forever
        budget = abs(ekx - okx) + abs(eky - oky) + abs(ekz - okz) + 8
        lookup = True  # the origin's voxel (the beam's first free cell) needs a table lookup
        f = np.int64(0)
        while budget > 0:
            budget -= 1
            if lookup:
                # ---- voxel slot (see the module note); the last chunk is cached
                lookup = False
                cx = (kx >> 4) - tx0
                cy = (ky >> 4) - ty0
                cz = (kz >> 4) - tz0
                if cx != lcx or cy != lcy or cz != lcz:
                    status = DONE
                    cid = np.int64(-1)
                    if cx < 0 or cy < 0 or cz < 0 or cx >= ntx or cy >= nty or cz >= ntz:
                        status = NEED_TABLE
                    else:
                        cid = np.int64(table[cx, cy, cz])
                        if cid < 0:
                            cid = _new_chunk(table, n_chunks, chunk_coords, cx, cy, cz, tlo)
                            if cid < 0:
                                status = NEED_CHUNKS
                    if status != DONE:
                        progress[0] = 1
                        progress[1] = i
                        progress[2] = status
                        progress[3] = kx >> 4
                        progress[4] = ky >> 4
                        progress[5] = kz >> 4
                        progress[6] += n_hit
                        progress[7] += n_miss
                        return
                    lcx, lcy, lcz = cx, cy, cz
                    base = cid * 4096
                f = base + (((kz & 15) << 8) | ((kx & 15) << 4) | (ky & 15))
            # ---- miss update
            if stamp[f] != cur:
                stamp[f] = cur
                sensor[f] = _clamped(sensor[f], miss, lmin, lmax)
                merged[f] = _clamped(merged[f], miss, lmin, lmax)
                flags[f] |= _OBSERVED
                n_miss += 1
            # ---- next voxel, as computeRayKeys steps
            if tmx < tmy:
                dim = 0 if tmx < tmz else 2
            else:
                dim = 1 if tmy < tmz else 2
            if dim == 0:
                kx += sx
                tmx += tdx
                if (kx & 15) == wx:
                    lookup = True
                else:
                    f += fx
            elif dim == 1:
                ky += sy
                tmy += tdy
                if (ky & 15) == wy:
                    lookup = True
                else:
                    f += fy
            else:
                kz += sz
                tmz += tdz
                if (kz & 15) == wz:
                    lookup = True
                else:
                    f += fz
            if kx == ekx and ky == eky and kz == ekz:
                break
            if min(min(tmx, tmy), tmz) > length64:
                break
    progress[6] += n_hit
    progress[7] += n_miss
    progress[0] = 2
    progress[2] = DONE
