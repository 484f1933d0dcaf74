"""Worlds from map files, resampled onto the 0.1 m lattice, so every later step runs on real maps too.

``load_world(path) -> World`` by suffix:

- ``.bt`` / ``.ot``: OctoMap binary / full trees via pyoctomap (the ``maps`` extra, imported only here).
  Leaves become voxel boxes by a resampling rule (:data:`RESAMPLE_RULES`, ``resample=``): ``"centre"``
  (default; a voxel takes the leaf its centre lies in, a leaf smaller than a voxel the voxel holding its
  centre, so a file on a finer grid loses no occupied cell) or ``"any"`` (a voxel takes every leaf it
  overlaps: thicker walls). On the file's own grid both give the leaves exactly. Occupied leaves are the
  world's occupied voxels; its free leaves are :attr:`World.free`, and everything else is unknown (scored
  as neither). A file with no free leaves at all is read like a point cloud (below).
- ``.pcd``: PCL point clouds via pypcd4, ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF), fields
  x y z (others ignored), NaN points dropped.
- ``.ply``: via plyfile, ``ascii``, ``binary_little_endian`` and ``binary_big_endian``, the ``vertex``
  element's x y z.
- ``.npy``: an ``(N, 3)`` array of points in metres.

Points become the occupied voxels ``floor(p / voxel_size)``. Loaded worlds get a navigable plan derived
from the map (:func:`derive_plan`): the dominant floor height, and the columns that have floor and nothing
in the robot's body height above it. For point clouds (and OctoMaps without free leaves) everything else
in the world's bounds is free in :meth:`World.cube`. Errors: :class:`~occdiff.shared.errors.DataError`.

Writers for tests and exports: :func:`write_pcd`, :func:`write_ply`.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import DataError
from occdiff.sim.world import ChunkedGrid, World

__all__ = ["RESAMPLE_RULES", "OctoMapLeaves", "derive_plan", "leaf_boxes", "load_world", "octomap_world",
           "read_octomap", "read_octomap_leaves", "read_pcd", "read_ply", "write_pcd", "write_ply",
           "world_from_points"]

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

# ---- PCD and PLY (pypcd4, plyfile) -----------------------------------------------------------------

def _library_error(path: str | os.PathLike[str], what: str, exc: Exception) -> DataError:
    """A :class:`DataError` naming the file and what the reader library found wrong, in one line."""
    errors = getattr(exc, "errors", None)  # pydantic's ValidationError (pypcd4's header model)
    if callable(errors):
        try:
            detail = "; ".join(f"{'.'.join(str(x) for x in e.get('loc', ())) or 'header'}: {e.get('msg', '')}"
                               for e in errors())
        except Exception:  # pragma: no cover - a ValidationError-like object without the usual fields
            detail = str(exc).splitlines()[0]
    elif isinstance(exc, ValueError) and "buffer size" in str(exc):
        detail = "the data is shorter than the header's points need: truncated?"
    else:
        detail = " ".join(str(exc).split()) or type(exc).__name__
    return DataError(f"{path}: not a readable {what} file ({detail})")


def read_pcd(path: str | os.PathLike[str]) -> FloatArray:
    """x, y, z of a PCD file (``DATA ascii``, ``binary`` or ``binary_compressed``; other fields ignored) as
    ``(N, 3)`` float64 metres, NaN points dropped. Read with pypcd4."""
    from pypcd4 import PointCloud

    if not Path(path).is_file():
        raise DataError(f"{path}: no such PCD file")
    try:
        pc = PointCloud.from_path(path)
    except Exception as exc:  # pydantic ValidationError (header), ValueError / lzf errors (data)
        raise _library_error(path, "PCD", exc) from None
    for axis in "xyz":
        if axis not in pc.fields:
            raise DataError(f"{path}: PCD has no {axis!r} field (fields {list(pc.fields)})")
    try:
        pts = np.asarray(pc.numpy(("x", "y", "z")), dtype=np.float64).reshape(-1, 3)
    except Exception as exc:
        raise _library_error(path, "PCD", exc) from None
    return pts[np.all(np.isfinite(pts), axis=1)]


def write_pcd(path: str | os.PathLike[str], points: npt.ArrayLike, *, binary: bool = True) -> None:
    """Write ``(N, 3)`` points as a PCD v0.7 file (float32 x y z), binary or ascii (pypcd4)."""
    from pypcd4 import Encoding, PointCloud

    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    PointCloud.from_xyz_points(p).save(path, encoding=Encoding.BINARY if binary else Encoding.ASCII)


def read_ply(path: str | os.PathLike[str]) -> FloatArray:
    """x, y, z of a PLY file's ``vertex`` element (ascii or binary, either byte order) as ``(N, 3)``
    float64. Read with plyfile."""
    from plyfile import PlyData

    if not Path(path).is_file():
        raise DataError(f"{path}: no such PLY file")
    try:
        ply = PlyData.read(str(path))
    except Exception as exc:  # plyfile's PlyParseError / PlyHeaderParseError, truncated data
        raise _library_error(path, "PLY", exc) from None
    if "vertex" not in ply:
        raise DataError(f"{path}: PLY has no vertex element (elements {[e.name for e in ply.elements]})")
    vert = ply["vertex"].data
    names = vert.dtype.names or ()
    for axis in "xyz":
        if axis not in names:
            raise DataError(f"{path}: PLY vertex has no {axis!r} property (properties {list(names)})")
    return np.stack([np.asarray(vert[a], dtype=np.float64) for a in "xyz"], axis=1)


def write_ply(path: str | os.PathLike[str], points: npt.ArrayLike, *, binary: bool = True) -> None:
    """Write ``(N, 3)`` points as a PLY file (float x y z), binary little-endian or ascii (plyfile)."""
    from plyfile import PlyData, PlyElement

    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    rec = np.empty(len(p), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    PlyData([PlyElement.describe(rec, "vertex")], text=not binary, byte_order="<").write(str(path))


# ---- OctoMap ---------------------------------------------------------------------------------------

Resample = Literal["centre", "any"]
RESAMPLE_RULES: dict[str, str] = {
    "centre": "a voxel takes a leaf where the voxel's centre lies in it, and a leaf smaller than a voxel "
              "goes to the voxel holding its centre",
    "any": "a voxel takes every leaf it overlaps",
}


@dataclass(frozen=True)
class OctoMapLeaves:
    """An OctoMap's leaves as voxel boxes on the ``voxel_size`` lattice.

    Attributes:
        occupied, free: ``(N, 2, 3)`` int64 half-open boxes ``[lo, hi)`` of lattice indices ``(i, j, k)``.
        resolution: the file's own finest cell edge, metres.
        voxel_size: the lattice's voxel edge, metres.
        resample: the rule that mapped leaves to voxels (:data:`RESAMPLE_RULES`).
        n_occupied_leaves, n_free_leaves: leaves read.
    """

    occupied: npt.NDArray[np.int64]
    free: npt.NDArray[np.int64]
    resolution: float
    voxel_size: float
    resample: str
    n_occupied_leaves: int
    n_free_leaves: int

    @property
    def resampled(self) -> bool:
        return not math.isclose(self.resolution, self.voxel_size, rel_tol=1e-6)


def leaf_boxes(lo: npt.ArrayLike, size: npt.ArrayLike, voxel_size: float,
               resample: Resample = "centre") -> npt.NDArray[np.int64]:
    """Lattice boxes ``(N, 2, 3)`` ``[lo, hi)`` of axis-aligned cubes with min corners ``lo`` ``(N, 3)``
    and edges ``size`` ``(N,)`` metres, by one of :data:`RESAMPLE_RULES` (per axis)."""
    a = np.asarray(lo, dtype=np.float64).reshape(-1, 3) / voxel_size
    e = a + np.asarray(size, dtype=np.float64).reshape(-1, 1) / voxel_size
    eps = 1e-6  # float32 leaf coordinates: edges within this of a voxel boundary count as on it
    if resample == "any":
        i0, i1 = np.floor(a + eps), np.ceil(e - eps)
    elif resample == "centre":
        i0, i1 = np.ceil(a - 0.5 - eps), np.ceil(e - 0.5 - eps)
        small = i1 <= i0  # no voxel centre inside: the voxel holding the leaf's centre
        c = np.floor((a + e) / 2)
        i0, i1 = np.where(small, c, i0), np.where(small, c + 1, i1)
    else:
        raise DataError(f"resample must be 'centre' or 'any', got {resample!r}", field="resample")
    return np.stack([i0, i1], axis=1).astype(np.int64)


def read_octomap_leaves(path: str | os.PathLike[str], voxel_size: float = 0.1, *,
                        resample: Resample = "centre") -> OctoMapLeaves:
    """Occupied and free leaves of an OctoMap ``.bt`` / ``.ot`` as voxel boxes (see :func:`leaf_boxes`)."""
    try:
        import pyoctomap
    except ImportError:
        raise DataError("reading OctoMap files needs pyoctomap: pip install 'occdiff[maps]'") from None
    if resample not in RESAMPLE_RULES:
        raise DataError(f"resample must be 'centre' or 'any', got {resample!r}", field="resample")
    p = str(path)
    if not Path(p).is_file():
        raise DataError(f"{p}: no such file")
    try:
        if p.endswith(".bt"):
            tree = pyoctomap.OcTree(0.1)
            if not tree.readBinary(p):
                raise DataError(f"{p}: pyoctomap could not read this .bt file")
        else:
            tree = pyoctomap.OcTree(0.1).read(p)
            if tree is None:
                raise DataError(f"{p}: pyoctomap could not read this .ot file")
    except DataError:
        raise
    except Exception as exc:  # pyoctomap raises assorted types on a bad file
        raise DataError(f"{p}: unreadable OctoMap file ({type(exc).__name__}: {exc})") from None
    res = float(tree.getResolution())
    centres: list[tuple[float, float, float]] = []
    sizes: list[float] = []
    occupied: list[bool] = []
    for it in tree.begin_leafs():
        centres.append(tuple(it.getCoordinate()))
        sizes.append(float(it.getSize()))
        occupied.append(bool(tree.isNodeOccupied(it.current_node)))
    occ = np.asarray(occupied, dtype=bool)
    if not occ.any():
        raise DataError(f"{p}: the OctoMap has no occupied leaves")
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    sz = np.asarray(sizes, dtype=np.float64)
    # iterator coordinates are float32: put each leaf's min corner back on the file's own lattice
    lo = np.round((c - sz[:, None] / 2) / res) * res
    boxes = leaf_boxes(lo, sz, voxel_size, resample)
    return OctoMapLeaves(boxes[occ], boxes[~occ], res, voxel_size, resample, int(occ.sum()), int((~occ).sum()))


def _box_voxels(boxes: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    """Every lattice voxel ``(M, 3)`` of ``boxes`` ``(N, 2, 3)``."""
    ext = boxes[:, 1] - boxes[:, 0]
    out = []
    for shape in np.unique(ext, axis=0):
        b = boxes[np.all(ext == shape, axis=1), 0]
        g = np.stack(np.meshgrid(*[np.arange(int(n)) for n in shape], indexing="ij"), axis=-1).reshape(-1, 3)
        out.append((b[:, None, :] + g[None, :, :]).reshape(-1, 3))
    return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)


def _paint(grid: ChunkedGrid, boxes: npt.NDArray[np.int64]) -> None:
    """Mark ``boxes`` in ``grid``: small ones voxel by voxel at once, large ones box by box."""
    vol = np.prod(boxes[:, 1] - boxes[:, 0], axis=1)
    small = vol <= 64
    grid.paint_voxels(_box_voxels(boxes[small]))
    for b in boxes[~small]:
        grid.paint_box(int(b[0, 0]), int(b[1, 0]), int(b[0, 1]), int(b[1, 1]), int(b[0, 2]), int(b[1, 2]))


def octomap_world(name: str, leaves: OctoMapLeaves, *, margin: int = 36) -> World:
    """A world of an OctoMap's leaves: its occupied voxels, and its free leaves as :attr:`World.free`
    (voxels neither occupied nor free by the file are unknown). A file without free leaves (occupied
    cells only) says nothing of free space: every other voxel in the bounds is free, as for point
    clouds. ``meta["resampling"]`` says how it was read."""
    every = np.concatenate([leaves.occupied, leaves.free]) if len(leaves.free) else leaves.occupied
    lo = every[:, 0].min(axis=0) - margin
    hi = every[:, 1].max(axis=0) + margin
    shape = tuple(int(v) for v in hi - lo)
    grid = ChunkedGrid(tuple(int(v) for v in lo), shape)  # type: ignore[arg-type]
    _paint(grid, leaves.occupied)
    w = World.from_grid(name, grid, voxel_size=leaves.voxel_size)
    if len(leaves.free):
        free_grid = ChunkedGrid(tuple(int(v) for v in lo), shape)  # type: ignore[arg-type]
        _paint(free_grid, leaves.free)
        w.free = World.from_grid(f"{name} (free)", free_grid, voxel_size=leaves.voxel_size)
    n_free = w.free.n_occupied if w.free is not None else 0
    w.meta = {**w.meta, "resampling": {
        "file_resolution_m": leaves.resolution, "voxel_size_m": leaves.voxel_size, "rule": leaves.resample,
        "resampled": leaves.resampled, "occupied_leaves": leaves.n_occupied_leaves,
        "free_leaves": leaves.n_free_leaves, "occupied_voxels": w.n_occupied,
        "free_voxels": n_free if w.free is not None else None,
        "message": _resampling_message(name, leaves, w.n_occupied, n_free if w.free is not None else None)}}
    return w


def _resampling_message(name: str, leaves: OctoMapLeaves, n_occ: int, n_free: int | None) -> str:
    how = (f"resampled from its {leaves.resolution:g} m cells onto the {leaves.voxel_size:g} m grid by "
           f"'{leaves.resample}' ({RESAMPLE_RULES[leaves.resample]})" if leaves.resampled
           else f"read on its own {leaves.resolution:g} m grid")
    free = (f"{leaves.n_free_leaves} free leaves -> {n_free} free voxels (the rest unknown)" if n_free is not None
            else "no free leaves (every other voxel in the bounds counts as free)")
    return f"{name}: OctoMap {how}: {leaves.n_occupied_leaves} occupied leaves -> {n_occ} occupied voxels, {free}"


def read_octomap(path: str | os.PathLike[str], voxel_size: float = 0.1, *,
                 resample: Resample = "centre") -> npt.NDArray[np.int64]:
    """Occupied voxels ``(N, 3)`` int64 on the ``voxel_size`` lattice from an OctoMap ``.bt`` / ``.ot``."""
    leaves = read_octomap_leaves(path, voxel_size, resample=resample)
    return np.unique(_box_voxels(leaves.occupied), axis=0)


# ---- worlds ----------------------------------------------------------------------------------------

def derive_plan(world: World, *, body: tuple[float, float] = (0.2, 1.6)) -> World:
    """Give a loaded world a navigable plan: the dominant floor layer (the top one of a thicker slab) and
    the columns with a floor voxel there and nothing from ``body[0]`` to ``body[1]`` metres above it. The
    voxel under the floor's surface becomes unknown truth (:attr:`World.hide_under_floor`). Returns the
    world (modified)."""
    v = world.occupied_voxels()
    k = v[:, 2]
    layers, counts = np.unique(k, return_counts=True)
    # the floor: the lowest layer holding at least half as many voxels as the fullest one, and the layers
    # as heavy right above it (a slab two voxels thick): its top one is the surface the robot stands on
    heavy = counts >= counts.max() * 0.5
    at = int(np.nonzero(heavy)[0][0])
    while at + 1 < len(layers) and heavy[at + 1] and layers[at + 1] == layers[at] + 1:
        at += 1
    floor_k = int(layers[at])
    lo, hi = np.asarray(world.lo), np.asarray(world.hi)
    shape2 = tuple(int(x) for x in hi[:2] - lo[:2])
    has_floor = np.zeros(shape2, dtype=bool)
    blocked = np.zeros(shape2, dtype=bool)
    ij = v[:, :2] - lo[:2]
    f = np.abs(k - floor_k) <= 1
    has_floor[ij[f, 0], ij[f, 1]] = True
    vs = world.voxel_size
    b = (k > floor_k + int(round(body[0] / vs))) & (k <= floor_k + int(round(body[1] / vs)))
    blocked[ij[b, 0], ij[b, 1]] = True
    world.free_2d = has_floor & ~blocked
    world.floor_z = (floor_k + 1) * vs
    world.hide_under_floor = True
    world.meta = {**world.meta, "plan": "derived", "floor_k": floor_k}
    return world


def world_from_points(name: str, points: npt.ArrayLike, *, voxel_size: float = 0.1, margin: int = 36,
                      plan: bool = True) -> World:
    """A world whose occupied voxels are the cells of ``points`` ``(N, 3)`` metres on the lattice."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        raise DataError(f"{name}: no finite points")
    ijk = np.unique(np.floor(p / voxel_size).astype(np.int64), axis=0)
    w = World.from_voxels(name, ijk, voxel_size=voxel_size, margin=margin)
    return derive_plan(w) if plan else w


