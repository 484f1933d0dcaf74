"""Recalibrating a predicted probability of occupancy: a monotone, piecewise-linear map.

A model's per-voxel probability (the server's probability cube, or the fraction of K samples that call a
voxel occupied) is calibrated when, of the voxels it gives probability ``p``, a fraction ``p`` is occupied.
:class:`CalibrationMap` is fitted on held-out data (never on the data it is judged on) by isotonic
regression over equal-width bins (pool-adjacent-violators, weighted by the voxels in each bin), and maps
``p`` to the occupied frequency seen there, interpolating linearly between the bins' mean probabilities
and holding the end values beyond them.

The model card stores the maps (``calibration``: ``{"probability": {...}, "frequency": {...}}`` as
:meth:`CalibrationMap.to_dict`); the server applies ``probability`` to the probability cube it returns,
and a robot that merges by the samples' frequency applies ``frequency`` to it. A card may also hold maps
for one input regime, ``"occupied_only": {"probability": {...}, "frequency": {...}}``: cubes whose
observation has no free voxel (running maps kept without free space, as many map exports are), on which a
model's probabilities are off in another way than on cubes with free space. :class:`CardCalibration` picks
the map for a cube. numpy only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import ConfigError

__all__ = ["CALIBRATION_KINDS", "OCCUPIED_ONLY", "CalibrationMap", "CardCalibration", "bin_counts",
           "check_calibration", "is_occupied_only"]

CALIBRATION_KINDS = ("probability", "frequency")  # what a card's ``calibration`` may hold maps for
OCCUPIED_ONLY = "occupied_only"  # the regime of cubes whose observation holds no free voxel


@dataclass(frozen=True)
class CalibrationMap:
    """``p -> y`` through the knots ``(x[i], y[i])``: ``x`` strictly increasing, ``y`` non-decreasing,
    both in [0, 1]. ``voxels`` (optional): how many voxels each knot's bin held when it was fitted."""

    x: tuple[float, ...]
    y: tuple[float, ...]
    voxels: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        x, y = tuple(self.x), tuple(self.y)
        if len(x) < 1 or len(x) != len(y):
            raise ConfigError(f"calibration map needs as many y as x values (at least one), got {len(x)} x and "
                              f"{len(y)} y", field="calibration")
        for name, vals in (("x", x), ("y", y)):
            if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and 0 <= v <= 1
                       for v in vals):
                raise ConfigError(f"calibration map: {name} must be numbers in [0, 1], got {list(vals)}",
                                  field="calibration")
        if any(b <= a for a, b in zip(x, x[1:], strict=False)):
            raise ConfigError(f"calibration map: x must be strictly increasing, got {list(x)}", field="calibration")
        if any(b < a for a, b in zip(y, y[1:], strict=False)):
            raise ConfigError(f"calibration map: y must be non-decreasing, got {list(y)}", field="calibration")
        if self.voxels and len(self.voxels) != len(x):
            raise ConfigError(f"calibration map: voxels must have one count per knot ({len(x)}), got "
                              f"{len(self.voxels)}", field="calibration")
        object.__setattr__(self, "x", tuple(float(v) for v in x))
        object.__setattr__(self, "y", tuple(float(v) for v in y))
        object.__setattr__(self, "voxels", tuple(int(v) for v in self.voxels))

    def __call__(self, probability: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """The calibrated probability, float32, same shape."""
        p = np.asarray(probability, dtype=np.float32)
        out: npt.NDArray[np.float32] = np.interp(p, np.asarray(self.x, np.float32),
                                                 np.asarray(self.y, np.float32)).astype(np.float32, copy=False)
        return out

    @classmethod
    def fit(cls, probability: npt.ArrayLike, outcome: npt.ArrayLike, *, bins: int = 20,
            min_voxels: int = 50) -> CalibrationMap:
        """Isotonic fit of ``outcome`` (bool, occupied) on ``probability`` over ``bins`` equal-width bins.

        Bins with fewer than ``min_voxels`` voxels are left out (too few to say anything). Raises
        :class:`ConfigError` when the inputs differ in size or no bin has enough voxels."""
        p = np.asarray(probability, dtype=np.float64).ravel()
        y = np.asarray(outcome, dtype=np.float64).ravel()
        if p.shape != y.shape:
            raise ConfigError(f"calibration fit: {p.size} probabilities but {y.size} outcomes", field="calibration")
        if not (isinstance(bins, int) and bins >= 1):
            raise ConfigError(f"calibration fit: bins must be an int >= 1, got {bins!r}", field="bins")
        return cls.from_counts(*bin_counts(p, y, bins), min_voxels=min_voxels)

    @classmethod
    def from_counts(cls, n: npt.ArrayLike, p_sum: npt.ArrayLike, y_sum: npt.ArrayLike, *,
                    min_voxels: int = 50) -> CalibrationMap:
        """The isotonic fit from per-bin voxel counts, summed probabilities and summed outcomes (what
        :func:`bin_counts` returns; accumulated over many cubes without keeping their voxels)."""
        n_, ps, ys = (np.asarray(a, dtype=np.float64) for a in (n, p_sum, y_sum))
        keep = n_ >= max(1, min_voxels)
        if not keep.any():
            raise ConfigError(f"calibration fit: no bin holds {min_voxels} voxels ({int(n_.sum())} in all)",
                              field="calibration")
        x = ps[keep] / n_[keep]
        blocks = _pool_adjacent_violators(ys[keep] / n_[keep], n_[keep])
        x_out: list[float] = []
        y_out: list[float] = []
        v_out: list[int] = []
        for xi, yi, ni in zip(x, blocks, n_[keep], strict=True):
            if x_out and xi <= x_out[-1]:  # two bins' means cannot tie unless empty-ish; keep x increasing
                continue
            x_out.append(float(np.clip(xi, 0.0, 1.0)))
            y_out.append(float(np.clip(yi, 0.0, 1.0)))
            v_out.append(int(ni))
        return cls(tuple(x_out), tuple(y_out), tuple(v_out))

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"x": [round(v, 6) for v in self.x], "y": [round(v, 6) for v in self.y]}
        if self.voxels:
            d["voxels"] = list(self.voxels)
        return d

    @classmethod
    def from_dict(cls, d: Any) -> CalibrationMap:
        """Build from :meth:`to_dict` output; raises :class:`ConfigError` naming what is wrong."""
        if not isinstance(d, dict) or "x" not in d or "y" not in d:
            raise ConfigError(f"calibration map must be an object with 'x' and 'y' lists, got {d!r}",
                              field="calibration")
        unknown = sorted(set(d) - {"x", "y", "voxels"})
        if unknown:
            raise ConfigError(f"calibration map: unknown field(s) {unknown}", field="calibration")
        if not all(isinstance(d[k], list | tuple) for k in ("x", "y")) or not isinstance(d.get("voxels", []),
                                                                                       list | tuple):
            raise ConfigError("calibration map: x, y and voxels must be lists", field="calibration")
        return cls(tuple(d["x"]), tuple(d["y"]), tuple(d.get("voxels", ())))


