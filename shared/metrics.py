"""IoU, precision, recall and F1 of occupied voxels: the one definition the robot's online scores
(:mod:`occdiff.client.scoring`), validation during training (:mod:`occdiff.train.validation`) and evaluation
(:mod:`occdiff.eval`) share.

Every function takes boolean *occupied* masks (``True`` = occupied) of one cube ``(nz, nx, ny)`` or a batch
``(N, nz, nx, ny)``; ground truth holds only FREE / OCCUPIED inside the world, so "not occupied" is the
negative class. A ``region`` mask (same shape) restricts a metric to some voxels.

Two conventions for a ratio whose denominator is zero (IoU with an empty union, precision with nothing
predicted, recall with nothing true):

- :func:`counts_to_metrics` (evaluation, training): 1.0 when prediction and truth are *both* empty in the
  region (perfect agreement), 0.0 otherwise (one side claims voxels the other does not have), so every
  result is a number;
- :func:`counts_to_ratios` (the robot's scores over time): ``None``, so a report can tell "undefined"
  from "wrong".
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import GeometryError

__all__ = ["check_pair", "counts_to_metrics", "counts_to_ratios", "occupancy_counts", "occupancy_metrics",
           "occupied_mask", "per_cube_metrics"]

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float64]


def occupied_mask(name: str, a: npt.ArrayLike) -> BoolArray:
    arr = np.asarray(a)
    if arr.dtype != np.bool_:
        raise GeometryError(f"{name} must be a boolean occupied mask, got dtype {arr.dtype}", field=name)
    return arr


def check_pair(pred: npt.ArrayLike, true: npt.ArrayLike,
                region: npt.ArrayLike | None) -> tuple[BoolArray, BoolArray, BoolArray | None]:
    p, t = occupied_mask("pred", pred), occupied_mask("true", true)
    if p.shape != t.shape:
        raise GeometryError(f"pred shape {p.shape} differs from true shape {t.shape}", field="pred")
    r = None
    if region is not None:
        r = occupied_mask("region", region)
        if r.shape != p.shape:
            raise GeometryError(f"region shape {r.shape} differs from cube shape {p.shape}", field="region")
    return p, t, r


def occupancy_counts(pred_occ: npt.ArrayLike, true_occ: npt.ArrayLike, *,
                     region: npt.ArrayLike | None = None) -> dict[str, int]:
    """True positives, false positives and false negatives of occupied voxels (inside ``region``)."""
    p, t, r = check_pair(pred_occ, true_occ, region)
    if r is not None:
        p, t = p & r, t & r
    tp = int(np.count_nonzero(p & t))
    return {"tp": tp, "fp": int(np.count_nonzero(p)) - tp, "fn": int(np.count_nonzero(t)) - tp}


def _ratio(num: int, den: int, both_empty: bool) -> float:
    if den == 0:
        return 1.0 if both_empty else 0.0
    return num / den


def counts_to_ratios(tp: int, fp: int, fn: int) -> dict[str, float | None]:
    """IoU, precision, recall and F1 from counts, ``None`` where a denominator is zero (F1: unless
    precision and recall are both positive)."""
    def ratio(num: int, den: int) -> float | None:
        return num / den if den else None

    return {"iou": ratio(tp, tp + fp + fn), "precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn),
            "f1": ratio(2 * tp, 2 * tp + fp + fn) if tp else None}


def counts_to_metrics(tp: int, fp: int, fn: int) -> dict[str, float]:
    """IoU, precision, recall and F1 from counts, with the empty-set convention of this module."""
    both_empty = tp == 0 and fp == 0 and fn == 0
    precision = _ratio(tp, tp + fp, both_empty)
    recall = _ratio(tp, tp + fn, both_empty)
    return {
        "iou": _ratio(tp, tp + fp + fn, both_empty),
        "precision": precision,
        "recall": recall,
        "f1": _ratio(2 * tp, 2 * tp + fp + fn, both_empty),
    }


def occupancy_metrics(pred_occ: npt.ArrayLike, true_occ: npt.ArrayLike, *,
                      region: npt.ArrayLike | None = None) -> dict[str, Any]:
    """IoU, precision, recall, F1 of occupied voxels, pooled over every voxel given.

    Args:
        pred_occ: bool, any shape (one cube ``(nz, nx, ny)`` or a batch ``(N, nz, nx, ny)``).
        true_occ: bool, same shape.
        region: optional bool mask, same shape: only voxels where it is True count.

    Returns:
        ``{"iou", "precision", "recall", "f1"}`` floats in [0, 1] and the counts ``{"tp", "fp", "fn"}``.
    """
    c = occupancy_counts(pred_occ, true_occ, region=region)
    return {**counts_to_metrics(c["tp"], c["fp"], c["fn"]), **c}


def per_cube_metrics(pred_occ: npt.ArrayLike, true_occ: npt.ArrayLike, *,
                     region: npt.ArrayLike | None = None) -> dict[str, FloatArray]:
    """Metrics of each cube of a batch ``(N, nz, nx, ny)`` separately: ``{"iou": (N,) float64, ...}``."""
    p, t, r = check_pair(pred_occ, true_occ, region)
    if p.ndim != 4:
        raise GeometryError(f"per_cube_metrics needs a batch (N, nz, nx, ny), got shape {p.shape}", field="pred")
    if r is not None:
        p, t = p & r, t & r
    axes = (1, 2, 3)
    tp = np.count_nonzero(p & t, axis=axes)
    fp = np.count_nonzero(p, axis=axes) - tp
    fn = np.count_nonzero(t, axis=axes) - tp
    both_empty = (tp + fp + fn) == 0

    def ratio(num: npt.NDArray[Any], den: npt.NDArray[Any]) -> FloatArray:
        out = np.where(both_empty, 1.0, 0.0)
        ok = den > 0
        out[ok] = num[ok] / den[ok]
        return out

    return {"iou": ratio(tp, tp + fp + fn), "precision": ratio(tp, tp + fp), "recall": ratio(tp, tp + fn),
            "f1": ratio(2 * tp, 2 * tp + fp + fn)}
