"""Prediction-aware exploration gain: what the predicted cubes say about the space a frontier looks into.

Variants (:data:`GainVariant`), all on the same GBPlanner-style ranking (:func:`occdiff.client.frontiers.find_frontiers`):

- ``"sensor"``: the sensor's view alone (unknown voxels weigh ``unknown_weight``): the baseline.
- ``"blocked"``: unknown voxels predicted occupied stop gain rays and block graph vertices, so frontiers
  that look into a predicted wall or a predicted dead end lose their gain and drop out. Predicted
  occupied means the merged map's PMM belief above its threshold, or, with an ``agreement`` level, that
  at least that share of the newest cube's samples call the voxel occupied (a wall only some samples
  draw does not block).
- ``"expected"``: ``"blocked"``, and each unknown voxel weighs its predicted probability of being free
  (expected new free space; voxels no prediction covers weigh ``prior_free``).
- ``"information"``: ``"expected"`` plus the samples' disagreement ``4 f (1 - f)`` (``f`` the samples'
  occupied fraction: 0 where they agree, 1 where they split evenly) weighted by ``disagreement_weight``:
  expected information, after MapEx (arXiv 2409.15590), which turns the spread of several predicted
  maps into an information gain.

:class:`PredictionLayer` keeps the samples' occupied fraction of every predicted cube (newest on top where
cubes overlap, as OSMM does) and pastes it into any box; :class:`PredictionTap` wraps a
:class:`~occdiff.client.transports.client.PredictionClient` so that every result the robot loop merges is
also handed to the layer, in the order the requests were submitted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from occdiff.client.in_order import InOrderClient
from occdiff.shared.cube import OCCUPIED, UNKNOWN

__all__ = ["GAIN_VARIANTS", "GainVariant", "PredictionLayer", "PredictionTap", "gain_inputs", "predicted_walls"]

GainVariant = Literal["sensor", "blocked", "expected", "information"]
GAIN_VARIANTS: tuple[GainVariant, ...] = ("sensor", "blocked", "expected", "information")

F32 = npt.NDArray[np.float32]
U8 = npt.NDArray[np.uint8]
B = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class _Cube:
    origin: tuple[int, int, int]  # lattice (ix, iy, iz) of [0, 0, 0]
    frequency: npt.NDArray[np.float16]  # [z, x, y] samples' occupied fraction


class PredictionLayer:
    """The samples' occupied fraction of every predicted cube (see the module docstring)."""

    def __init__(self) -> None:
        self.cubes: list[_Cube] = []

    def __len__(self) -> int:
        return len(self.cubes)

    def add(self, origin: tuple[int, int, int], samples: npt.ArrayLike) -> None:
        """One prediction: ``samples`` ``(S, nz, nx, ny)`` bool at lattice ``origin``."""
        s = np.asarray(samples, dtype=bool)
        if s.ndim == 3:
            s = s[None]
        self.cubes.append(_Cube(tuple(int(v) for v in origin), s.mean(axis=0).astype(np.float16)))  # type: ignore[arg-type]

    def paste(self, lo: tuple[int, int, int], shape: tuple[int, int, int]) -> tuple[F32, B]:
        """``(frequency, covered)`` over the box of ``shape = (nz, nx, ny)`` at lattice ``lo``:
        the newest cube's occupied fraction where any cube covers a voxel (float32, 0 elsewhere)."""
        freq = np.zeros(shape, dtype=np.float32)
        covered = np.zeros(shape, dtype=bool)
        box_lo = np.array([lo[2], lo[0], lo[1]])  # [z, x, y] order
        box_hi = box_lo + np.asarray(shape)
        for c in self.cubes:
            c_lo = np.array([c.origin[2], c.origin[0], c.origin[1]])
            c_hi = c_lo + np.asarray(c.frequency.shape)
            a, b = np.maximum(box_lo, c_lo), np.minimum(box_hi, c_hi)
            if np.any(b <= a):
                continue
            dst = tuple(slice(int(x - o), int(y - o)) for x, y, o in zip(a, b, box_lo, strict=True))
            src = tuple(slice(int(x - o), int(y - o)) for x, y, o in zip(a, b, c_lo, strict=True))
            freq[dst] = c.frequency[src]
            covered[dst] = True
        return freq, covered


def predicted_walls(unknown: B, merged: U8 | None, frequency: F32 | None, covered: B | None,
                    agreement: float | None) -> B:
    """Which ``unknown`` voxels count as predicted occupied: the merged map's ``OCCUPIED`` (``agreement``
    None), or a samples' occupied fraction of at least ``agreement`` where a cube covers the voxel."""
    if agreement is None:
        if merged is None:
            raise ValueError("predicted walls by the merged map need the merged block")
        return unknown & (np.asarray(merged) == OCCUPIED)
    if frequency is None or covered is None:
        raise ValueError("predicted walls by sample agreement need the prediction layer's frequency")
    # the layer keeps fractions as float16 (k / S): compare with a margin below its rounding
    return unknown & np.asarray(covered, dtype=bool) & (np.asarray(frequency, dtype=np.float32) >= agreement - 1e-3)


def gain_inputs(variant: GainVariant, sensor_block: U8, merged_block: U8 | None, frequency: F32 | None,
                covered: B | None, *, prior_free: float, disagreement_weight: float,
                agreement: float | None = None) -> tuple[U8, F32 | None]:
    """The block and per-voxel unknown weights the frontier search of ``variant`` runs on.

    ``sensor_block`` / ``merged_block``: the same ``[z, x, y]`` box cut from the map's sensor and merged
    views; ``frequency`` / ``covered``: :meth:`PredictionLayer.paste` of the box. Returns the ternary
    block (predicted-occupied unknown voxels, :func:`predicted_walls` with ``agreement``, marked occupied
    for every variant but ``"sensor"``; predicted free stays unknown) and the weights (None for
    ``"sensor"`` and ``"blocked"``).
    """
    if variant == "sensor" or (merged_block is None and agreement is None):
        return sensor_block, None
    block = sensor_block.copy()
    block[predicted_walls(sensor_block == UNKNOWN, merged_block, frequency, covered, agreement)] = OCCUPIED
    if variant == "blocked" or frequency is None or covered is None:
        return block, None
    if variant not in ("expected", "information"):
        raise ValueError(f"unknown gain variant {variant!r}")
    f = np.asarray(frequency, dtype=np.float32)
    weights = np.float32(1.0) - f  # the predicted probability of being free
    if variant == "information":  # plus the disagreement 4 f (1 - f)
        weights += np.float32(4.0 * disagreement_weight) * f * weights
    weights[~covered] = prior_free
    return block, weights


class PredictionTap(InOrderClient):
    """A prediction client seen through (:class:`~occdiff.client.in_order.InOrderClient`: results in
    submission order), and every successful result is also added to ``layer``."""

    def __init__(self, inner: Any, layer: PredictionLayer) -> None:
        super().__init__(inner)
        self.layer = layer
        self.succeeded = 0

    def on_result(self, result: Any) -> None:
        if result.ok and result.response is not None:
            self.layer.add(result.response.origin, result.response.occupied())
            self.succeeded += 1
