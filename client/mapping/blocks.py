"""Numba kernels over axis-aligned voxel boxes of the chunk store: cutting ternary cubes and merging
predicted cubes (PMM, OSMM). Imported lazily by the map (it imports numba).

Boxes are given by their lattice min corner ``lo = (ix, iy, iz)`` and arrays indexed ``[z, x, y]``
(the cube contract). Inner loops run along y inside one chunk, where pool indices are contiguous.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["VIEW_MERGED", "VIEW_SENSOR", "cut_ternary", "merge_osmm_kernel", "merge_pmm_increment_kernel",
           "merge_pmm_kernel"]

VIEW_SENSOR = 0
VIEW_MERGED = 1
_OBSERVED = np.uint8(1)
_PREDICTED = np.uint8(2)
_OSMM = np.uint8(4)
_NOT_OSMM = np.uint8(255 - 4)
_FREE = np.uint8(1)
_OCCUPIED = np.uint8(2)


@numba.njit(cache=True, inline="always")
def _chunk_id(table, tlo, ix, iy, iz):  # type: ignore[no-untyped-def]
    cx = (ix >> 4) - tlo[0]
    cy = (iy >> 4) - tlo[1]
    cz = (iz >> 4) - tlo[2]
    if cx < 0 or cy < 0 or cz < 0 or cx >= table.shape[0] or cy >= table.shape[1] or cz >= table.shape[2]:
        return np.int64(-1)
    return np.int64(table[cx, cy, cz])


@numba.njit(cache=True, nogil=True)
def cut_ternary(table, tlo, sensor, merged, flags, lo, view, threshold, out):  # type: ignore[no-untyped-def]
    """Fill ``out`` (nz, nx, ny) uint8 with the ternary state of the box at ``lo``.

    ``view`` VIEW_SENSOR: observed voxels by their sensor log-odds, the rest unknown.
    VIEW_MERGED: observed voxels by their merged log-odds; unobserved ones in the OSMM layer occupied;
    unobserved ones a PMM merge touched by their merged log-odds; the rest unknown.
    """
    nz, nx, ny = out.shape
    for z in range(nz):
        iz = lo[2] + z
        for x in range(nx):
            ix = lo[0] + x
            y = 0
            while y < ny:
                iy = lo[1] + y
                run = min(16 - (iy & 15), ny - y)
                cid = _chunk_id(table, tlo, ix, iy, iz)
                if cid < 0:
                    for k in range(run):
                        out[z, x, y + k] = 0
                else:
                    base = cid * 4096 + (((iz & 15) << 8) | ((ix & 15) << 4) | (iy & 15))
                    for k in range(run):
                        f = base + k
                        fl = flags[f]
                        v = np.uint8(0)
                        if view == VIEW_SENSOR:
                            if fl & _OBSERVED:
                                v = _OCCUPIED if sensor[f] >= threshold else _FREE
                        else:
                            if fl & _OBSERVED:
                                v = _OCCUPIED if merged[f] >= threshold else _FREE
                            elif fl & _OSMM:
                                v = _OCCUPIED
                            elif fl & _PREDICTED:
                                v = _OCCUPIED if merged[f] >= threshold else _FREE
                        out[z, x, y + k] = v
                y += run


@numba.njit(cache=True, nogil=True)
def merge_pmm_kernel(table, tlo, merged, flags, lo, predicted, inc_occupied, inc_free, lmin, lmax):  # type: ignore[no-untyped-def]
    """Eq. 2, prediction branch, for every unobserved voxel of the box; returns how many were updated.

    ``predicted`` (S, nz, nx, ny) bool, applied sample after sample, each a clamped log-odds update.
    Every chunk of the box must exist.
    """
    ns, nz, nx, ny = predicted.shape
    count = 0
    for z in range(nz):
        iz = lo[2] + z
        for x in range(nx):
            ix = lo[0] + x
            y = 0
            while y < ny:
                iy = lo[1] + y
                run = min(16 - (iy & 15), ny - y)
                cid = _chunk_id(table, tlo, ix, iy, iz)
                base = cid * 4096 + (((iz & 15) << 8) | ((ix & 15) << 4) | (iy & 15))
                for k in range(run):
                    f = base + k
                    if flags[f] & _OBSERVED:
                        continue
                    v = merged[f]
                    for s in range(ns):
                        v = v + (inc_occupied if predicted[s, z, x, y + k] else inc_free)
                        if v < lmin:
                            v = lmin
                        elif v > lmax:
                            v = lmax
                    merged[f] = v
                    flags[f] |= _PREDICTED
                    count += 1
                y += run
    return count


@numba.njit(cache=True, nogil=True)
def merge_pmm_increment_kernel(table, tlo, merged, flags, lo, increment, lmin, lmax):  # type: ignore[no-untyped-def]
    """Eq. 2, prediction branch, with a per-voxel ``P(m | d)``: one clamped log-odds update of every
    unobserved voxel of the box by ``increment`` (nz, nx, ny) float32; returns how many were updated.
    Every chunk of the box must exist.
    """
    nz, nx, ny = increment.shape
    count = 0
    for z in range(nz):
        iz = lo[2] + z
        for x in range(nx):
            ix = lo[0] + x
            y = 0
            while y < ny:
                iy = lo[1] + y
                run = min(16 - (iy & 15), ny - y)
                cid = _chunk_id(table, tlo, ix, iy, iz)
                base = cid * 4096 + (((iz & 15) << 8) | ((ix & 15) << 4) | (iy & 15))
                for k in range(run):
                    f = base + k
                    if flags[f] & _OBSERVED:
                        continue
                    v = merged[f] + increment[z, x, y + k]
                    if v < lmin:
                        v = lmin
                    elif v > lmax:
                        v = lmax
                    merged[f] = v
                    flags[f] |= _PREDICTED
                    count += 1
                y += run
    return count


@numba.njit(cache=True, nogil=True)
def merge_osmm_kernel(table, tlo, flags, lo, predicted):  # type: ignore[no-untyped-def]
    """Populate the one-shot layer from one predicted cube: every unobserved voxel of the box joins the
    layer where ``predicted`` (nz, nx, ny) bool calls it occupied and leaves it where it calls it free;
    voxels outside the box keep what earlier predictions gave them. Returns how many voxels of the box
    are in the layer now. Every chunk of the box must exist.
    """
    nz, nx, ny = predicted.shape
    n = 0
    for z in range(nz):
        iz = lo[2] + z
        for x in range(nx):
            ix = lo[0] + x
            y = 0
            while y < ny:
                iy = lo[1] + y
                run = min(16 - (iy & 15), ny - y)
                cid = _chunk_id(table, tlo, ix, iy, iz)
                base = cid * 4096 + (((iz & 15) << 8) | ((ix & 15) << 4) | (iy & 15))
                for k in range(run):
                    f = base + k
                    if flags[f] & _OBSERVED:
                        continue
                    if predicted[z, x, y + k]:
                        flags[f] |= _OSMM
                        n += 1
                    else:
                        flags[f] &= _NOT_OSMM
                y += run
    return n
