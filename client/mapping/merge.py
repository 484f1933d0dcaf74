"""Merging predicted cubes into the map: the paper's probabilistic map merging (PMM, Eq. 2) and the
earlier one-shot merge (OSMM) it is compared against.

PMM, Eq. 2 in log-odds. For a voxel never observed by the sensor, each predicted sample ``d_t`` adds

    l_t = l_{t-1} + logit(P(m | d_t)) - logit(P(m)),

with ``P(m | d_t)`` = ``p_occupied`` where the sample predicts occupied and ``p_free`` where it
predicts free (:class:`~occdiff.client.mapping.sensor_model.PredictionModel`), clamped after every
sample. Observed voxels are never changed by a prediction (Eq. 2's second branch is the sensor's own
update, done by :meth:`OccupancyMap.insert_scan`); a voxel first predicted and later observed
continues from its merged value. Samples of one prediction are applied in order, so several samples
of one pose vote.

With a per-voxel probability of occupancy (the server's probability cube, or the samples' frequency,
:func:`sample_frequency`), one prediction is one update with ``P(m | d_t)`` = that voxel's
probability instead of one update per sample with the fixed pair (:func:`pmm_probability_update`).
The probability is first clamped to :data:`PROBABILITY_BOUNDS`, [0.05, 0.95]: it keeps the log-odds
finite (observed voxels come as exactly 0 or 1, and 8-bit quantisation sends any voxel above 0.998 as
1) and keeps one prediction's step to at most +/-2.94 in log-odds. That bound is not what keeps the
sensor in charge: the prediction clamp of the model does that in both modes (a voxel only predictions
have touched stays within ``[clamp_min, clamp_max]``, 0.3 / 0.7 by default, so one LiDAR hit or a few
misses still decide it), which is why a wider bound than the fixed 0.45 / 0.55 is safe.

OSMM (the paper, section IV: it "simply takes the current local occupancy map and a SceneSense
occupancy prediction and populates the predicted occupancy information in the running map"): a
one-shot layer over never-observed voxels, one bit per voxel. A prediction writes its cube into the
layer: a never-observed voxel of the cube is in the layer iff the prediction calls it occupied. A
newer prediction therefore replaces an older one where their cubes overlap, and earlier predictions
stay everywhere else. Given several samples, the last one is the prediction (each sample replaces
the one before). Observed voxels always win: a prediction never writes them, and the merged view
shows an observed voxel by its log-odds whatever the layer holds.

The pure functions :func:`pmm_update`, :func:`osmm_layer` and :func:`osmm_update` state the rules on
dense arrays; the map applies the same rules in numba (:mod:`occdiff.client.mapping.blocks`) and the
tests hold the two to bit-for-bit agreement.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.client.mapping.log_odds import clamped_add
from occdiff.client.mapping.log_odds import log_odds as _log_odds
from occdiff.client.mapping.sensor_model import PredictionModel
from occdiff.client.mapping.storage import ChunkStore
from occdiff.shared.errors import GeometryError

__all__ = ["PROBABILITY_BOUNDS", "as_probability", "as_samples", "merge_osmm", "merge_pmm", "osmm_layer",
           "osmm_update", "pmm_increment", "pmm_probability_update", "pmm_update", "sample_frequency"]

PROBABILITY_BOUNDS = (0.05, 0.95)  # P(m | d) from a per-voxel probability is clamped to this (module docstring)

B = npt.NDArray[np.bool_]
F32 = npt.NDArray[np.float32]


def as_samples(predicted_occupied: Any, shape: tuple[int, int, int]) -> B:
    """``(S, nz, nx, ny)`` C-contiguous bool from one cube ``(nz, nx, ny)`` or ``S`` samples of it."""
    arr = np.asarray(predicted_occupied)
    if arr.dtype != np.bool_:
        if not (np.issubdtype(arr.dtype, np.integer) and arr.size and arr.min() >= 0 and arr.max() <= 1):
            raise GeometryError(f"predicted_occupied must be bool (or 0/1), got dtype {arr.dtype}",
                                field="predicted_occupied")
        arr = arr.astype(bool)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[1:] != tuple(shape) or arr.shape[0] < 1:
        raise GeometryError(f"predicted_occupied must have shape (S, {', '.join(map(str, shape))}) or "
                            f"{tuple(shape)}, got {np.shape(predicted_occupied)}", field="predicted_occupied")
    return np.ascontiguousarray(arr)


def as_probability(probability: Any, shape: tuple[int, int, int]) -> F32:
    """``(nz, nx, ny)`` C-contiguous float32 probabilities in [0, 1], or a :class:`GeometryError`."""
    try:
        arr = np.asarray(probability, dtype=np.float32)
    except (TypeError, ValueError):
        raise GeometryError("probability must be an array of numbers", field="probability") from None
    if arr.shape != tuple(shape):
        raise GeometryError(f"probability must have shape {tuple(shape)}, got {arr.shape}", field="probability")
    if not np.all(np.isfinite(arr)) or arr.min() < 0.0 or arr.max() > 1.0:
        raise GeometryError("probability must hold finite values in [0, 1]", field="probability")
    return np.ascontiguousarray(arr)


def sample_frequency(predicted: Any) -> F32:
    """The fraction of samples ``(S, ...)`` bool that call each voxel occupied, ``(...)`` float32."""
    pred = np.asarray(predicted, dtype=bool)
    out: F32 = pred.mean(axis=0, dtype=np.float32) if pred.ndim == 4 else pred.astype(np.float32)
    return out


def pmm_increment(probability: Any, model: PredictionModel) -> F32:
    """Per-voxel log-odds of one update: ``logit(clip(p, *PROBABILITY_BOUNDS)) - logit(prior)``, float32."""
    lo, hi = (np.float32(b) for b in PROBABILITY_BOUNDS)
    p = np.clip(np.asarray(probability, dtype=np.float32), lo, hi)
    out: F32 = np.log(p / (np.float32(1.0) - p)) - _log_odds(model.prior)
    return out


def pmm_probability_update(log_odds: Any, observed: Any, probability: Any,
                           model: PredictionModel) -> tuple[F32, B]:
    """Eq. 2 with a per-voxel ``P(m | d)`` on dense arrays: one clamped update by
    :func:`pmm_increment` of every never-observed voxel; returns ``(new log-odds, touched)``.

    Args:
        log_odds: ``(...)`` float32 merged log-odds.
        observed: ``(...)`` bool, has the sensor ever observed the voxel.
        probability: ``(...)`` probability of occupancy in [0, 1] (one prediction).
        model: the prediction model (prior and clamp).
    """
    out = np.array(log_odds, dtype=np.float32)
    obs = np.asarray(observed, dtype=bool)
    p = np.asarray(probability)
    if p.shape != out.shape or obs.shape != out.shape:
        raise GeometryError(f"shapes disagree: log_odds {out.shape}, observed {obs.shape}, probability {p.shape}",
                            field="probability")
    touched = ~obs
    step = pmm_increment(p, model)
    out = np.where(touched, clamped_add(out, step, model.clamp_min_log, model.clamp_max_log), out)
    return out.astype(np.float32), touched


def pmm_update(log_odds: Any, observed: Any, predicted: Any, model: PredictionModel) -> tuple[F32, B]:
    """Eq. 2 on dense arrays: returns ``(new log-odds, touched)``.

    Args:
        log_odds: ``(...)`` float32 merged log-odds (0 for a voxel nothing has touched).
        observed: ``(...)`` bool, has the sensor ever observed the voxel.
        predicted: ``(S, ...)`` or ``(...)`` bool samples, True = predicted occupied.
        model: the prediction's inverse sensor model.
    """
    out = np.array(log_odds, dtype=np.float32)
    obs = np.asarray(observed, dtype=bool)
    pred = np.asarray(predicted, dtype=bool)
    if pred.shape == out.shape:
        pred = pred[None]
    if pred.shape[1:] != out.shape or obs.shape != out.shape:
        raise GeometryError(f"shapes disagree: log_odds {out.shape}, observed {obs.shape}, predicted {pred.shape}",
                            field="predicted")
    lo, hi = model.clamp_min_log, model.clamp_max_log
    touched = ~obs
    for sample in pred:
        step = np.where(sample, model.occupied_increment, model.free_increment).astype(np.float32)
        out = np.where(touched, clamped_add(out, step, lo, hi), out)
    return out, touched


def osmm_layer(observed: Any, predicted: Any) -> B:
    """One prediction's part of the one-shot layer on dense arrays: the last sample's occupied voxels
    that were never observed."""
    pred = np.asarray(predicted, dtype=bool)
    obs = np.asarray(observed, dtype=bool)
    last = pred if pred.shape == obs.shape else pred[-1]
    return last & ~obs


def osmm_update(layer: Any, observed: Any, predicted: Any) -> B:
    """The one-shot layer ``(...)`` bool after one prediction, on dense arrays covering the prediction's
    cube: never-observed voxels take the last sample's value, observed ones keep theirs (the views
    ignore the layer there)."""
    lay = np.asarray(layer, dtype=bool)
    obs = np.asarray(observed, dtype=bool)
    if lay.shape != obs.shape:
        raise GeometryError(f"shapes disagree: layer {lay.shape}, observed {obs.shape}", field="layer")
    return np.where(obs, lay, osmm_layer(obs, predicted))


def merge_pmm(store: ChunkStore, origin: npt.NDArray[np.int64], predicted: B, model: PredictionModel, *,
              probability: F32 | None = None) -> int:
    """Apply :func:`pmm_update` to the box of ``predicted`` ``(S, nz, nx, ny)`` at lattice ``origin``
    ``(ix, iy, iz)`` of ``store`` (with ``probability`` ``(nz, nx, ny)``: :func:`pmm_probability_update`
    instead, the samples unused); returns the number of (never-observed) voxels updated."""
    from occdiff.client.mapping import blocks

    _, nz, nx, ny = predicted.shape
    store.allocate_box(origin, (nx, ny, nz))
    if probability is not None:
        return int(blocks.merge_pmm_increment_kernel(store.table, store.table_lo, store.merged, store.flags, origin,
                                                     np.ascontiguousarray(pmm_increment(probability, model)),
                                                     model.clamp_min_log, model.clamp_max_log))
    return int(blocks.merge_pmm_kernel(store.table, store.table_lo, store.merged, store.flags, origin, predicted,
                                       model.occupied_increment, model.free_increment, model.clamp_min_log,
                                       model.clamp_max_log))


def merge_osmm(store: ChunkStore, origin: npt.NDArray[np.int64], predicted: B) -> int:
    """Apply :func:`osmm_update` to the box of ``predicted`` ``(S, nz, nx, ny)`` at lattice ``origin``
    of ``store``; returns how many voxels of the box are in the one-shot layer now."""
    from occdiff.client.mapping import blocks

    last = np.ascontiguousarray(predicted[-1])
    nz, nx, ny = last.shape
    store.allocate_box(origin, (nx, ny, nz))
    return int(blocks.merge_osmm_kernel(store.table, store.table_lo, store.flags, origin, last))
