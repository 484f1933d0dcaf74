"""Chunked voxel storage that grows with the building.

The map's lattice is OctoMap's: voxel ``(ix, iy, iz)`` spans ``[i, i + 1) * resolution`` metres in the
map frame. Voxels live in chunks of ``16 x 16 x 16``; a chunk exists once anything touched it. A
small dense *table* over the chunk bounding box (int32 chunk ids, ``-1`` for none, axes
``(cx, cy, cz)``) points into flat *pools*, one value per voxel, chunk after chunk, each chunk laid
out ``[z, x, y]`` (y fastest) like a cube, so cutting cubes copies runs:

- ``sensor``  float32 log-odds from the LiDAR alone: exactly OctoMap's value for the voxel;
- ``merged``  float32 log-odds of the merged map (Eq. 2: sensor and predictions);
- ``flags``   uint8 bits :data:`OBSERVED` (a beam has updated it), :data:`PREDICTED` (a PMM merge
  has, while unobserved), :data:`OSMM` (in the current one-shot prediction layer);
- ``stamp``   uint8 scratch: the scan counter value of the last scan that updated the voxel, which
  makes "each voxel gets one update per scan" (OctoMap's key sets) a single byte compare.

A flat voxel index is ``chunk_id * 4096 + (lz * 16 + lx) * 16 + ly``; it stays valid when the pools
grow. A 50 m x 50 m x 4 m building at 0.1 m is 10 M voxels, 100 MB if every chunk were touched.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import GeometryError

__all__ = ["CHUNK", "CHUNK_VOXELS", "OBSERVED", "OSMM", "PREDICTED", "ChunkStore"]

CHUNK = 16
SHIFT = 4
CHUNK_VOXELS = CHUNK**3
OBSERVED = 1
PREDICTED = 2
OSMM = 4
# Table entries the store may hold (256 MB of int32): a bound on how far a single scan can stretch
# the map, so a wild point far away is an error rather than an out-of-memory crash.
MAX_TABLE_ENTRIES = 1 << 26

I64 = npt.NDArray[np.int64]


class ChunkStore:
    """The arrays behind :class:`~occdiff.client.mapping.map.OccupancyMap` (no semantics of their own)."""

    def __init__(self, capacity: int = 64) -> None:
        self.table: npt.NDArray[np.int32] = np.full((1, 1, 1), -1, dtype=np.int32)
        self.table_lo = np.zeros(3, dtype=np.int64)  # chunk coords (cx, cy, cz) of table[0, 0, 0]
        self.n_chunks = np.zeros(1, dtype=np.int64)  # an array so numba kernels can bump it in place
        self._alloc(max(1, capacity))
        self._empty = True

    def _alloc(self, cap: int) -> None:
        self.chunk_coords = np.zeros((cap, 3), dtype=np.int64)
        self.sensor = np.zeros(cap * CHUNK_VOXELS, dtype=np.float32)
        self.merged = np.zeros(cap * CHUNK_VOXELS, dtype=np.float32)
        self.flags = np.zeros(cap * CHUNK_VOXELS, dtype=np.uint8)
        self.stamp = np.zeros(cap * CHUNK_VOXELS, dtype=np.uint8)

    @property
    def capacity(self) -> int:
        return int(self.chunk_coords.shape[0])

    @property
    def count(self) -> int:
        return int(self.n_chunks[0])

    @property
    def nbytes(self) -> int:
        arrays = (self.table, self.chunk_coords, self.sensor, self.merged, self.flags, self.stamp)
        return int(sum(a.nbytes for a in arrays))

    # ---------------------------------------------------------------- growth
    def ensure_capacity(self, extra: int) -> None:
        """Make room for ``extra`` more chunks without reallocating during a kernel call."""
        need = self.count + int(extra)
        if need <= self.capacity:
            return
        cap = max(need, 2 * self.capacity)
        n = self.count * CHUNK_VOXELS
        names = ("sensor", "merged", "flags", "stamp")
        old_coords, old = self.chunk_coords, {k: getattr(self, k) for k in names}
        self._alloc(cap)
        self.chunk_coords[: self.count] = old_coords[: self.count]
        for k in names:
            getattr(self, k)[:n] = old[k][:n]

    def ensure_table(self, chunk_lo: Any, chunk_hi: Any) -> None:
        """Make the table cover chunk coords ``chunk_lo..chunk_hi`` (inclusive, ``(cx, cy, cz)``)."""
        lo = np.asarray(chunk_lo, dtype=np.int64)
        hi = np.asarray(chunk_hi, dtype=np.int64)
        if self._empty:
            cur_lo, cur_hi = lo, hi
        else:
            cur_lo = self.table_lo
            cur_hi = self.table_lo + np.asarray(self.table.shape, dtype=np.int64) - 1
            if np.all(lo >= cur_lo) and np.all(hi <= cur_hi):
                return
        # grow by at least half the current extent (and 4 chunks) on the side that needs it, so a
        # robot driving along a corridor reallocates the table a logarithmic number of times
        ext = (cur_hi - cur_lo + 1) if not self._empty else np.zeros(3, dtype=np.int64)
        margin = np.maximum(ext // 2, 4)
        new_lo = np.where(lo < cur_lo, lo - margin, cur_lo) if not self._empty else lo - 4
        new_hi = np.where(hi > cur_hi, hi + margin, cur_hi) if not self._empty else hi + 4
        shape = new_hi - new_lo + 1
        if int(np.prod(shape)) > MAX_TABLE_ENTRIES:
            raise GeometryError(
                f"the map would span {shape * CHUNK} voxels; a scan or cube reaches too far from the rest "
                f"of the map (set a max_range, or check the points' frame)", field="points")
        table = np.full(tuple(int(s) for s in shape), -1, dtype=np.int32)
        if not self._empty:
            off = cur_lo - new_lo
            sx, sy, sz = self.table.shape
            table[off[0]:off[0] + sx, off[1]:off[1] + sy, off[2]:off[2] + sz] = self.table
        self.table = table
        self.table_lo = new_lo.astype(np.int64)
        self._empty = False

    def allocate_box(self, lo: Any, shape_xyz: Any) -> None:
        """Create every missing chunk that meets the voxel box ``[lo, lo + shape_xyz)`` (``(x, y, z)``)."""
        lo_v = np.asarray(lo, dtype=np.int64)
        hi_v = lo_v + np.asarray(shape_xyz, dtype=np.int64) - 1
        clo, chi = lo_v >> SHIFT, hi_v >> SHIFT
        self.ensure_table(clo, chi)
        a = clo - self.table_lo
        b = chi - self.table_lo + 1
        sub = self.table[a[0]:b[0], a[1]:b[1], a[2]:b[2]]
        missing = np.argwhere(sub < 0)
        if len(missing) == 0:
            return
        self.ensure_capacity(len(missing))
        ids = np.arange(self.count, self.count + len(missing), dtype=np.int32)
        sub[missing[:, 0], missing[:, 1], missing[:, 2]] = ids
        self.chunk_coords[ids] = missing + clo
        self.n_chunks[0] += len(missing)

    # ---------------------------------------------------------------- lookups
    def flat_index(self, ijk: Any) -> I64:
        """Flat pool index of each lattice voxel ``(N, 3)`` ``(ix, iy, iz)``; ``-1`` where no chunk exists."""
        v = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
        c = (v >> SHIFT) - self.table_lo
        shape = np.asarray(self.table.shape, dtype=np.int64)
        inside = np.all((c >= 0) & (c < shape), axis=1)
        out = np.full(len(v), -1, dtype=np.int64)
        if self._empty or not inside.any():
            return out
        ci = c[inside]
        cid = self.table[ci[:, 0], ci[:, 1], ci[:, 2]].astype(np.int64)
        loc = v[inside] & (CHUNK - 1)
        flat = cid * CHUNK_VOXELS + (loc[:, 2] * CHUNK + loc[:, 0]) * CHUNK + loc[:, 1]
        out[inside] = np.where(cid >= 0, flat, -1)
        return out

    def lattice_of(self, flat: Any) -> I64:
        """Inverse of :meth:`flat_index`: ``(N, 3)`` lattice ``(ix, iy, iz)`` of flat pool indices."""
        f = np.asarray(flat, dtype=np.int64).reshape(-1)
        cid = f >> 12
        loc = f & (CHUNK_VOXELS - 1)
        lz, lx, ly = loc >> 8, (loc >> 4) & (CHUNK - 1), loc & (CHUNK - 1)
        base = self.chunk_coords[cid] << SHIFT
        return base + np.stack([lx, ly, lz], axis=1)

    def used(self) -> slice:
        """The slice of the pools that holds allocated chunks."""
        return slice(0, self.count * CHUNK_VOXELS)

    def reset_stamps(self) -> None:
        self.stamp[self.used()] = 0

    # ---------------------------------------------------------------- persistence
    def to_arrays(self) -> dict[str, np.ndarray]:
        u = self.used()
        return {"table": self.table, "table_lo": self.table_lo, "chunk_coords": self.chunk_coords[: self.count],
                "sensor": self.sensor[u], "merged": self.merged[u], "flags": self.flags[u],
                "table_empty": np.array(self._empty)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> ChunkStore:
        coords = np.asarray(arrays["chunk_coords"], dtype=np.int64).reshape(-1, 3)
        n = len(coords)
        store = cls(capacity=max(1, n))
        # a copy: OccupancyMap.copy passes its own table, and sharing it would let one map's new chunks
        # point the other's table past its pools
        store.table = np.array(arrays["table"], dtype=np.int32, order="C", copy=True)
        store.table_lo = np.asarray(arrays["table_lo"], dtype=np.int64).reshape(3).copy()
        store._empty = bool(arrays["table_empty"])
        store.chunk_coords[:n] = coords
        store.n_chunks[0] = n
        u = store.used()
        for name in ("sensor", "merged", "flags"):
            src = np.asarray(arrays[name])
            if src.shape != (n * CHUNK_VOXELS,):
                raise ValueError(f"{name} holds {src.shape} values, {n} chunks need {n * CHUNK_VOXELS}")
            getattr(store, name)[u] = src
        ids = store.table[store.table >= 0]
        if len(ids) != n or (n and (ids.min() < 0 or ids.max() >= n or len(np.unique(ids)) != n)):
            raise ValueError("chunk table and chunk list disagree")
        return store
