"""What the simulated robot has seen: a ray-carving occupancy accumulator, for building datasets.

Each return marks its voxel occupied and every voxel the beam crossed before it free; beams without a
return carve free up to the sensor's maximum range (OctoMap's ``maxrange`` behaviour). Updates are
OctoMap's clamped log-odds (prob_hit 0.7, prob_miss 0.4, clamping 0.1192 / 0.971), and within one scan a
voxel that is hit is not also carved (OctoMap's ``computeUpdate``). Log-odds are kept as int8 in units
of 1/32, which rounds hit to +0.84 and miss to -0.41; a voxel is occupied when its log-odds is > 0.

This is the simulator's own, deliberately small map (sim must not import the client); the client's map
is the one the robot runs. Storage is a dense grid over the world's bounds (or a given box), 3 bytes
per voxel: about 50 MB for a 50 m x 50 m, 5 m tall building.

Interface::

    obs = Observer(world)                     # or Observer.for_box(lo, hi)
    obs.integrate(scan.endpoints, scan.origin, hit=scan.hit)
    obs.cube(origin, geometry)               # ternary [z, x, y] uint8: UNKNOWN / FREE / OCCUPIED
"""

from __future__ import annotations

import numba
import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import GeometryError
from occdiff.sim.world import World

__all__ = ["LOGODDS_SCALE", "Observer"]

LOGODDS_SCALE = 32.0  # int8 log-odds units per nat
_HIT = 27  # round(32 * log(0.7 / 0.3))
_MISS = -13  # round(32 * log(0.4 / 0.6))
_LMIN = -64  # round(32 * log(0.1192 / 0.8808))
_LMAX = 112  # round(32 * log(0.971 / 0.029))
_STAMP_LIMIT = 65535 // 4 - 1  # scan ids per stamp epoch (stamp = 4 * scan id + state)


@numba.njit(cache=True)
def _integrate(logodds: np.ndarray, stamp: np.ndarray, origin: np.ndarray, ends: np.ndarray, hit: np.ndarray,
               sid: int) -> None:
    """Carve ``ends`` (N, 3) from ``origin`` (3,), local voxel units; ``hit`` marks returns."""
    si, sj, sk = logodds.shape
    base = sid * 4
    n = ends.shape[0]
    # 1: mark this scan's hit voxels, so that carving of other beams leaves them alone
    for r in range(n):
        if not hit[r]:
            continue
        i, j, k = int(np.floor(ends[r, 0])), int(np.floor(ends[r, 1])), int(np.floor(ends[r, 2]))
        if 0 <= i < si and 0 <= j < sj and 0 <= k < sk:
            stamp[i, j, k] = base + 2
    # 2: carve free along each beam, up to (not including) its end voxel
    for r in range(n):
        o0, o1, o2 = origin[0], origin[1], origin[2]
        d0, d1, d2 = ends[r, 0] - o0, ends[r, 1] - o1, ends[r, 2] - o2
        i, j, k = int(np.floor(o0)), int(np.floor(o1)), int(np.floor(o2))
        ei, ej, ek = int(np.floor(ends[r, 0])), int(np.floor(ends[r, 1])), int(np.floor(ends[r, 2]))
        nsteps = abs(ei - i) + abs(ej - j) + abs(ek - k)
        sti, tmi, tdi = _axis(o0, d0, i)
        stj, tmj, tdj = _axis(o1, d1, j)
        stk, tmk, tdk = _axis(o2, d2, k)
        for _ in range(nsteps + 1):
            if i == ei and j == ej and k == ek:
                break
            if 0 <= i < si and 0 <= j < sj and 0 <= k < sk:
                s = stamp[i, j, k]
                if s < base:  # not touched by this scan yet
                    v = logodds[i, j, k] + _MISS
                    logodds[i, j, k] = max(v, _LMIN)
                    stamp[i, j, k] = base + 1
            if tmi < tmj and tmi < tmk:
                i += sti
                tmi += tdi
            elif tmj < tmk:
                j += stj
                tmj += tdj
            else:
                k += stk
                tmk += tdk
        if not hit[r] and 0 <= ei < si and 0 <= ej < sj and 0 <= ek < sk and stamp[ei, ej, ek] < base:
            v = logodds[ei, ej, ek] + _MISS
            logodds[ei, ej, ek] = max(v, _LMIN)
            stamp[ei, ej, ek] = base + 1
    # 3: apply the hits, once per voxel
    for r in range(n):
        if not hit[r]:
            continue
        i, j, k = int(np.floor(ends[r, 0])), int(np.floor(ends[r, 1])), int(np.floor(ends[r, 2]))
        if 0 <= i < si and 0 <= j < sj and 0 <= k < sk and stamp[i, j, k] == base + 2:
            v = logodds[i, j, k] + _HIT
            logodds[i, j, k] = min(v, _LMAX)
            stamp[i, j, k] = base + 3


