"""Worlds from map files, resampled onto the 0.1 m lattice, so every later step runs on real maps too.

``load_world(path) -> World`` by suffix:

- ``.bt`` / ``.ot``: OctoMap binary / full trees via pyoctomap (the ``maps`` extra, imported only here);
  occupied leaves are kept, a leaf larger than a voxel fills every voxel it covers.
- ``.pcd``: PCL point clouds, ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF), fields x y z
  (others ignored), NaN points dropped.
- ``.ply``: ``ascii``, ``binary_little_endian`` and ``binary_big_endian``, the ``vertex`` element's x y z.
- ``.npy``: an ``(N, 3)`` array of points in metres.

Points become the occupied voxels ``floor(p / voxel_size)``. Loaded worlds get a navigable plan derived
from the map (:func:`derive_plan`): the dominant floor height, and the columns that have floor and nothing
in the robot's body height above it. Everything else in the world's bounds is free in :meth:`World.cube`
(a map file says nothing about the space it missed). Errors: :class:`~occdiff.shared.errors.DataError`.

Writers for tests and exports: :func:`write_pcd`, :func:`write_ply`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import DataError
from occdiff.sim.world import World

__all__ = ["derive_plan", "load_world", "read_octomap", "read_pcd", "read_ply", "write_pcd", "write_ply",
           "world_from_points"]

FloatArray = npt.NDArray[np.float64]

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


# ---- PCD ------------------------------------------------------------------------------------------

def _lzf_decompress(src: bytes, size: int) -> bytes:
    """LZF (liblzf) decompression, as PCL's ``binary_compressed`` uses it."""
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            ln = ctrl + 1
            if i + ln > n:
                raise DataError("PCD: corrupt LZF data (literal past the end)")
            out += src[i:i + ln]
            i += ln
        else:  # back reference
            ln = ctrl >> 5
            if ln == 7:
                if i >= n:
                    raise DataError("PCD: corrupt LZF data")
                ln += src[i]
                i += 1
            if i >= n:
                raise DataError("PCD: corrupt LZF data")
            ref = len(out) - ((ctrl & 0x1F) << 8) - src[i] - 1
            i += 1
            if ref < 0:
                raise DataError("PCD: corrupt LZF data (reference before the start)")
            for _ in range(ln + 2):  # may overlap itself: byte by byte
                out.append(out[ref])
                ref += 1
    if len(out) != size:
        raise DataError(f"PCD: LZF data decompressed to {len(out)} bytes, header says {size}")
    return bytes(out)


