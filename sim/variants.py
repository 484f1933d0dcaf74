"""What differs between procedural buildings and real maps, as transforms a dataset draws per world or scan.

Procedural buildings are axis-aligned to the map frame, voxelised at exactly 0.1 m, scanned from one
sensor height with every ray returning. Real maps are aligned to wherever the robot started, come from
0.05-0.2 m OctoMaps, are scanned by wheeled, legged and handheld sensors, lose returns (dark or glossy
surfaces, glass) and are often exported occupied-only. Each transform below makes one of these differences
on purpose, so that a model trained on them does not learn the procedural generator's habits:

- :func:`rotate_world`: the building turned by a yaw about the vertical before voxelisation. Every
  occupied voxel is supersampled (2 x 2 points across x-y) and rotated, so a thin wall at any angle stays
  closed to rays (no diagonal gaps); the navigable plan is rotated with it (nearest cell, eroded by one
  cell so that robots keep clear of the slightly thicker rotated walls).
- :func:`shear_world`: walls that meet at other angles than 90 degrees (a sheared building), the
  non-Manhattan plans of real buildings; with :func:`rotate_world`, walls at any pair of angles.
- :func:`resample_world`: the world as a map of another resolution (``source_voxel`` metres) would give it
  after being read back into the 0.1 m lattice.
- :func:`drop_returns`: a fraction of a scan's rays return nothing: no endpoint, nothing carved.
- :func:`glass_panes` and :func:`glass_returns`: windows. A share of the walls' 1 m panes, in the band
  0.9-2.0 m above the floor, are glass; a ray that strikes glass returns nothing (mirrored away), so the map
  has a hole where the truth has a wall. Rays stay stopped by the pane: a window seen through, with the room
  beyond carved free, is not simulated.
- :func:`pose_error` and :func:`mislocalise`: a scan integrated at a pose that is a little off (the localisation
  error of the SLAM or odometry a real map was built with): the whole scan turned about the sensor and moved
  with it, so overlapping scans no longer agree and walls smear to a few voxels thick, as in real maps.
- :func:`occupied_only`: an observation without its free space.

Sensor height is a :class:`~occdiff.sim.lidar.Lidar` parameter, drawn per world by the dataset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from occdiff.shared.cube import FREE, UNKNOWN
from occdiff.shared.errors import DataError
from occdiff.sim.lidar import Scan
from occdiff.sim.world import ChunkedGrid, World

__all__ = ["MAX_SHEAR_DEG", "GlassPanes", "drop_returns", "glass_panes", "glass_returns", "mislocalise",
           "occupied_only", "pose_error", "resample_world", "rotate_world", "shear_world"]

MAX_SHEAR_DEG = 35.0

_SUPERSAMPLE = np.array([[-0.25, -0.25], [-0.25, 0.25], [0.25, -0.25], [0.25, 0.25]])


def _plan_centre(world: World) -> npt.NDArray[np.float64]:
    """Centre of the world's x-y lattice box, in voxel units (global lattice coordinates), on a lattice corner
    so that quarter turns map voxels exactly onto voxels."""
    lo, hi = np.asarray(world.lo[:2], dtype=np.float64), np.asarray(world.hi[:2], dtype=np.float64)
    return np.floor((lo + hi) / 2.0)


def _apply(m: npt.NDArray[np.float64], x: npt.NDArray[np.float64], y: npt.NDArray[np.float64]
           ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    return m[0, 0] * x + m[0, 1] * y, m[1, 0] * x + m[1, 1] * y


def _affine_world(world: World, m: npt.NDArray[np.float64], m_inv: npt.NDArray[np.float64],
                  meta: dict[str, Any]) -> World:
    """``world`` under the x-y linear map ``m`` (2 x 2, voxel units; ``m_inv`` its inverse) about the centre of its x-y box; z
    unchanged. Every occupied voxel is supersampled (2 x 2 points across x-y) and mapped, so a thin wall at
    any angle stays closed to rays; the plan maps with it (each new cell looks up the old cell its centre
    came from, eroded by one cell); ``waypoints`` in ``meta`` are mapped too; rectangle metadata (doors,
    regions, stairwells) that no longer describes axis-aligned boxes is dropped."""
    centre = _plan_centre(world)
    vox = world.occupied_voxels()
    pts = (vox[:, None, :2] + 0.5 + _SUPERSAMPLE[None]).reshape(-1, 2) - centre
    ij = np.floor(np.stack(_apply(m, pts[:, 0], pts[:, 1]), axis=1) + centre).astype(np.int64)
    k = np.repeat(vox[:, 2], len(_SUPERSAMPLE))
    ijk = np.unique(np.concatenate([ij, k[:, None]], axis=1), axis=0)
    meta = {key: v for key, v in meta.items() if key not in ("doors", "regions", "stairwells")}
    vs = world.voxel_size
    if meta.get("waypoints"):
        w = np.asarray(meta["waypoints"], dtype=np.float64)
        xy = w[:, :2] / vs - centre
        w[:, :2] = (np.stack(_apply(m, xy[:, 0], xy[:, 1]), axis=1) + centre) * vs
        meta["waypoints"] = w.tolist()
    out = World.from_voxels(world.name, ijk, voxel_size=vs, margin=2, floor_z=world.floor_z, meta=meta,
                            hide_under_floor=world.hide_under_floor,
                            hide_unobservable=world.hide_unobservable)
    if world.free_2d is None:
        return out
    shape = (out.hi[0] - out.lo[0], out.hi[1] - out.lo[1])
    gi, gj = np.meshgrid(np.arange(shape[0]) + out.lo[0] + 0.5, np.arange(shape[1]) + out.lo[1] + 0.5,
                         indexing="ij")
    bx, by = _apply(m_inv, gi - centre[0], gj - centre[1])
    src_i = np.floor(bx + centre[0]).astype(np.int64) - world.lo[0]
    src_j = np.floor(by + centre[1]).astype(np.int64) - world.lo[1]
    ok = (src_i >= 0) & (src_i < world.free_2d.shape[0]) & (src_j >= 0) & (src_j < world.free_2d.shape[1])
    plan = np.zeros(shape, dtype=bool)
    plan[ok] = world.free_2d[src_i[ok], src_j[ok]]
    plan = ndimage.binary_erosion(plan, structure=np.ones((3, 3), dtype=bool))
    return World(name=out.name, lo=out.lo, hi=out.hi, index=out.index, pool=out.pool, voxel_size=vs,
                 free_2d=plan, floor_z=out.floor_z, meta=out.meta, hide_under_floor=out.hide_under_floor,
                 hide_unobservable=out.hide_unobservable)


def rotate_world(world: World, yaw_deg: float) -> World:
    """``world`` turned by ``yaw_deg`` degrees (counter-clockwise seen from above) about the centre of its
    x-y box; z is unchanged. Keeps ``floor_z``; rotates the plan and any ``waypoints`` in ``meta``; drops
    rectangle metadata (doors, regions) that no longer describe axis-aligned boxes."""
    if not math.isfinite(yaw_deg):
        raise DataError(f"yaw must be a finite number of degrees, got {yaw_deg!r}")
    if yaw_deg % 360.0 == 0.0:
        return world
    th = math.radians(yaw_deg)
    c, s = math.cos(th), math.sin(th)
    meta = {**world.meta, "yaw_deg": float(world.meta.get("yaw_deg", 0.0)) + float(yaw_deg)}
    return _affine_world(world, np.array([[c, -s], [s, c]]), np.array([[c, s], [-s, c]]), meta)


def shear_world(world: World, shear_deg: float) -> World:
    """``world`` with the walls that ran along y leaned by ``shear_deg`` degrees (x' = x + tan(shear) y),
    so corners meet at 90 +- ``shear_deg`` degrees: a non-Manhattan building. Walls along x keep their
    direction and length; distances along y grow by up to 1 / cos(shear). ``|shear_deg| <= 35``."""
    if not (math.isfinite(shear_deg) and abs(shear_deg) <= MAX_SHEAR_DEG):
        raise DataError(f"shear must be a number of degrees in [-{MAX_SHEAR_DEG:g}, {MAX_SHEAR_DEG:g}], got "
                        f"{shear_deg!r}")
    if shear_deg == 0.0:
        return world
    meta = {**world.meta, "shear_deg": float(world.meta.get("shear_deg", 0.0)) + float(shear_deg)}
    t = math.tan(math.radians(shear_deg))
    return _affine_world(world, np.array([[1.0, t], [0.0, 1.0]]), np.array([[1.0, -t], [0.0, 1.0]]), meta)


def resample_world(world: World, source_voxel: float) -> World:
    """``world`` as a map of ``source_voxel`` metres would hold it, read back into ``world``'s lattice: a
    source cell is occupied when any occupied lattice voxel's centre falls in it, and a lattice voxel is
    occupied when its centre falls in an occupied source cell (any overlap, for coarser sources). Surfaces
    move and thicken by up to a source cell, as they do in a coarser real map."""
    vs = world.voxel_size
    if not (math.isfinite(source_voxel) and 0.25 * vs <= source_voxel <= 4.0 * vs):
        raise DataError(f"source_voxel must lie in [{0.25 * vs:g}, {4 * vs:g}] m, got {source_voxel!r}")
    if abs(source_voxel - vs) < 1e-9:
        return world
    vox = world.occupied_voxels()
    # (a small epsilon: lattice centres that lie exactly on a source cell's face go to the upper cell)
    cells = np.unique(np.floor((vox + 0.5) * vs / source_voxel + 1e-7).astype(np.int64), axis=0)
    # the lattice voxels whose centres lie in each source cell: [ceil(c r / vs - 0.5), ceil((c + 1) r / vs - 0.5))
    a = np.ceil(cells * source_voxel / vs - 0.5 - 1e-9).astype(np.int64)
    b = np.ceil((cells + 1) * source_voxel / vs - 0.5 - 1e-9).astype(np.int64)
    n = b - a  # per axis 0, 1, 2 ... voxels
    keep = np.all(n > 0, axis=1)
    a, n = a[keep], n[keep]
    span = int(n.max()) if len(n) else 0
    offs = np.stack(np.meshgrid(*(np.arange(span),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    out = []
    for off in offs:
        m = np.all(off[None] < n, axis=1)
        out.append(a[m] + off)
    ijk = np.unique(np.concatenate(out), axis=0)
    meta = {**world.meta, "source_voxel": float(source_voxel)}
    # the original box and plan: resampling moves surfaces by less than a source cell
    grid = ChunkedGrid(world.lo, tuple(int(h - lo) for h, lo in zip(world.hi, world.lo, strict=True)))
    grid.paint_voxels(ijk)
    return World.from_grid(world.name, grid, voxel_size=vs, free_2d=world.free_2d, floor_z=world.floor_z,
                           meta=meta, hide_under_floor=world.hide_under_floor,
                           hide_unobservable=world.hide_unobservable)


def drop_returns(scan: Scan, fraction: float, rng: np.random.Generator) -> Scan:
    """``scan`` with each ray lost with probability ``fraction`` (no endpoint, so nothing carved along it)."""
    if not 0.0 <= fraction < 1.0:
        raise DataError(f"dropout fraction must lie in [0, 1), got {fraction!r}")
    if fraction == 0.0:
        return scan
    keep = rng.random(len(scan.hit)) >= fraction
    return Scan(endpoints=scan.endpoints[keep], hit=scan.hit[keep], origin=scan.origin)


@dataclass(frozen=True)
class GlassPanes:
    """Where a world's walls are glass: the x-y columns ``columns`` (a bool plan over the world's x-y lattice
    box) between lattice layers ``k0`` (inclusive) and ``k1`` (exclusive)."""

    columns: npt.NDArray[np.bool_]
    k0: int
    k1: int

    @property
    def share(self) -> float:
        """Glass columns among all columns (0 when there is none)."""
        return float(self.columns.mean()) if self.columns.size else 0.0


def glass_panes(world: World, fraction: float, rng: np.random.Generator, *, pane: float = 1.0,
                band: tuple[float, float] = (0.9, 2.0)) -> GlassPanes:
    """Each ``pane``-metre square of the x-y plan holding wall columns is glass with probability ``fraction``.

    A wall column is occupied in every layer of ``band`` (metres above :attr:`World.floor_z`), which a desk,
    a lintel or an open door is not. Glass is those columns' voxels inside the band, in the squares drawn."""
    if not 0.0 <= fraction <= 1.0:
        raise DataError(f"glass fraction must lie in [0, 1], got {fraction!r}")
    if not 0.0 <= band[0] < band[1]:
        raise DataError(f"glass band must be (low, high) metres above the floor with 0 <= low < high, got {band!r}")
    vs = world.voxel_size
    k0 = int(round((world.floor_z + band[0]) / vs))
    k1 = max(k0 + 1, int(round((world.floor_z + band[1]) / vs)))
    nx, ny = world.hi[0] - world.lo[0], world.hi[1] - world.lo[1]
    if fraction == 0.0:
        return GlassPanes(np.zeros((nx, ny), dtype=bool), k0, k1)
    block = world.occupied_block((world.lo[0], world.lo[1], k0), (nx, ny, k1 - k0))
    walls = block.all(axis=2)
    step = max(1, int(round(pane / vs)))
    cells = rng.random((-(-nx // step), -(-ny // step))) < fraction
    chosen = np.repeat(np.repeat(cells, step, axis=0), step, axis=1)[:nx, :ny]
    return GlassPanes(walls & chosen, k0, k1)


def glass_returns(scan: Scan, world: World, panes: GlassPanes) -> Scan:
    """``scan`` without the returns that struck glass (no endpoint, so nothing carved along them).

    A return struck glass when its endpoint's voxel, or a voxel up to half a voxel before or beyond it along the
    ray, is a glass voxel of ``panes``: range noise puts endpoints a little before, inside or (through a wall
    one voxel thin) behind the surface."""
    if not panes.columns.any() or not scan.hit.any():
        return scan
    vs = world.voxel_size
    ends = scan.endpoints.astype(np.float64)
    d = ends - np.asarray(scan.origin, dtype=np.float64)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    glass = np.zeros(len(ends), dtype=bool)
    for push in (0.0, 0.25, 0.5, -0.25, -0.5):
        ijk = np.floor((ends + d * (push * vs)) / vs).astype(np.int64)
        ij = ijk[:, :2] - np.asarray(world.lo[:2])
        inside = (np.all((ij >= 0) & (ij < panes.columns.shape), axis=1) & (ijk[:, 2] >= panes.k0)
                  & (ijk[:, 2] < panes.k1))
        glass[inside] |= panes.columns[ij[inside, 0], ij[inside, 1]]
    lost = glass & scan.hit
    if not lost.any():
        return scan
    keep = ~lost
    return Scan(endpoints=scan.endpoints[keep], hit=scan.hit[keep], origin=scan.origin)


def pose_error(rng: np.random.Generator, sigma_m: float, sigma_deg: float
               ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """One scan's localisation error: ``(shift, angles)``, a shift (3,) in metres with std ``sigma_m`` on each
    axis, and (roll, pitch, yaw) in radians with std ``sigma_deg`` degrees on the yaw and half that on roll and
    pitch (gravity holds a robot's tilt estimate closer than its heading)."""
    if not (0.0 <= sigma_m <= 0.5 and math.isfinite(sigma_m)):
        raise DataError(f"pose noise must lie in [0, 0.5] m, got {sigma_m!r}")
    if not (0.0 <= sigma_deg <= 10.0 and math.isfinite(sigma_deg)):
        raise DataError(f"angle noise must lie in [0, 10] degrees, got {sigma_deg!r}")
    shift = rng.normal(0.0, 1.0, 3) * sigma_m
    angles = rng.normal(0.0, 1.0, 3) * np.radians(sigma_deg) * np.array([0.5, 0.5, 1.0])
    return shift, angles


def mislocalise(scan: Scan, shift: npt.ArrayLike, angles: npt.ArrayLike) -> Scan:
    """``scan`` as a map built at a pose that is off by ``shift`` (3,) metres and ``angles`` (roll, pitch, yaw)
    radians holds it: every ray turned about the sensor by the rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` and the
    sensor, with its rays, moved by ``shift``. Ranges and hit flags are kept."""
    t = np.asarray(shift, dtype=np.float64).reshape(-1)
    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    if t.shape != (3,) or a.shape != (3,) or not (np.all(np.isfinite(t)) and np.all(np.isfinite(a))):
        raise DataError(f"a pose error is a finite shift (3,) and angles (3,), got {shift!r}, {angles!r}")
    if not (t.any() or a.any()):
        return scan
    (cr, cp, cy), (sr, sp, sy) = np.cos(a), np.sin(a)
    rot = (np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
           @ np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
           @ np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]]))
    origin = np.asarray(scan.origin, dtype=np.float64)
    rays = scan.endpoints.astype(np.float64) - origin
    ends = (origin + t + rays @ rot.T).astype(np.float32)
    return Scan(endpoints=ends, hit=scan.hit, origin=origin + t)


def occupied_only(observed: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """A ternary observation with its free voxels made unknown (as in occupied-only map exports)."""
    out = np.array(observed, dtype=np.uint8, copy=True)
    out[out == FREE] = UNKNOWN
    return out