@numba.njit(cache=True, inline="always")
def _axis(o: float, d: float, v: int) -> tuple[int, float, float]:
    # parameter t runs 0..1 from origin to end along the segment
    if d > 0.0:
        return 1, (v + 1 - o) / d, 1.0 / d
    if d < 0.0:
        return -1, (v - o) / d, -1.0 / d
    return 0, np.inf, np.inf


class Observer:
    """Accumulated observation of the lattice box ``[lo, hi)`` (global voxel indices)."""

    def __init__(self, world: World | None = None, *, lo: tuple[int, int, int] | None = None,
                 hi: tuple[int, int, int] | None = None, voxel_size: float = 0.1) -> None:
        if world is not None:
            lo, hi, voxel_size = world.lo, world.hi, world.voxel_size
        if lo is None or hi is None:
            raise GeometryError("Observer needs a world or a box (lo, hi)", field="lo")
        shape = tuple(int(b) - int(a) for a, b in zip(lo, hi, strict=True))
        if any(s < 1 for s in shape):
            raise GeometryError(f"empty observer box {lo} .. {hi}", field="hi")
        self.lo: tuple[int, int, int] = (int(lo[0]), int(lo[1]), int(lo[2]))
        self.hi: tuple[int, int, int] = (int(hi[0]), int(hi[1]), int(hi[2]))
        self.voxel_size = float(voxel_size)
        self.logodds = np.zeros(shape, dtype=np.int8)
        self.stamp = np.zeros(shape, dtype=np.uint16)  # 0: never observed
        self._sid = 0
        self.n_scans = 0

    def integrate(self, endpoints: npt.ArrayLike, origin: npt.ArrayLike, *,
                  hit: npt.ArrayLike | None = None) -> None:
        """Insert one scan: ``endpoints`` (N, 3) metres, map frame; ``origin`` (3,) the sensor; ``hit`` (N,)
        bool, False for beams that returned nothing (they carve free to their end), default all True."""
        e = np.asarray(endpoints, dtype=np.float64).reshape(-1, 3)
        o = np.asarray(origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)) or not np.all(np.isfinite(e)):
            raise GeometryError("origin must be (3,) and all coordinates finite", field="origin")
        h = np.ones(len(e), dtype=bool) if hit is None else np.asarray(hit, dtype=bool).reshape(-1)
        if len(h) != len(e):
            raise GeometryError(f"hit has {len(h)} entries for {len(e)} endpoints", field="hit")
        self._sid += 1
        if self._sid > _STAMP_LIMIT:  # new epoch: keep "observed" (stamp 1) but forget scan ids
            np.minimum(self.stamp, 1, out=self.stamp)
            self._sid = 1
        lo = np.asarray(self.lo, dtype=np.float64)
        vs = self.voxel_size
        _integrate(self.logodds, self.stamp, o / vs - lo, np.ascontiguousarray(e / vs - lo), h, self._sid)
        self.n_scans += 1

    def ternary_block(self, lo: tuple[int, int, int], shape: tuple[int, int, int]) -> npt.NDArray[np.uint8]:
        """Ternary ``[i, j, k]`` block at global corner ``lo``; UNKNOWN outside the observer's box."""
        out = np.zeros(shape, dtype=np.uint8)
        a = np.asarray(lo) - np.asarray(self.lo)
        b = a + np.asarray(shape)
        wa = np.maximum(a, 0)
        wb = np.minimum(b, np.asarray(self.logodds.shape))
        if np.any(wb <= wa):
            return out
        sl = tuple(slice(int(x), int(y)) for x, y in zip(wa, wb, strict=True))
        L = self.logodds[sl]
        seen = self.stamp[sl] > 0
        blk = np.where(seen & (L > 0), OCCUPIED, np.where(seen & (L < 0), FREE, UNKNOWN)).astype(np.uint8)
        dst = tuple(slice(int(x - y), int(z - y)) for x, y, z in zip(wa, a, wb, strict=True))
        out[dst] = blk
        return out

    def cube(self, origin: tuple[int, int, int], geometry: CubeGeometry = DEFAULT_GEOMETRY) -> npt.NDArray[np.uint8]:
        """Observed ternary cube ``[z, x, y]`` uint8 whose min corner is lattice index ``origin``."""
        blk = self.ternary_block(tuple(int(v) for v in origin),  # type: ignore[arg-type]
                                 (geometry.nx, geometry.ny, geometry.nz))
        return np.ascontiguousarray(blk.transpose(2, 0, 1))

    def copy(self) -> Observer:
        o = Observer(lo=self.lo, hi=self.hi, voxel_size=self.voxel_size)
        o.logodds[...] = self.logodds
        o.stamp[...] = self.stamp
        o._sid, o.n_scans = self._sid, self.n_scans
        return o
