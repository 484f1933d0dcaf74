"""Exports of an :class:`~occdiff.client.mapping.map.OccupancyMap`: OctoMap files (via pyoctomap, the
``maps`` extra) and PLY point clouds of occupied voxel centres.

OctoMap export builds a fresh ``pyoctomap.OcTree`` with the map's resolution and sensor model and
sets every known voxel's log-odds exactly (a new node starts at 0, so adding the value sets it).
pyoctomap's ``writeBinary`` turns a tree to maximum likelihood in place; the tree here is a
throw-away copy, so the map itself is never touched.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from occdiff.client.mapping.storage import OBSERVED, OSMM, PREDICTED
from occdiff.shared.errors import ConfigError, DataError

if TYPE_CHECKING:
    from occdiff.client.mapping.map import OccupancyMap, View

__all__ = ["GREEN", "RED", "to_octree", "write_octomap", "write_ply"]

GREEN = (40, 180, 60)  # observed occupied (the paper's figures)
RED = (220, 40, 40)  # predicted occupied, never observed


def _known_log_odds(m: OccupancyMap, view: View) -> tuple[np.ndarray, np.ndarray]:
    """Lattice indices (M, 3) and float32 log-odds (M,) of every voxel ``view`` knows."""
    st, u = m.store, m.store.used()
    fl = st.flags[u]
    obs = (fl & OBSERVED) != 0
    if view == "sensor":
        flat = np.flatnonzero(obs)
        return st.lattice_of(flat), st.sensor[u][flat]
    m._view_code(view)
    osmm = ~obs & ((fl & OSMM) != 0)
    pred = ~obs & ~osmm & ((fl & PREDICTED) != 0)
    flat = np.flatnonzero(obs | pred | osmm)
    vals = st.merged[u][flat].copy()
    vals[osmm[flat]] = m.sensor.clamp_max_log  # "set to 1", as close as OctoMap's clamping allows
    return st.lattice_of(flat), vals


def to_octree(m: OccupancyMap, view: View = "sensor") -> Any:
    """A ``pyoctomap.OcTree`` holding the known voxels of ``view`` with their exact log-odds."""
    try:
        import pyoctomap
    except ModuleNotFoundError:
        raise ConfigError("OctoMap export needs pyoctomap: pip install 'occdiff[maps]'", field="pyoctomap") from None
    tree = pyoctomap.OcTree(m.resolution)
    s = m.sensor
    tree.setProbHit(s.prob_hit)
    tree.setProbMiss(s.prob_miss)
    tree.setClampingThresMin(s.clamp_min)
    tree.setClampingThresMax(s.clamp_max)
    tree.setOccupancyThres(s.occupancy_threshold)
    ijk, vals = _known_log_odds(m, view)
    centers = m.voxel_center(ijk)
    # one call per distinct value: log-odds are sums of a few increments, so there are few of them
    uniq, inv = np.unique(vals, return_inverse=True)
    order = np.argsort(inv, kind="stable")
    bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
    for j, value in enumerate(uniq):
        rows = centers[order[bounds[j]:bounds[j + 1]]]
        tree.updateNodes(rows, float(value), True)
    tree.updateInnerOccupancy()
    return tree


def write_octomap(m: OccupancyMap, path: str | Path, view: View = "sensor") -> Path:
    """Write ``.bt`` (binary occupied/free) or ``.ot`` (full, with log-odds) by the path's suffix."""
    p = Path(path)
    if p.suffix not in (".bt", ".ot"):
        raise ConfigError(f"OctoMap files end in .bt or .ot, got {p.name!r}", field="path")
    tree = to_octree(m, view)
    ok = tree.writeBinary(str(p)) if p.suffix == ".bt" else tree.write(str(p))
    if not ok:
        raise DataError(f"pyoctomap could not write {p}", field="path")
    return p


def write_ply(m: OccupancyMap, path: str | Path, view: View = "merged") -> Path:
    """Binary little-endian PLY of occupied voxel centres (metres, map frame) with RGB colours:
    observed voxels :data:`GREEN`, never-observed (predicted) ones :data:`RED`."""
    p = Path(path)
    occ = m.occupied_voxels(view)
    observed = m.is_observed(m.voxel_center(occ)) if len(occ) else np.zeros(0, dtype=bool)
    rec = np.zeros(len(occ), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    c = m.voxel_center(occ)
    rec["x"], rec["y"], rec["z"] = c[:, 0], c[:, 1], c[:, 2]
    colours = np.where(observed[:, None], np.array(GREEN), np.array(RED)).astype(np.uint8)
    rec["red"], rec["green"], rec["blue"] = colours[:, 0], colours[:, 1], colours[:, 2]
    header = ("ply\nformat binary_little_endian 1.0\ncomment occdiff occupied voxel centres, metres, map frame\n"
              f"element vertex {len(rec)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    try:
        with open(p, "wb") as fh:
            fh.write(header.encode("ascii"))
            fh.write(rec.tobytes())
    except OSError as exc:
        raise DataError(f"could not write {p}: {exc}", field="path") from None
    return p
