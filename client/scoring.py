"""Map quality against ground truth during a run (paper, IV): the regions a run scores and the scores.

- :func:`occupancy_scores`: IoU, precision, recall and F1 of occupied voxels with the counts behind them,
  ``None`` where a ratio is 0/0 (the one definition is :mod:`occdiff.shared.metrics`).
- :class:`RegionTracker`: a growing union of lattice boxes (the *explored region*: the RC cube boxes of
  every pose so far; the *frontier region*: the FC cubes requested).
- :class:`TruthScorer`: scores the sensor-only map (BL) and each merged map in those regions against a
  ground truth (a simulated world or a loaded map), also restricted to the still-unobserved voxels.

The robot loop (:mod:`occdiff.client.robot`) calls it every ``metrics_every`` poses; nothing here knows
about predictions or the network. It lives in the client, not in :mod:`occdiff.eval`, because the loop
scores while it runs and the client never imports upward.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import OCCUPIED, UNKNOWN
from occdiff.shared.metrics import counts_to_ratios, occupancy_counts

if TYPE_CHECKING:
    from occdiff.client.mapping import OccupancyMap

__all__ = ["RegionTracker", "TruthScorer", "occupancy_scores"]

B = npt.NDArray[np.bool_]


def occupancy_scores(pred: B, true: B, region: B | None = None) -> dict[str, Any]:
    """IoU, precision, recall and F1 of occupied voxels (``None`` where a ratio is 0/0), with the
    counts behind them. All arrays share one shape; ``region`` restricts the comparison."""
    c = occupancy_counts(pred, true, region=region)
    tp = c["tp"]
    return {**counts_to_ratios(tp, c["fp"], c["fn"]), "predicted": tp + c["fp"], "true": tp + c["fn"], "tp": tp}


class RegionTracker:
    """A growing union of lattice boxes, as a dense ``[z, x, y]`` bool mask over its bounding box.

    The mask is reallocated with ``margin`` voxels (``margin_z`` vertically) to spare when a box
    falls outside it, so adding the box of every pose is mostly a slice assignment.
    """

    def __init__(self, margin: int = 64, margin_z: int = 4) -> None:
        self.margin = np.array([margin, margin, margin_z], dtype=np.int64)  # (x, y, z): robots roam in x, y
        self.lo: npt.NDArray[np.int64] | None = None  # (ix, iy, iz) of mask[0, 0, 0]
        self.mask: B = np.zeros((0, 0, 0), dtype=bool)
        self.boxes = 0

    def add(self, origin: tuple[int, int, int], shape: tuple[int, int, int]) -> None:
        """Add the box of ``shape = (nz, nx, ny)`` voxels at lattice ``origin = (ix, iy, iz)``."""
        o = np.asarray(origin, dtype=np.int64)
        ext = np.array([shape[1], shape[2], shape[0]], dtype=np.int64)  # (x, y, z)
        if self.lo is None:
            self.lo = o - self.margin
            nx, ny, nz = (ext + 2 * self.margin).tolist()
            self.mask = np.zeros((nz, nx, ny), dtype=bool)
        size = np.array([self.mask.shape[1], self.mask.shape[2], self.mask.shape[0]])
        if np.any(o < self.lo) or np.any(o + ext > self.lo + size):
            new_lo = np.minimum(self.lo, o - self.margin)
            new_hi = np.maximum(self.lo + size, o + ext + self.margin)
            nsz = new_hi - new_lo
            grown = np.zeros((nsz[2], nsz[0], nsz[1]), dtype=bool)
            d = self.lo - new_lo
            grown[d[2]:d[2] + size[2], d[0]:d[0] + size[0], d[1]:d[1] + size[1]] = self.mask
            self.lo, self.mask = new_lo, grown
        a = o - self.lo
        self.mask[a[2]:a[2] + ext[2], a[0]:a[0] + ext[0], a[1]:a[1] + ext[1]] = True
        self.boxes += 1

    @property
    def box(self) -> tuple[tuple[int, int, int], tuple[int, int, int]] | None:
        """``(lo (ix, iy, iz), shape (nz, nx, ny))`` of the mask, or None before the first box."""
        if self.lo is None:
            return None
        return (tuple(int(v) for v in self.lo), tuple(int(v) for v in self.mask.shape))  # type: ignore[return-value]


class TruthScorer:
    """Scores maps against a ground truth: anything with ``occupied_block(lo, shape) -> bool [i, j, k]``
    (a World) and optionally ``known_block`` (a loaded OctoMap knows only its leaves)."""

    def __init__(self, truth: Any) -> None:
        self.truth = truth
        self._cache: dict[str, tuple[Any, tuple[B, B]]] = {}

    def block(self, region: str, lo: tuple[int, int, int], shape: tuple[int, int, int]) -> tuple[B, B]:
        """``(occupied, known)`` ``[z, x, y]`` of the truth in a box; known: where the truth says
        occupied or free (a loaded OctoMap knows only its leaves; truths without ``known_block``
        know every voxel)."""
        key = (lo, shape)
        cached = self._cache.get(region)
        if cached is not None and cached[0] == key:
            return cached[1]  # the truth is static: only a grown region box needs a new cut
        nz, nx, ny = shape
        occ = np.asarray(self.truth.occupied_block(lo, (nx, ny, nz)), dtype=bool)  # [i, j, k]
        known_block = getattr(self.truth, "known_block", None)
        known = np.asarray(known_block(lo, (nx, ny, nz)), dtype=bool) if known_block is not None else None
        block = np.ascontiguousarray(occ.transpose(2, 0, 1))
        kblock = np.ascontiguousarray(known.transpose(2, 0, 1)) if known is not None else np.ones_like(block)
        self._cache[region] = (key, (block, kblock))
        return block, kblock

    def score(self, regions: dict[str, RegionTracker], primary: OccupancyMap,
              maps: dict[str, OccupancyMap]) -> dict[str, Any]:
        """Per region (``NAME``, ``NAME_unobserved``) the :func:`occupancy_scores` of BL (the sensor layer
        of ``primary``) and each merged map. Voxels whose truth is unknown count as neither
        (``truth_unknown_voxels`` says how many were left out)."""
        out: dict[str, Any] = {}
        for region_name, tracker in regions.items():
            box = tracker.box
            if box is None:
                continue
            lo, shape = box
            true, known = self.block(region_name, lo, shape)
            region = tracker.mask & known
            out.setdefault("truth_unknown_voxels", {})[region_name] = int(np.count_nonzero(tracker.mask & ~known))
            sensor = primary.cut_box(lo, shape, "sensor")
            unobserved = region & (sensor == UNKNOWN)
            views = {"bl": sensor == OCCUPIED}
            for name, m in maps.items():
                views[name] = m.cut_box(lo, shape, "merged") == OCCUPIED
            out[region_name] = {k: occupancy_scores(v, true, region) for k, v in views.items()}
            out[f"{region_name}_unobserved"] = {k: occupancy_scores(v, true, unobserved) for k, v in views.items()}
        return out
