"""Reference OctoMap (pyoctomap) helpers for the map tests: leaf voxels and their log-odds as sorted
arrays, so that two maps compare with one ``np.array_equal``."""

from __future__ import annotations

import numpy as np
import pyoctomap

from occdiff.client.mapping import OccupancyMap


def encode(ijk: np.ndarray) -> np.ndarray:
    v = np.asarray(ijk, dtype=np.int64).reshape(-1, 3) + (1 << 20)
    return (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]


def _sorted(ijk: np.ndarray, vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keys = encode(ijk)
    order = np.argsort(keys, kind="stable")
    return keys[order], np.asarray(vals, dtype=np.float32)[order]


def octomap_voxels(tree: pyoctomap.OcTree) -> tuple[np.ndarray, np.ndarray]:
    """Every leaf voxel of ``tree`` (pruned leaves expanded): sorted voxel keys and float32 log-odds.

    pyoctomap's iterator coordinates are float32: the lattice index is recovered by rounding, not flooring.
    """
    res = tree.getResolution()
    rows = [(*leaf.getCoordinate(), leaf.getSize(), leaf.current_node.getLogOdds()) for leaf in tree.begin_leafs()]
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 5)
    n = np.rint(a[:, 3] / res).astype(np.int64)
    base = np.floor((a[:, :3] - a[:, 3:4] / 2) / res + 0.5).astype(np.int64)
    ijk, vals = [base[n == 1]], [a[n == 1, 4]]
    for j in np.flatnonzero(n > 1):  # pruned inner nodes: n^3 voxels of one value
        g = np.stack(np.meshgrid(*(np.arange(n[j]),) * 3, indexing="ij"), -1).reshape(-1, 3)
        ijk.append(base[j] + g)
        vals.append(np.full(len(g), a[j, 4]))
    return _sorted(np.concatenate(ijk), np.concatenate(vals))


def map_voxels(m: OccupancyMap, layer: str = "sensor") -> tuple[np.ndarray, np.ndarray]:
    """Every observed voxel of ``m``: sorted voxel keys and float32 log-odds in ``layer``."""
    ijk = m.observed_voxels()
    vals, _ = m.log_odds(ijk, layer)  # type: ignore[arg-type]
    return _sorted(ijk, vals)


def same(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    """Same voxels with bit-identical log-odds."""
    return np.array_equal(a[0], b[0]) and np.array_equal(a[1].view(np.int32), b[1].view(np.int32))


def octomap_insert(tree: pyoctomap.OcTree, points: np.ndarray, origin: np.ndarray, max_range: float | None,
                   *, discretize: bool = False, lazy_eval: bool = False) -> None:
    pts = np.ascontiguousarray(points[np.isfinite(points).all(axis=1)], dtype=np.float64)
    tree.insertPointCloud(pts, np.asarray(origin, dtype=np.float64), max_range=-1.0 if max_range is None else max_range,
                          discretize=discretize, lazy_eval=lazy_eval)