def read_pcd(path: str | os.PathLike[str]) -> FloatArray:
    """x, y, z of a PCD file as ``(N, 3)`` float64 metres (NaN points dropped)."""
    raw = Path(path).read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise DataError(f"{path}: PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = [v.upper() for v in header["TYPE"]]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        n = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        mode = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise DataError(f"{path}: bad PCD header ({exc})") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise DataError(f"{path}: PCD FIELDS/SIZE/TYPE/COUNT lengths differ")
    for axis in "xyz":
        if axis not in fields:
            raise DataError(f"{path}: PCD has no {axis!r} field (fields {fields})")
    try:
        dts = [np.dtype(_PCD_TYPES[(t, s)]) for t, s in zip(types, sizes, strict=True)]
    except KeyError:
        raise DataError(f"{path}: unsupported PCD TYPE/SIZE {list(zip(types, sizes, strict=True))}") from None
    cols = {}
    if mode == "ascii":
        text = raw[pos:].decode("ascii", errors="replace").split()
        width = sum(counts)
        if len(text) < n * width:
            raise DataError(f"{path}: PCD ascii data has {len(text)} values, {n} points x {width} need more")
        try:
            arr = np.asarray(text[: n * width], dtype=np.float64).reshape(n, width)
        except ValueError as exc:
            raise DataError(f"{path}: PCD ascii data is not numeric ({exc})") from None
        off = 0
        for f, c in zip(fields, counts, strict=True):
            cols[f] = arr[:, off]
            off += c
    elif mode == "binary":
        dt = np.dtype([(f"{f}_{k}", "<" + d.str[1:]) for f, d, c in zip(fields, dts, counts, strict=True)
                       for k in range(c)])
        if len(raw) - pos < n * dt.itemsize:
            raise DataError(f"{path}: PCD binary data is {len(raw) - pos} bytes, {n} points need {n * dt.itemsize}")
        rec = np.frombuffer(raw, dtype=dt, count=n, offset=pos)
        cols = {f: rec[f"{f}_0"].astype(np.float64) for f in "xyz"}
    elif mode == "binary_compressed":
        if len(raw) - pos < 8:
            raise DataError(f"{path}: PCD binary_compressed data truncated")
        csize, usize = np.frombuffer(raw, dtype="<u4", count=2, offset=pos)
        data = _lzf_decompress(raw[pos + 8:pos + 8 + int(csize)], int(usize))
        off = 0
        for f, d, c in zip(fields, dts, counts, strict=True):
            nbytes = n * c * d.itemsize
            block = np.frombuffer(data, dtype="<" + d.str[1:], count=n * c, offset=off).reshape(n, c) \
                if off + nbytes <= len(data) else None
            if block is None:
                raise DataError(f"{path}: PCD binary_compressed field {f!r} past the end of the data")
            cols[f] = block[:, 0].astype(np.float64)
            off += nbytes
    else:
        raise DataError(f"{path}: unknown PCD DATA mode {mode!r} (ascii, binary, binary_compressed)")
    pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)
    return pts[np.all(np.isfinite(pts), axis=1)]


