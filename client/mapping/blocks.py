"""Numba kernels over axis-aligned voxel boxes of the chunk store: cutting ternary cubes and merging
predicted cubes (PMM, OSMM). Imported lazily by the map (it imports numba).

Boxes are given by their lattice min corner ``lo = (ix, iy, iz)`` and arrays indexed ``[z, x, y]``
(the cube contract). Inner loops run along y inside one chunk, where pool indices are contiguous: each
kernel first lists the box's runs (``_box_runs``; the merges only those of never-observed voxels,
``_unobserved_runs``), a small table, then walks them (no slower than one loop nest, ``occdiff bench map``).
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
def _box_runs(table, tlo, lo, nz, nx, ny):  # type: ignore[no-untyped-def]
    """The box of shape ``(nz, nx, ny)`` at ``lo`` as runs along y inside one chunk, an int64 array
    ``(runs, 5)`` of rows ``(z, x, y, run, base)``: the box's voxels ``[z, x, y:y + run]`` lie at pool
    indices ``base .. base + run - 1`` (``base`` -1: their chunk does not exist).
    """
    out = np.empty((nz * nx * ((ny + 30) // 16), 5), dtype=np.int64)  # a row of ny voxels spans at most that many chunks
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
                out[n, 0] = z
                out[n, 1] = x
                out[n, 2] = y
                out[n, 3] = run
                out[n, 4] = -1 if cid < 0 else cid * 4096 + (((iz & 15) << 8) | ((ix & 15) << 4) | (iy & 15))
                n += 1
                y += run
    return out[:n]


@numba.njit(cache=True, nogil=True)
def _unobserved_runs(table, tlo, flags, lo, nz, nx, ny):  # type: ignore[no-untyped-def]
    """Rows ``(z, x, y, run, base)`` as :func:`_box_runs`, of the box's never-observed voxels only (the
    voxels a merge may change). Every chunk of the box must exist.
    """
    runs = _box_runs(table, tlo, lo, nz, nx, ny)
    out = np.empty(((nz * nx * ny + runs.shape[0]) // 2 + 1, 5), dtype=np.int64)  # a run of L: (L + 1) // 2 at most
    n = 0
    for r in range(runs.shape[0]):
        run, base = runs[r, 3], runs[r, 4]
        k = 0
        while k < run:
            if flags[base + k] & _OBSERVED:
                k += 1
                continue
            j = k + 1
            while j < run and not flags[base + j] & _OBSERVED:
                j += 1
            out[n, 0] = runs[r, 0]
            out[n, 1] = runs[r, 1]
            out[n, 2] = runs[r, 2] + k
            out[n, 3] = j - k
            out[n, 4] = base + k
            n += 1
            k = j
    return out[:n]


@numba.njit(cache=True, inline="always")
def _clip(v, lmin, lmax):  # type: ignore[no-untyped-def]
    if v < lmin:
        return lmin
    if v > lmax:
        return lmax
    return v


@numba.njit(cache=True, nogil=True)
def cut_ternary(table, tlo, sensor, merged, flags, lo, view, threshold, out):  # type: ignore[no-untyped-def]
    """Fill ``out`` (nz, nx, ny) uint8 with the ternary state of the box at ``lo``.

    ``view`` VIEW_SENSOR: observed voxels by their sensor log-odds, the rest unknown.
    VIEW_MERGED: observed voxels by their merged log-odds; unobserved ones in the OSMM layer occupied;
    unobserved ones a PMM merge touched by their merged log-odds; the rest unknown.
    """
    nz, nx, ny = out.shape
    runs = _box_runs(table, tlo, lo, nz, nx, ny)
    for r in range(runs.shape[0]):
        z, x, y, run, base = runs[r, 0], runs[r, 1], runs[r, 2], runs[r, 3], runs[r, 4]
        if base < 0:
            for k in range(run):
                out[z, x, y + k] = 0
            continue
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


@numba.njit(cache=True, nogil=True)
def merge_pmm_kernel(table, tlo, merged, flags, lo, predicted, inc_occupied, inc_free, lmin, lmax):  # type: ignore[no-untyped-def]
    """Eq. 2, prediction branch, for every unobserved voxel of the box; returns how many were updated.

    ``predicted`` (S, nz, nx, ny) bool, applied sample after sample, each a clamped log-odds update.
    Every chunk of the box must exist.
    """
    ns, nz, nx, ny = predicted.shape
    runs = _unobserved_runs(table, tlo, flags, lo, nz, nx, ny)
    for r in range(runs.shape[0]):
        z, x, y, run, base = runs[r, 0], runs[r, 1], runs[r, 2], runs[r, 3], runs[r, 4]
        for k in range(run):
            v = merged[base + k]
            for s in range(ns):
                v = _clip(v + (inc_occupied if predicted[s, z, x, y + k] else inc_free), lmin, lmax)
            merged[base + k] = v
            flags[base + k] |= _PREDICTED
    return runs[:, 3].sum()


@numba.njit(cache=True, nogil=True)
def merge_pmm_increment_kernel(table, tlo, merged, flags, lo, increment, lmin, lmax):  # type: ignore[no-untyped-def]
    """Eq. 2, prediction branch, with a per-voxel ``P(m | d)``: one clamped log-odds update of every
    unobserved voxel of the box by ``increment`` (nz, nx, ny) float32; returns how many were updated.
    Every chunk of the box must exist.
    """
    nz, nx, ny = increment.shape
    runs = _unobserved_runs(table, tlo, flags, lo, nz, nx, ny)
    for r in range(runs.shape[0]):
        z, x, y, run, base = runs[r, 0], runs[r, 1], runs[r, 2], runs[r, 3], runs[r, 4]
        for k in range(run):
            merged[base + k] = _clip(merged[base + k] + increment[z, x, y + k], lmin, lmax)
            flags[base + k] |= _PREDICTED
    return runs[:, 3].sum()


@numba.njit(cache=True, nogil=True)
def merge_osmm_kernel(table, tlo, flags, lo, predicted):  # type: ignore[no-untyped-def]
    """Populate the one-shot layer from one predicted cube: every unobserved voxel of the box joins the
    layer where ``predicted`` (nz, nx, ny) bool calls it occupied and leaves it where it calls it free;
    voxels outside the box keep what earlier predictions gave them. Returns how many voxels of the box
    are in the layer now. Every chunk of the box must exist.
    """
    nz, nx, ny = predicted.shape
    runs = _unobserved_runs(table, tlo, flags, lo, nz, nx, ny)
    n = 0
    for r in range(runs.shape[0]):
        z, x, y, run, base = runs[r, 0], runs[r, 1], runs[r, 2], runs[r, 3], runs[r, 4]
        for k in range(run):
            if predicted[z, x, y + k]:
                flags[base + k] |= _OSMM
                n += 1
            else:
                flags[base + k] &= _NOT_OSMM
    return n