def load_world(path: str | os.PathLike[str], *, voxel_size: float = 0.1, plan: bool = True,
               resample: Resample = "centre") -> World:
    """A :class:`World` from a map file (see the module docstring), resampled to ``voxel_size`` metres
    (OctoMaps by ``resample``, :data:`RESAMPLE_RULES`; ``world.meta["resampling"]["message"]`` says how)."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such map file")
    suffix = p.suffix.lower()
    try:
        if suffix in (".bt", ".ot"):
            w = octomap_world(p.name, read_octomap_leaves(p, voxel_size, resample=resample))
            log.info("%s", w.meta["resampling"]["message"])
            return derive_plan(w) if plan else w
        if suffix == ".pcd":
            pts = read_pcd(p)
        elif suffix == ".ply":
            pts = read_ply(p)
        elif suffix == ".npy":
            pts = np.load(p, allow_pickle=False)
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise DataError(f"{p}: .npy points must be (N, 3), got {pts.shape}")
        else:
            raise DataError(f"{p}: unknown map format {suffix!r} (use .bt, .ot, .pcd, .ply or .npy)")
    except (OSError, ValueError) as exc:
        raise DataError(f"{p}: unreadable map file ({exc})") from None
    return world_from_points(p.name, pts, voxel_size=voxel_size, plan=plan)

