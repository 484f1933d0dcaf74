"""Validation during training: inpaint held-out validation cubes and score whole-cube IoU.

This is the learning curve on the model card and the source of the card's ``threshold``: the final clean
sample is continuous, so IoU is computed at a grid of thresholds and the best one (mean of robot-centric and
frontier-centric IoU) is kept. The samples come from :func:`occdiff.model.sampler.inpaint_values`, the loop
whose output the server's :func:`~occdiff.model.sampler.sample_inpainting` thresholds, so the threshold is
chosen on exactly what the server computes. Held-out *test* metrics for the card come from ``occdiff.eval``
with the server's engine, not from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.metrics import occupancy_metrics

if TYPE_CHECKING:
    from occdiff.model.unet import ModelCard

__all__ = ["THRESHOLDS", "ValidationSet", "inpaint", "iou", "validate"]

THRESHOLDS = tuple(np.round(np.arange(-0.8, 0.81, 0.1), 2).tolist())


@dataclass(frozen=True)
class ValidationSet:
    """Fixed validation cubes per kind: ``{"rc": (truth, occ, free), "fc": (...)}``, bool ``(N, z, x, y)``."""

    cubes: dict[str, tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_], npt.NDArray[np.bool_]]]

    @classmethod
    def load(cls, data_dir: str | Path, per_kind: int, *, split: str = "val") -> ValidationSet:
        """Up to ``per_kind`` cubes of each of rc and fc, spread evenly over the split (deterministic)."""
        from occdiff.train.data import load_cubes

        out = {}
        for kind in ("rc", "fc"):
            s = load_cubes(data_dir, split, kinds=(kind,))
            idx = np.unique(np.linspace(0, len(s) - 1, num=min(per_kind, len(s))).round().astype(np.int64))
            out[kind] = s.batch(idx)
        return cls(out)


def iou(pred: npt.NDArray[np.bool_], truth: npt.NDArray[np.bool_]) -> float:
    """Intersection over union of occupied voxels, pooled over all cubes given (1.0 when both are empty)."""
    return float(occupancy_metrics(pred, truth)["iou"])


def inpaint(unet: Any, card: ModelCard, occupied: npt.NDArray[np.bool_], free: npt.NDArray[np.bool_], *,
            steps: int, seed: int, sampler: str = "ddim", batch: int = 8) -> npt.NDArray[np.float32]:
    """The server's inpainting (:func:`~occdiff.model.sampler.inpaint_values`) over ``(N, z, x, y)`` bool
    observed masks, ``batch`` cubes at a time, cube ``i`` seeded ``row_seed(seed, i)``; returns the final
    clean samples ``(N, z, x, y)`` float32 in the card's value encoding (observed voxels exact)."""
    import torch

    from occdiff.model.sampler import inpaint_values, row_generators

    device = next(unet.parameters()).device
    generators = row_generators(seed, len(occupied), device)
    outs = []
    unet.eval()
    for lo in range(0, len(occupied), batch):
        occ = torch.from_numpy(np.ascontiguousarray(occupied[lo:lo + batch])).to(device)
        fre = torch.from_numpy(np.ascontiguousarray(free[lo:lo + batch])).to(device)
        x = inpaint_values(unet, card, occ, fre, generators[lo:lo + batch], steps=steps, sampler=sampler)
        outs.append(x.float().cpu().numpy())
    return np.concatenate(outs)


def validate(unet: Any, card: ModelCard, val: ValidationSet, *, steps: int, seed: int,
             sampler: str = "ddim") -> dict[str, Any]:
    """Whole-cube IoU per kind at the best threshold, plus the sensor-only IoU for reference. ``card``:
    the model as trained so far (type, prediction type, noise schedule, condition, prior skip).

    Returns ``{"rc", "fc", "threshold", "sensor_rc", "sensor_fc", "by_threshold": {t: [rc, fc]}}``.
    """
    samples = {kind: inpaint(unet, card, occ, free, steps=steps, seed=seed, sampler=sampler)
               for kind, (_, occ, free) in val.cubes.items()}
    by_t: dict[str, list[float]] = {}
    for th in THRESHOLDS:
        by_t[f"{th:+.1f}"] = [round(iou(samples[k] > th, val.cubes[k][0]), 4) for k in ("rc", "fc")]
    best = max(by_t, key=lambda k: (sum(by_t[k]), -abs(float(k))))  # ties: the threshold nearest 0
    return {"rc": by_t[best][0], "fc": by_t[best][1], "threshold": float(best),
            "sensor_rc": round(iou(val.cubes["rc"][1], val.cubes["rc"][0]), 4),
            "sensor_fc": round(iou(val.cubes["fc"][1], val.cubes["fc"][0]), 4),
            "by_threshold": by_t}
