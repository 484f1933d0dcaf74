"""A world: surface occupancy on the map's 0.1 m voxel lattice, stored in sparse chunks.

Frames and indices: the map frame is metres; voxel ``(i, j, k)`` spans
``[i, i + 1) * voxel_size`` in x, and likewise in y, z (so ``floor(p / voxel_size)`` is the voxel of
point ``p``). A world covers the lattice box ``[lo, hi)`` (:attr:`World.bounds`); inside it every voxel
is free or occupied, outside it every voxel is unknown (``UNKNOWN`` in :meth:`World.cube`) — unless the
world carries the map's own free voxels (:attr:`World.free`, an OctoMap's free leaves): then only those
are free, and the rest of the box that is not occupied is unknown too.

Storage: ``CHUNK``\\ :sup:`3` voxel chunks; only chunks holding an occupied voxel are stored (a uint8
pool ``(n_chunks, C, C, C)`` plus an int32 index ``(ncx, ncy, ncz)`` of pool rows, ``-1`` for empty),
so a 50 m x 50 m building of thin surfaces costs a few MB. The same two arrays feed the numba ray
traversal in :mod:`occdiff.sim.lidar`.

Interface used by the rest of occdiff::

    world.occupied(ijk)            # (..., 3) int lattice indices -> (...) bool
    world.cube(origin, geometry)   # truth ternary [z, x, y] uint8 at lattice origin (ix, iy, iz)
    world.bounds                   # ((i0, j0, k0), (i1, j1, k1)) lattice box, half-open
    world.free_2d, world.floor_z   # robot-navigable plan (see World) for trajectories and sampling
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import DataError, GeometryError

__all__ = ["CHUNK", "ChunkedGrid", "World"]

CHUNK = 16  # voxels per chunk edge: 4 kB chunks, few enough pool rows, cheap empty-chunk skipping


class ChunkedGrid:
    """A growable-then-frozen sparse occupancy grid over the lattice box ``[lo, lo + shape)``.

    Paint with :meth:`paint_box` / :meth:`paint_columns`, then :meth:`freeze` to get the compact
    ``(index, pool)`` arrays. Painting outside the box is clipped silently (builders paint generously).
    """

    def __init__(self, lo: tuple[int, int, int], shape: tuple[int, int, int]) -> None:
        if any(s < 1 for s in shape):
            raise GeometryError(f"grid shape must be positive, got {shape}", field="shape")
        self.lo = np.asarray(lo, dtype=np.int64)
        self.shape = np.asarray(shape, dtype=np.int64)
        nc = tuple(int(-(-s // CHUNK)) for s in shape)
        self.index = np.full(nc, -1, dtype=np.int32)
        self._chunks: list[npt.NDArray[np.uint8]] = []

    def _chunk(self, c: tuple[int, int, int]) -> npt.NDArray[np.uint8]:
        row = int(self.index[c])
        if row < 0:
            row = len(self._chunks)
            self._chunks.append(np.zeros((CHUNK, CHUNK, CHUNK), dtype=np.uint8))
            self.index[c] = row
        return self._chunks[row]

    def paint_box(self, i0: int, i1: int, j0: int, j1: int, k0: int, k1: int) -> None:
        """Mark the global lattice box ``[i0, i1) x [j0, j1) x [k0, k1)`` occupied."""
        a = np.array([i0, j0, k0]) - self.lo
        b = np.array([i1, j1, k1]) - self.lo
        a = np.clip(a, 0, self.shape)
        b = np.clip(b, 0, self.shape)
        if np.any(b <= a):
            return
        ca, cb = a // CHUNK, (b - 1) // CHUNK
        for ci in range(ca[0], cb[0] + 1):
            for cj in range(ca[1], cb[1] + 1):
                for ck in range(ca[2], cb[2] + 1):
                    base = np.array([ci, cj, ck]) * CHUNK
                    la = np.maximum(a - base, 0)
                    lb = np.minimum(b - base, CHUNK)
                    ch = self._chunk((ci, cj, ck))
                    ch[la[0]:lb[0], la[1]:lb[1], la[2]:lb[2]] = 1

    def paint_columns(self, i0: int, j0: int, mask: npt.NDArray[np.bool_], k0: npt.NDArray[np.integer[Any]],
                      k1: npt.NDArray[np.integer[Any]]) -> None:
        """Mark ``[k0[a, b], k1[a, b])`` occupied at global column ``(i0 + a, j0 + b)`` where ``mask``."""
        if not mask.any():
            return
        ni, nj = mask.shape
        kmin = int(k0[mask].min())
        kmax = int(k1[mask].max())
        oi, oj, ok = (int(v) for v in self.lo)
        sk = int(self.shape[2])
        for ti in range(max(0, (i0 - oi) // CHUNK), min(self.index.shape[0], (i0 + ni - oi - 1) // CHUNK + 1)):
            for tj in range(max(0, (j0 - oj) // CHUNK), min(self.index.shape[1], (j0 + nj - oj - 1) // CHUNK + 1)):
                # the tile's slice of the column arrays
                gi0, gj0 = oi + ti * CHUNK, oj + tj * CHUNK
                ai0, aj0 = max(gi0 - i0, 0), max(gj0 - j0, 0)
                ai1, aj1 = min(gi0 + CHUNK - i0, ni), min(gj0 + CHUNK - j0, nj)
                if ai1 <= ai0 or aj1 <= aj0:
                    continue
                m = mask[ai0:ai1, aj0:aj1]
                if not m.any():
                    continue
                lo_k = k0[ai0:ai1, aj0:aj1]
                hi_k = k1[ai0:ai1, aj0:aj1]
                li0, lj0 = i0 + ai0 - gi0, j0 + aj0 - gj0
                for tk in range(max(0, (kmin - ok) // CHUNK), min(self.index.shape[2], (kmax - ok - 1) // CHUNK + 1)):
                    ks = ok + tk * CHUNK + np.arange(CHUNK)
                    inside = (ks >= ok) & (ks < ok + sk)
                    block = m[:, :, None] & (ks[None, None, :] >= lo_k[:, :, None]) & (ks[None, None, :] < hi_k[:, :, None])
                    block &= inside[None, None, :]
                    if not block.any():
                        continue
                    ch = self._chunk((ti, tj, tk))
                    view = ch[li0:li0 + m.shape[0], lj0:lj0 + m.shape[1], :]
                    view |= block.astype(np.uint8)

    def paint_voxels(self, ijk: npt.ArrayLike) -> None:
        """Mark the global lattice voxels ``ijk`` ``(N, 3)`` int occupied (those outside the box are dropped)."""
        v = np.asarray(ijk, dtype=np.int64).reshape(-1, 3) - self.lo
        v = v[np.all((v >= 0) & (v < self.shape), axis=1)]
        if not len(v):
            return
        c = v // CHUNK
        order = np.lexsort((c[:, 2], c[:, 1], c[:, 0]))
        c, v = c[order], v[order]
        keys, starts = np.unique(c, axis=0, return_index=True)
        for key, s0, s1 in zip(keys, starts, np.append(starts[1:], len(c)), strict=True):
            rel = v[s0:s1] - key * CHUNK
            self._chunk((int(key[0]), int(key[1]), int(key[2])))[rel[:, 0], rel[:, 1], rel[:, 2]] = 1

    def freeze(self) -> tuple[npt.NDArray[np.int32], npt.NDArray[np.uint8]]:
        """``(index, pool)``: drops chunks that ended up empty."""
        keep = [c for c in self._chunks if c.any()]
        remap = np.full(len(self._chunks) + 1, -1, dtype=np.int32)
        n = 0
        for row, c in enumerate(self._chunks):
            if c.any():
                remap[row] = n
                n += 1
        index = remap[self.index]  # -1 maps to remap[-1] == -1
        pool = np.stack(keep) if keep else np.zeros((0, CHUNK, CHUNK, CHUNK), dtype=np.uint8)
        return index.astype(np.int32), np.ascontiguousarray(pool)


@dataclass
class World:
    """Occupancy of one building (or a loaded map) on the voxel lattice.

    Attributes:
        name: ``"env1"``, ``"env2"``, ``"proc-<seed>"`` or a file name.
        lo, hi: the lattice box ``[lo, hi)`` the world covers, ``(i, j, k)`` int.
        index, pool: the chunk store (see module docstring).
        voxel_size: metres.
        free_2d: ``(hi[0] - lo[0], hi[1] - lo[1])`` bool plan, True where a robot may stand
            (inside a corridor, room or hall; obstacles not removed), or ``None`` for loaded maps.
        floor_z: metres, the height of the floor surface the robot stands on (the top face of the floor
            voxels).
        meta: free-form description (generator parameters, doors, waypoints, ...).
        free: the voxels the map knows to be free, as a world of their own (its occupied voxels), or
            ``None``: every voxel inside the bounds that is not occupied is free.
        hide_under_floor: the voxel directly under each voxel of the floor's surface layer (the layer
            just below ``floor_z``) is unknown truth (:meth:`hidden_block`). No LiDAR map can tell a
            one-voxel floor slab from a two-voxel one, so neither "free" nor "occupied" may be scored there.
        hide_unobservable: occupied voxels that no sensor inside the building can see are unknown truth
            (:meth:`hidden_block`): those with no enclosed free voxel (free, with occupied voxels both below
            and above it in its column: the space of rooms, corridors and doorways) among their 26
            neighbours. That is the far face of a two-voxel outer wall, the core of a thick wall, the upper
            voxel of a two-voxel ceiling: a LiDAR map of the whole building, made from inside it, holds
            surfaces, and a model trained on solid walls learns to thicken every wall by the voxel behind
            the one it sees. Set for procedural buildings only; a loaded map is already what a sensor saw.
    """

    name: str
    lo: tuple[int, int, int]
    hi: tuple[int, int, int]
    index: npt.NDArray[np.int32]
    pool: npt.NDArray[np.uint8]
    voxel_size: float = 0.1
    free_2d: npt.NDArray[np.bool_] | None = None
    floor_z: float = 0.0
    meta: dict[str, Any] = field(default_factory=dict)
    free: World | None = None
    hide_under_floor: bool = False
    hide_unobservable: bool = False

    def __post_init__(self) -> None:
        if self.index.ndim != 3 or self.pool.ndim != 4 or self.pool.shape[1:] != (CHUNK, CHUNK, CHUNK):
            raise DataError(f"bad chunk store: index {self.index.shape}, pool {self.pool.shape}")

    @classmethod
    def from_grid(cls, name: str, grid: ChunkedGrid, **kw: Any) -> World:
        index, pool = grid.freeze()
        lo = tuple(int(v) for v in grid.lo)
        hi = tuple(int(a + b) for a, b in zip(grid.lo, grid.shape, strict=True))
        return cls(name=name, lo=lo, hi=hi, index=index, pool=pool, **kw)  # type: ignore[arg-type]

    @classmethod
    def from_voxels(cls, name: str, ijk: npt.ArrayLike, *, voxel_size: float = 0.1, margin: int = 2,
                    **kw: Any) -> World:
        """World of the occupied lattice voxels ``ijk`` ``(N, 3)`` int; bounds = their box + ``margin``."""
        v = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
        if len(v) == 0:
            raise DataError(f"{name}: no occupied voxels")
        lo = v.min(0) - margin
        hi = v.max(0) + 1 + margin
        grid = ChunkedGrid(tuple(int(x) for x in lo), tuple(int(x) for x in hi - lo))  # type: ignore[arg-type]
        grid.paint_voxels(v)
        return cls.from_grid(name, grid, voxel_size=voxel_size, **kw)

    # ---- queries -------------------------------------------------------------------------------
    @property
    def bounds(self) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """``(lo, hi)`` lattice box, half-open, ``(i, j, k)``."""
        return self.lo, self.hi

    @property
    def bounds_metres(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        vs = self.voxel_size
        return (tuple(v * vs for v in self.lo), tuple(v * vs for v in self.hi))  # type: ignore[return-value]

    @property
    def n_occupied(self) -> int:
        return int(self.pool.sum(dtype=np.int64))

    @property
    def nbytes(self) -> int:
        return int(self.index.nbytes + self.pool.nbytes)

    def inside(self, ijk: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        a = np.asarray(ijk)
        return np.asarray(np.all((a >= np.asarray(self.lo)) & (a < np.asarray(self.hi)), axis=-1), dtype=bool)

    def occupied(self, ijk: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Occupancy of lattice voxels ``ijk`` ``(..., 3)`` int; False outside the bounds."""
        a = np.asarray(ijk, dtype=np.int64)
        if a.shape[-1:] != (3,):
            raise GeometryError(f"ijk must have a last axis of 3, got shape {a.shape}", field="ijk")
        flat = a.reshape(-1, 3) - np.asarray(self.lo)
        ok = np.all((flat >= 0) & (flat < np.asarray(self.hi) - np.asarray(self.lo)), axis=1)
        out = np.zeros(len(flat), dtype=bool)
        f = flat[ok]
        c = f // CHUNK
        rows = self.index[c[:, 0], c[:, 1], c[:, 2]]
        r = f - c * CHUNK
        has = rows >= 0
        vals = np.zeros(len(f), dtype=bool)
        vals[has] = self.pool[rows[has], r[has, 0], r[has, 1], r[has, 2]] > 0
        out[ok] = vals
        return out.reshape(a.shape[:-1])

    def occupied_block(self, lo: tuple[int, int, int], shape: tuple[int, int, int]) -> npt.NDArray[np.bool_]:
        """Dense bool ``[i, j, k]`` block of occupancy at global lattice corner ``lo`` (False outside)."""
        out = np.zeros(shape, dtype=bool)
        a = np.asarray(lo, dtype=np.int64) - np.asarray(self.lo)
        b = a + np.asarray(shape)
        wa = np.maximum(a, 0)
        wb = np.minimum(b, np.asarray(self.hi) - np.asarray(self.lo))
        if np.any(wb <= wa):
            return out
        ca, cb = wa // CHUNK, (wb - 1) // CHUNK
        for ci in range(ca[0], cb[0] + 1):
            for cj in range(ca[1], cb[1] + 1):
                for ck in range(ca[2], cb[2] + 1):
                    row = self.index[ci, cj, ck]
                    if row < 0:
                        continue
                    base = np.array([ci, cj, ck]) * CHUNK
                    s = np.maximum(wa, base)
                    e = np.minimum(wb, base + CHUNK)
                    out[s[0] - a[0]:e[0] - a[0], s[1] - a[1]:e[1] - a[1], s[2] - a[2]:e[2] - a[2]] = \
                        self.pool[row, s[0] - base[0]:e[0] - base[0], s[1] - base[1]:e[1] - base[1],
                                  s[2] - base[2]:e[2] - base[2]] > 0
        return out

    def known_block(self, lo: tuple[int, int, int], shape: tuple[int, int, int]) -> npt.NDArray[np.bool_]:
        """Dense bool ``[i, j, k]`` block: where the truth is known (occupied, or free by the map), less
        :meth:`hidden_block`."""
        if self.free is not None:
            known = self.occupied_block(lo, shape) | self.free.occupied_block(lo, shape)
        else:
            idx = [np.arange(n) + int(o) for n, o in zip(shape, lo, strict=True)]
            ins = [(ix >= a) & (ix < b) for ix, a, b in zip(idx, self.lo, self.hi, strict=True)]
            known = ins[0][:, None, None] & ins[1][None, :, None] & ins[2][None, None, :]
        return known & ~self.hidden_block(lo, shape)

    @property
    def floor_k(self) -> int:
        """Lattice layer of the floor's surface voxels (the layer just below ``floor_z``)."""
        return int(round(self.floor_z / self.voxel_size)) - 1

    def hidden_block(self, lo: tuple[int, int, int], shape: tuple[int, int, int]) -> npt.NDArray[np.bool_]:
        """Dense bool ``[i, j, k]`` block: truth no sensor map holds. With :attr:`hide_under_floor`, the
        voxel under every occupied voxel of the floor's surface layer (:attr:`floor_k`); with
        :attr:`hide_unobservable`, the occupied voxels no sensor inside the building can see
        (:meth:`unobservable_block`); else nothing."""
        out = self.unobservable_block(lo, shape) if self.hide_unobservable else np.zeros(shape, dtype=bool)
        under = self.floor_k - 1
        if not self.hide_under_floor or not lo[2] <= under < lo[2] + shape[2]:
            return out
        surface = self.occupied_block((lo[0], lo[1], self.floor_k), (shape[0], shape[1], 1))[:, :, 0]
        out[:, :, under - lo[2]] |= surface
        return out

    def unobservable_block(self, lo: tuple[int, int, int], shape: tuple[int, int, int]) -> npt.NDArray[np.bool_]:
        """Dense bool ``[i, j, k]`` block: the occupied voxels without an enclosed free voxel (free, with an
        occupied voxel somewhere below and somewhere above it in its column) among their 26 neighbours.
        Columns are read over the world's whole height, so a ceiling above the block counts."""
        from scipy import ndimage

        k0, k1 = min(int(lo[2]), self.lo[2]), max(int(lo[2]) + int(shape[2]), self.hi[2])
        a = (int(lo[0]) - 1, int(lo[1]) - 1, k0)
        occ = self.occupied_block(a, (int(shape[0]) + 2, int(shape[1]) + 2, k1 - k0))
        below = np.logical_or.accumulate(occ, axis=2)
        above = np.logical_or.accumulate(occ[:, :, ::-1], axis=2)[:, :, ::-1]
        enclosed = ~occ & below & above
        seen = ndimage.binary_dilation(enclosed, structure=np.ones((3, 3, 3), dtype=bool))
        z = int(lo[2]) - k0
        return (occ & ~seen)[1:-1, 1:-1, z:z + int(shape[2])]

    def cube(self, origin: tuple[int, int, int], geometry: CubeGeometry = DEFAULT_GEOMETRY) -> npt.NDArray[np.uint8]:
        """Ground-truth ternary cube ``[z, x, y]`` uint8 whose min corner is lattice index ``origin``.

        FREE or OCCUPIED where known (:meth:`known_block`), UNKNOWN elsewhere.
        """
        if abs(geometry.voxel_size - self.voxel_size) > 1e-9:
            raise GeometryError(f"cube voxel {geometry.voxel_size} m != world voxel {self.voxel_size} m",
                                field="voxel_size")
        shape_ijk = (geometry.nx, geometry.ny, geometry.nz)
        lo = tuple(int(v) for v in origin)
        occ = self.occupied_block(lo, shape_ijk)  # type: ignore[arg-type]
        known = self.known_block(lo, shape_ijk)  # type: ignore[arg-type]
        out = np.where(known, np.where(occ, OCCUPIED, FREE), UNKNOWN).astype(np.uint8)
        return np.ascontiguousarray(out.transpose(2, 0, 1))  # [i, j, k] -> [z, x, y]

    def occupied_voxels(self) -> npt.NDArray[np.int64]:
        """All occupied lattice voxels ``(N, 3)`` int64 (global indices)."""
        out = []
        rows = np.argwhere(self.index >= 0)
        for c in rows:
            r = self.index[tuple(c)]
            local = np.argwhere(self.pool[r] > 0)
            out.append(local + c * CHUNK + np.asarray(self.lo))
        return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)

    def map_voxels(self) -> npt.NDArray[np.int64]:
        """The occupied lattice voxels ``(N, 3)`` a LiDAR map of the whole world holds: all of
        :meth:`occupied_voxels`, less the unobservable ones where :attr:`hide_unobservable` is set."""
        vox = self.occupied_voxels()
        if not self.hide_unobservable or len(vox) == 0:
            return vox
        shape = tuple(int(h - lo) for h, lo in zip(self.hi, self.lo, strict=True))
        hidden = self.unobservable_block(self.lo, shape)  # type: ignore[arg-type]
        local = vox - np.asarray(self.lo)
        return vox[~hidden[local[:, 0], local[:, 1], local[:, 2]]]

    def plan_free(self, xy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """Whether map-frame points ``(..., 2)`` metres lie in the navigable plan (False without a plan)."""
        p = np.asarray(xy, dtype=np.float64)
        if self.free_2d is None:
            return np.zeros(p.shape[:-1], dtype=bool)
        ij = np.floor(p / self.voxel_size).astype(np.int64) - np.asarray(self.lo[:2])
        ok = np.all((ij >= 0) & (ij < np.asarray(self.free_2d.shape)), axis=-1)
        out = np.zeros(p.shape[:-1], dtype=bool)
        out[ok] = self.free_2d[ij[ok][..., 0], ij[ok][..., 1]]
        return out
