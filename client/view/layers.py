"""What the live view shows, as plain arrays: the robot loop's state mapped onto layers (positions in
metres, RGB colours, labels), with no viewer involved, so the mapping is tested on its own.

Colours follow the report's pictures (:mod:`occdiff.client.render`): observed occupied voxels green
(darker low, lighter high), predicted occupied voxels red (light at the occupancy threshold, deep
red at probability 1), frontiers yellow, the frontier search's other vertices gray, the trajectory
purple, robot-centric cubes blue and frontier-centric cubes orange.

A layer holding more than ``max_points`` voxels is thinned to ``max_points`` evenly spread ones
(:func:`thin`); :attr:`Layer.total` keeps the count before thinning.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["CUBE_COLORS", "FRONTIER_COLOR", "TRAJECTORY_COLOR", "VERTEX_COLOR", "Boxes", "Layer", "MapLayers",
           "cube_boxes", "frontier_layers", "map_layers", "observed_colors", "predicted_colors", "round_metrics",
           "thin"]

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]

DARK_GREEN = np.array([20, 110, 40], dtype=np.float64)
LIGHT_GREEN = np.array([150, 220, 130], dtype=np.float64)
LIGHT_RED = np.array([255, 185, 170], dtype=np.float64)
DEEP_RED = np.array([190, 0, 10], dtype=np.float64)
FRONTIER_COLOR = (255, 215, 0)
VERTEX_COLOR = (140, 140, 140)
TRAJECTORY_COLOR = (123, 44, 191)
CUBE_COLORS = {"rc": (40, 110, 255), "fc": (255, 140, 0)}


@dataclass
class Layer:
    """Points of one kind: ``positions (N, 3)`` metres, ``colors (N, 3)`` uint8 RGB; ``total`` is how
    many there were before :func:`thin`; ``values (N,)`` what shaded them (probability, height)."""

    positions: F64
    colors: U8
    total: int
    values: F64 = field(default_factory=lambda: np.zeros(0))

    @property
    def shown(self) -> int:
        return len(self.positions)


@dataclass
class Boxes:
    """Axis-aligned boxes: ``mins`` and ``sizes`` ``(B, 3)`` metres, colours and labels."""

    mins: F64
    sizes: F64
    colors: U8
    labels: list[str]


@dataclass
class MapLayers:
    """The map as the view shows it: ``observed`` (occupied in the sensor map) and ``predicted``
    (never observed, occupied in the merged map) voxel centres, and the voxel edge."""

    observed: Layer
    predicted: Layer
    resolution: float


def thin(n: int, max_points: int) -> npt.NDArray[np.int64] | None:
    """Indices of ``max_points`` of ``n`` items spread evenly over them (first and last kept), or None
    when ``n`` fits."""
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    if n <= max_points:
        return None
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))


def _ramp(a: F64, b: F64) -> U8:
    """256 colours from ``a`` to ``b``."""
    t = np.linspace(0.0, 1.0, 256)[:, None]
    return np.rint(a[None, :] * (1.0 - t) + b[None, :] * t).astype(np.uint8)


GREENS = _ramp(DARK_GREEN, LIGHT_GREEN)
REDS = _ramp(LIGHT_RED, DEEP_RED)


def _shade(ramp: U8, t: Any) -> U8:
    """``ramp``'s colour at each ``t`` in [0, 1] (clipped; 256 levels: a table lookup, not arithmetic per voxel)."""
    t = np.asarray(t, dtype=np.float64)
    out: U8 = ramp[np.rint(np.clip(t, 0.0, 1.0) * 255.0).astype(np.intp)]
    return out


def observed_colors(z: Any) -> U8:
    """Greens by height: dark at the lowest voxel, light at the highest."""
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    if z.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    span = float(z.max() - z.min())
    t = (z - z.min()) / span if span > 0 else np.zeros_like(z)
    return _shade(GREENS, t)


def predicted_colors(probability: Any, threshold: float = 0.5) -> U8:
    """Reds by occupancy probability: light at ``threshold``, deep red at 1."""
    p = np.asarray(probability, dtype=np.float64).reshape(-1)
    t = (p - threshold) / (1.0 - threshold) if threshold < 1.0 else np.ones_like(p)
    return _shade(REDS, t)


def _points(centres: F64, total: int, colors: U8, values: F64) -> Layer:
    return Layer(np.ascontiguousarray(centres, dtype=np.float64), np.ascontiguousarray(colors), total, values)