def bin_counts(probability: npt.ArrayLike, outcome: npt.ArrayLike,
               bins: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per equal-width bin over [0, 1]: voxel count, summed probability, summed outcome."""
    p = np.asarray(probability, dtype=np.float64).ravel()
    y = np.asarray(outcome, dtype=np.float64).ravel()
    b = np.clip((p * bins).astype(np.int64), 0, bins - 1)
    n: npt.NDArray[np.int64] = np.bincount(b, minlength=bins).astype(np.int64)
    p_sum: npt.NDArray[np.float64] = np.bincount(b, weights=p, minlength=bins).astype(np.float64)
    y_sum: npt.NDArray[np.float64] = np.bincount(b, weights=y, minlength=bins).astype(np.float64)
    return n, p_sum, y_sum


def _pool_adjacent_violators(values: npt.NDArray[np.float64], weights: npt.NDArray[np.float64]) -> list[float]:
    """The non-decreasing sequence nearest ``values`` in weighted least squares (one value per input)."""
    means: list[float] = []
    wsum: list[float] = []
    sizes: list[int] = []
    for v, w in zip(values.tolist(), weights.tolist(), strict=True):
        means.append(v)
        wsum.append(w)
        sizes.append(1)
        while len(means) > 1 and means[-2] > means[-1]:
            w2 = wsum[-2] + wsum[-1]
            m2 = (means[-2] * wsum[-2] + means[-1] * wsum[-1]) / w2
            s2 = sizes[-2] + sizes[-1]
            del means[-2:], wsum[-2:], sizes[-2:]
            means.append(m2)
            wsum.append(w2)
            sizes.append(s2)
    out: list[float] = []
    for m, s in zip(means, sizes, strict=True):
        out.extend([m] * s)
    return out


def check_calibration(d: Any) -> dict[str, Any]:
    """Validate a card's ``calibration`` object: optional maps under :data:`CALIBRATION_KINDS`, optional
    maps for occupied-only cubes under :data:`OCCUPIED_ONLY` (an object with the same keys) and an optional
    ``fit`` record (how and on what they were fitted). Returns it unchanged; raises :class:`ConfigError`."""
    if not isinstance(d, dict):
        raise ConfigError(f"calibration must be an object, got {type(d).__name__}", field="calibration")
    unknown = sorted(set(d) - set(CALIBRATION_KINDS) - {"fit", OCCUPIED_ONLY})
    if unknown:
        raise ConfigError(f"calibration: unknown field(s) {unknown} (maps: {list(CALIBRATION_KINDS)}, "
                          f"{OCCUPIED_ONLY!r} and 'fit')", field="calibration")
    for kind in CALIBRATION_KINDS:
        if kind in d:
            CalibrationMap.from_dict(d[kind])
    if OCCUPIED_ONLY in d:
        regime = d[OCCUPIED_ONLY]
        if not isinstance(regime, dict):
            raise ConfigError(f"calibration.{OCCUPIED_ONLY} must be an object of maps, got "
                              f"{type(regime).__name__}", field="calibration")
        unknown = sorted(set(regime) - set(CALIBRATION_KINDS))
        if unknown:
            raise ConfigError(f"calibration.{OCCUPIED_ONLY}: unknown field(s) {unknown} (maps: "
                              f"{list(CALIBRATION_KINDS)})", field="calibration")
        for m in regime.values():
            CalibrationMap.from_dict(m)
    return d


def is_occupied_only(free: npt.ArrayLike) -> bool:
    """Whether a cube is in the occupied-only regime: its observed-free mask (bool, any shape) is empty."""
    return not bool(np.any(free))


@dataclass(frozen=True)
class CardCalibration:
    """A card's calibration maps: ``maps[kind]`` for every cube, ``occupied_only[kind]`` for cubes with no
    observed free voxel (:func:`is_occupied_only`). :meth:`get` falls back to the general map where the
    regime has none."""

    maps: dict[str, CalibrationMap] = field(default_factory=dict)
    occupied_only: dict[str, CalibrationMap] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Any) -> CardCalibration:
        """From a card's ``calibration`` object (``{}`` gives no maps); raises :class:`ConfigError`."""
        check_calibration(d)
        return cls({k: CalibrationMap.from_dict(d[k]) for k in CALIBRATION_KINDS if k in d},
                   {k: CalibrationMap.from_dict(v) for k, v in d.get(OCCUPIED_ONLY, {}).items()})

    def get(self, kind: str, *, occupied_only: bool = False) -> CalibrationMap | None:
        """The map of ``kind`` for a cube of the regime (None: leave the probability as it is)."""
        if occupied_only and kind in self.occupied_only:
            return self.occupied_only[kind]
        return self.maps.get(kind)

