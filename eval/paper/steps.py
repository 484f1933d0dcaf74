"""Quality against step count for DDPM, DDIM and DPM-Solver++ (to pick a faster default sampler).

The cubes are RC and FC cubes the runs predicted (sensor cube sent, ground truth),
``plan.sweep_cubes`` of each kind of each world spread over its run (held out: the model never saw these worlds). For
every sampler and step count each cube gets one inpainting sample (the same seed for a cube across
the grid), all cubes in one engine batch; scores are pooled IoU / F1 of occupied voxels over the
whole in-world cube and over its unobserved part, per kind, and seconds per sample.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from occdiff.eval.paper.runs import CubeRecord
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.metrics import counts_to_metrics, occupancy_counts

__all__ = ["pick_sweep_cubes", "step_sweep"]


def pick_sweep_cubes(cubes: Sequence[CubeRecord], worlds: Sequence[str], per_kind: int) -> list[CubeRecord]:
    """``per_kind`` RC and FC cubes of each world, spread evenly over its run (middle ones first)."""
    out: list[CubeRecord] = []
    for w in worlds:
        for kind in ("rc", "fc"):
            sel = [c for c in cubes if c.world == w and c.kind == kind]
            if not sel:
                continue
            n = min(per_kind, len(sel))
            out += [sel[int((2 * i + 1) * len(sel) // (2 * n))] for i in range(n)]
    return out


def step_sweep(engine: Any, cubes: Sequence[CubeRecord], samplers: Sequence[str], steps: Sequence[int], *,
               seed: int = 0, progress: bool = True) -> dict[str, Any]:
    """Score one sample per cube for every (sampler, steps); returns ``{"rows": [...], "cubes": {...}}``."""
    from occdiff.server.jobs import Job

    rows: list[dict[str, Any]] = []
    grid = [(s, n) for s in samplers if s in engine.samplers for n in steps if n <= engine.max_steps]
    bar = None
    if progress:
        from occdiff.shared.progress import progress_bar

        bar = progress_bar(total=len(grid), desc="paper: sampler x steps", unit="setting")
    try:
        for sampler, n in grid:
            jobs = [Job(occupied=c.observed == OCCUPIED, free=c.observed == FREE, n_samples=1, steps=n,
                        sampler=sampler, seed=seed * 7919 + i) for i, c in enumerate(cubes)]
            t = time.perf_counter()
            preds = [r[0] for r in engine.run(jobs)]
            dt = time.perf_counter() - t
            if bar is not None:
                bar.update(1)
            row: dict[str, Any] = {"sampler": sampler, "steps": n, "seconds_per_sample": dt / len(cubes)}
            for kind in ("rc", "fc", "all"):
                sel = [(c, p) for c, p in zip(cubes, preds, strict=True) if kind == "all" or c.kind == kind]
                if not sel:
                    continue
                whole = np.zeros(3, dtype=np.int64)
                unobs = np.zeros(3, dtype=np.int64)
                for c, p in sel:
                    inside = c.truth != UNKNOWN
                    true = c.truth == OCCUPIED
                    w = occupancy_counts(p, true, region=inside)
                    u = occupancy_counts(p, true, region=inside & (c.observed == UNKNOWN))
                    whole += (w["tp"], w["fp"], w["fn"])
                    unobs += (u["tp"], u["fp"], u["fn"])
                mw = counts_to_metrics(*(int(v) for v in whole))
                mu = counts_to_metrics(*(int(v) for v in unobs))
                row[kind] = {"n": len(sel), "iou": mw["iou"], "f1": mw["f1"], "iou_unobserved": mu["iou"],
                             "f1_unobserved": mu["f1"], "precision_unobserved": mu["precision"],
                             "recall_unobserved": mu["recall"]}
            rows.append(row)
    finally:
        if bar is not None:
            bar.close()
    kinds = {k: sum(1 for c in cubes if c.kind == k) for k in ("rc", "fc")}
    return {"rows": rows, "cubes": kinds, "seed": seed}