def map_layers(occupancy_map: Any, *, max_points: int, predicted: bool = True) -> MapLayers:
    """The observed and predicted layers of an :class:`~occdiff.client.mapping.map.OccupancyMap`:
    observed voxels from the sensor view, predicted ones (never observed, occupied in the merged view)
    shaded by their merged probability. Each layer is thinned to ``max_points``. ``predicted=False``
    skips the predicted layer's search (a map nothing was merged into has none)."""
    m = occupancy_map
    threshold = float(m.sensor.occupancy_threshold)
    obs = m.occupied_voxels("sensor")
    total_obs = len(obs)
    keep = thin(total_obs, max_points)
    if keep is not None:
        obs = obs[keep]
    oc = m.voxel_center(obs) if len(obs) else np.zeros((0, 3))
    pred = m.predicted_voxels() if predicted else np.zeros((0, 3), dtype=np.int64)
    total_pred = len(pred)
    keep = thin(total_pred, max_points)
    if keep is not None:
        pred = pred[keep]
    pc = m.voxel_center(pred) if len(pred) else np.zeros((0, 3))
    prob = m.probability(pc, "merged") if len(pc) else np.zeros(0)
    return MapLayers(_points(oc, total_obs, observed_colors(oc[:, 2]), oc[:, 2].copy()),
                     _points(pc, total_pred, predicted_colors(prob, threshold), np.asarray(prob, dtype=np.float64)),
                     float(m.resolution))


def frontier_layers(frontiers: Any) -> tuple[Layer, Layer]:
    """``(selected frontiers, the search's other vertices)`` of a
    :class:`~occdiff.client.frontiers.FrontierResult` (empty layers for None)."""
    if frontiers is None:
        empty = np.zeros((0, 3))
        return (_points(empty, 0, np.zeros((0, 3), np.uint8), np.zeros(0)),
                _points(empty, 0, np.zeros((0, 3), np.uint8), np.zeros(0)))
    pos = np.asarray(frontiers.positions, dtype=np.float64).reshape(-1, 3)
    verts = np.asarray(frontiers.vertices, dtype=np.float64).reshape(-1, 3)
    sel = np.asarray(getattr(frontiers, "is_frontier", np.zeros(len(verts), bool)), dtype=bool)
    others = verts[~sel] if sel.shape == (len(verts),) else verts
    return (_points(pos, len(pos), np.tile(np.array(FRONTIER_COLOR, np.uint8), (len(pos), 1)), np.zeros(len(pos))),
            _points(others, len(others), np.tile(np.array(VERTEX_COLOR, np.uint8), (len(others), 1)), np.zeros(len(others))))


def cube_boxes(cubes: Iterable[tuple[Sequence[int], Sequence[int], str]], resolution: float) -> Boxes:
    """The cubes of a round, ``(origin (ix, iy, iz), shape (nz, nx, ny), kind)`` in lattice units, as
    boxes in metres (kind ``rc`` blue, ``fc`` orange)."""
    mins, sizes, colors, labels = [], [], [], []
    for origin, shape, kind in cubes:
        nz, nx, ny = (int(v) for v in shape)
        mins.append(np.asarray(origin, dtype=np.float64) * resolution)
        sizes.append(np.array([nx, ny, nz], dtype=np.float64) * resolution)
        colors.append(CUBE_COLORS.get(kind, (200, 200, 200)))
        labels.append(kind)
    return Boxes(np.array(mins).reshape(-1, 3), np.array(sizes).reshape(-1, 3),
                 np.array(colors, dtype=np.uint8).reshape(-1, 3), labels)


def round_metrics(records: Iterable[Any], primary: str) -> dict[str, float]:
    """Scalars of one round from its :class:`~occdiff.client.robot.PredictionRecord` s: requests,
    how many merged and failed, the median and longest latency (s) of those merged, and the voxels
    they changed in the ``primary`` map."""
    recs = list(records)
    ok = [r for r in recs if r.ok]
    lat = [r.latency_s for r in ok if r.latency_s is not None]
    out: dict[str, float] = {"requests": float(len(recs)), "merged": float(len(ok)),
                             "failed": float(sum(1 for r in recs if r.ok is False)),
                             "merged_voxels": float(sum(r.merged_voxels.get(primary, 0) for r in ok))}
    if lat:
        out["latency_s_median"] = float(np.median(lat))
        out["latency_s_max"] = float(max(lat))
    return out
