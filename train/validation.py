"""Validation during training: inpaint held-out validation cubes and score whole-cube IoU.

This is the learning curve on the model card and the source of the card's ``threshold``: the
final clean sample is continuous, so IoU is computed at a grid of thresholds and the best one (mean
of robot-centric and frontier-centric IoU) is kept. The sampler is plain occupancy inpainting
(paper, section III): at every step the observed voxels are replaced by the observation noised to
that step, and at the end by the observation itself. Held-out *test* metrics for the card come from
``occdiff.eval`` with the server's engine, not from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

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
    inter = np.logical_and(pred, truth).sum()
    union = np.logical_or(pred, truth).sum()
    return float(inter / union) if union else 1.0


def inpaint(unet: Any, scheduler_config: dict[str, Any], model_type: str, occupied: Any, free: Any, *,
            steps: int, seed: int, batch: int = 8, condition: Any = None,
            prior_skip: float = 0.0, sampler: str = "ddim") -> npt.NDArray[np.float32]:
    """DDIM (eta 0) or DDPM occupancy inpainting; returns the final clean samples ``(N, z, x, y)`` float32.

    ``occupied``/``free``: observed masks ``(N, z, x, y)`` bool. Observed voxels end exactly at +1
    (occupied) / -1 (free).
    """
    import torch
    from diffusers import DDIMScheduler, DDPMScheduler

    from occdiff.model.unet import condition_channels, denoise, model_input, prior_skip_term

    param = next(unet.parameters())
    device, dtype = param.device, param.dtype
    cfg = {k: v for k, v in scheduler_config.items() if not k.startswith("_")}
    outs = []
    gen = torch.Generator(device="cpu").manual_seed(seed)
    unet.eval()
    with torch.inference_mode():
        for lo in range(0, len(occupied), batch):
            occ = torch.from_numpy(np.ascontiguousarray(occupied[lo:lo + batch])).to(device)
            fre = torch.from_numpy(np.ascontiguousarray(free[lo:lo + batch])).to(device)
            known = occ | fre
            x_known = torch.where(occ, 1.0, -1.0).to(device, dtype)
            occ_f, fre_f = occ.to(dtype), fre.to(dtype)
            cond = condition_channels(occ, fre, model_type, condition)
            skip = prior_skip_term(cond, model_type, condition, prior_skip)
            sched = (DDPMScheduler if sampler == "ddpm" else DDIMScheduler).from_config(cfg)
            sched.set_timesteps(steps)
            kw = {"generator": gen} if sampler == "ddpm" else {}
            x = torch.randn(occ.shape, generator=gen).to(device, dtype)
            for t in sched.timesteps:
                noise = torch.randn(occ.shape, generator=gen).to(device, dtype)
                x = torch.where(known, sched.add_noise(x_known, noise, t.reshape(1)), x)
                out = denoise(unet, model_input(x, occ_f, fre_f, model_type, cond=cond), t.to(device), skip)
                x = sched.step(out.to(dtype), t, x, **kw).prev_sample
            x = torch.where(known, x_known, x)
            outs.append(x.float().cpu().numpy())
    return np.concatenate(outs)


def validate(unet: Any, scheduler: Any, model_type: str, val: ValidationSet, *, steps: int, seed: int,
             condition: Any = None, prior_skip: float = 0.0, sampler: str = "ddim") -> dict[str, Any]:
    """Whole-cube IoU per kind at the best threshold, plus the sensor-only IoU for reference.

    Returns ``{"rc", "fc", "threshold", "sensor_rc", "sensor_fc", "by_threshold": {t: [rc, fc]}}``.
    """
    samples = {}
    for kind, (_, occ, free) in val.cubes.items():
        samples[kind] = inpaint(unet, dict(scheduler.config), model_type, occ, free, steps=steps, seed=seed,
                                condition=condition, prior_skip=prior_skip, sampler=sampler)
    by_t: dict[str, list[float]] = {}
    for th in THRESHOLDS:
        by_t[f"{th:+.1f}"] = [round(iou(samples[k] > th, val.cubes[k][0]), 4) for k in ("rc", "fc")]
    best = max(by_t, key=lambda k: (sum(by_t[k]), -abs(float(k))))  # ties: the threshold nearest 0
    return {"rc": by_t[best][0], "fc": by_t[best][1], "threshold": float(best),
            "sensor_rc": round(iou(val.cubes["rc"][1], val.cubes["rc"][0]), 4),
            "sensor_fc": round(iou(val.cubes["fc"][1], val.cubes["fc"][0]), 4),
            "by_threshold": by_t}