def write_pcd(path: str | os.PathLike[str], points: npt.ArrayLike, *, binary: bool = True) -> None:
    """Write ``(N, 3)`` points as a PCD v0.7 file (float32 x y z), binary or ascii."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    head = (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\n"
            f"COUNT 1 1 1\nWIDTH {len(p)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(p)}\n"
            f"DATA {'binary' if binary else 'ascii'}\n")
    with open(path, "wb") as f:
        f.write(head.encode("ascii"))
        if binary:
            f.write(p.astype("<f4").tobytes())
        else:
            f.write("".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in p).encode("ascii"))


# ---- PLY ------------------------------------------------------------------------------------------

def read_ply(path: str | os.PathLike[str]) -> FloatArray:
    """x, y, z of a PLY file's ``vertex`` element as ``(N, 3)`` float64."""
    raw = Path(path).read_bytes()
    if not raw.startswith(b"ply"):
        raise DataError(f"{path}: not a PLY file (no 'ply' magic)")
    end = raw.find(b"end_header")
    if end < 0:
        raise DataError(f"{path}: PLY header has no end_header")
    body = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[dict[str, Any]] = []
    for line in lines:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            elements.append({"name": parts[1], "count": int(parts[2]), "props": []})
        elif parts[0] == "property":
            if not elements:
                raise DataError(f"{path}: PLY property before any element")
            if parts[1] == "list":
                elements[-1]["props"].append(("list", parts[2], parts[3], parts[4]))
            else:
                if parts[1] not in _PLY_TYPES:
                    raise DataError(f"{path}: unknown PLY property type {parts[1]!r}")
                elements[-1]["props"].append((parts[2], parts[1]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise DataError(f"{path}: unsupported PLY format {fmt!r}")
    vert = next((e for e in elements if e["name"] == "vertex"), None)
    if vert is None:
        raise DataError(f"{path}: PLY has no vertex element")
    names = [p[0] for p in vert["props"]]
    for axis in "xyz":
        if axis not in names:
            raise DataError(f"{path}: PLY vertex has no {axis!r} property")
    if fmt == "ascii":
        text = raw[body:].decode("ascii", errors="replace").splitlines()
        row = 0
        for e in elements:
            if e is vert:
                try:
                    arr = np.asarray([t.split()[: len(names)] for t in text[row:row + e["count"]]], dtype=np.float64)
                except ValueError as exc:
                    raise DataError(f"{path}: PLY ascii vertex data is not numeric ({exc})") from None
                if arr.shape != (e["count"], len(names)):
                    raise DataError(f"{path}: PLY ascii vertex data has shape {arr.shape}")
                return np.stack([arr[:, names.index(a)] for a in "xyz"], axis=1)
            row += e["count"]
    order = "<" if fmt == "binary_little_endian" else ">"
    off = body
    for e in elements:
        if any(p[0] == "list" for p in e["props"]):
            if e is vert:
                raise DataError(f"{path}: PLY vertex element with list properties is not supported")
            raise DataError(f"{path}: PLY element {e['name']!r} with list properties precedes the vertices")
        dt = np.dtype([(p[0], order + _PLY_TYPES[p[1]]) for p in e["props"]])
        if e is vert:
            if len(raw) - off < e["count"] * dt.itemsize:
                raise DataError(f"{path}: PLY binary vertex data truncated")
            rec = np.frombuffer(raw, dtype=dt, count=e["count"], offset=off)
            return np.stack([rec[a].astype(np.float64) for a in "xyz"], axis=1)
        off += e["count"] * dt.itemsize
    raise DataError(f"{path}: PLY vertex element not found")  # pragma: no cover - vert is in elements


def write_ply(path: str | os.PathLike[str], points: npt.ArrayLike, *, binary: bool = True) -> None:
    """Write ``(N, 3)`` points as a PLY file (float x y z), binary little-endian or ascii."""
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    head = (f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\nelement vertex {len(p)}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n")
    with open(path, "wb") as f:
        f.write(head.encode("ascii"))
        if binary:
            f.write(p.astype("<f4").tobytes())
        else:
            f.write("".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in p).encode("ascii"))


# ---- OctoMap ---------------------------------------------------------------------------------------

def read_octomap(path: str | os.PathLike[str], voxel_size: float = 0.1) -> npt.NDArray[np.int64]:
    """Occupied voxels ``(N, 3)`` int64 on the ``voxel_size`` lattice from an OctoMap ``.bt`` / ``.ot``."""
    try:
        import pyoctomap
    except ImportError:
        raise DataError("reading OctoMap files needs pyoctomap: pip install 'occdiff[maps]'") from None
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
    out: list[npt.NDArray[np.int64]] = []
    for it in tree.begin_leafs():
        if not tree.isNodeOccupied(it.current_node):
            continue
        # iterator coordinates are float32: round to the lattice, never floor the centre directly
        c = np.asarray(it.getCoordinate(), dtype=np.float64)
        s = float(it.getSize())
        if s <= voxel_size * 1.0001:
            out.append(np.floor(c / voxel_size + 1e-6).astype(np.int64)[None, :])
            continue
        lo = np.round((c - s / 2) / voxel_size).astype(np.int64)
        n = int(round(s / voxel_size))
        g = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
        out.append(lo + g)
    if not out:
        raise DataError(f"{p}: the OctoMap has no occupied leaves")
    return np.unique(np.concatenate(out), axis=0)


# ---- worlds ----------------------------------------------------------------------------------------

def derive_plan(world: World, *, body: tuple[float, float] = (0.2, 1.6)) -> World:
    """Give a loaded world a navigable plan: the dominant floor layer and the columns with a floor voxel
    there and nothing from ``body[0]`` to ``body[1]`` metres above it. Returns the world (modified)."""
    v = world.occupied_voxels()
    k = v[:, 2]
    layers, counts = np.unique(k, return_counts=True)
    # the floor: the lowest layer holding at least half as many voxels as the fullest one
    floor_k = int(layers[np.nonzero(counts >= counts.max() * 0.5)[0][0]])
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


def load_world(path: str | os.PathLike[str], *, voxel_size: float = 0.1, plan: bool = True) -> World:
    """A :class:`World` from a map file (see the module docstring), resampled to ``voxel_size`` metres."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such map file")
    suffix = p.suffix.lower()
    try:
        if suffix in (".bt", ".ot"):
            ijk = read_octomap(p, voxel_size)
            w = World.from_voxels(p.name, ijk, voxel_size=voxel_size, margin=36)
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

