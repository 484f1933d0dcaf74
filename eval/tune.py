"""``occdiff eval tune-geo``: tune :class:`~occdiff.eval.baselines.GeoParams` on validation (and training) cubes.

Prints the best parameters and their validation score (mean over kinds of pooled whole-cube IoU)
and the per-kind IoU of the defaults and of the best; ``--json`` writes every evaluated setting.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.eval.baselines import GeoParams, geometric_completion, sensor_only, tune_geometric
from occdiff.eval.heldout import load_cubes
from occdiff.shared.cube import OCCUPIED, UNKNOWN
from occdiff.shared.errors import DataError
from occdiff.shared.metrics import occupancy_metrics
from occdiff.sim.shards import KIND_CODES, kind_codes

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--data", type=Path, required=True, help="dataset folder (manifest.json, val/shard-*.npz)")
    a("--split", default="val",
      help="split(s) to tune on, comma-separated: val, train or train,val (default: val); never test")
    a("--kinds", default="rc,fc", help="comma-separated cube kinds to tune on (default: rc,fc)")
    a("--limit", type=int, default=200, help="cubes per kind and split, the first in shard order (default: 200)")
    a("--method", default="coordinate", choices=("coordinate", "full"), help="search method")
    a("--passes", type=int, default=2, help="passes of the coordinate search (default: 2)")
    a("--json", type=Path, default=None, help="write best parameters and the search history here")


def _per_kind(data: dict[str, Any], params: GeoParams | None) -> dict[str, float]:
    true, inside = data["truth"] == OCCUPIED, data["truth"] != UNKNOWN
    out = {}
    for name, code in KIND_CODES.items():
        sel = data["kind"] == code
        if sel.any():
            pred = sensor_only(data["observed"][sel]) if params is None else geometric_completion(
                data["observed"][sel], params)
            out[name] = occupancy_metrics(pred, true[sel], region=inside[sel])["iou"]
    return out


def run(args: argparse.Namespace) -> int:
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    splits = [sp.strip() for sp in args.split.split(",") if sp.strip()]
    if not splits or any(sp not in ("train", "val") for sp in splits):
        raise DataError(f"--split takes train and/or val (tuning on test would leak it), got {args.split!r}",
                        field="split")
    parts = [load_cubes(args.data, sp, kinds=kinds, limit=args.limit) for sp in splits]
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    t0 = time.perf_counter()
    best, history = tune_geometric(data, method=args.method, passes=args.passes, progress=True)
    wall = time.perf_counter() - t0
    report = {
        "data": str(args.data), "split": args.split, "limit": args.limit, "kinds": list(kinds),
        "n_cubes": {k: int(np.sum(data["kind"] == c)) for k, c in zip(kinds, kind_codes(kinds) or [], strict=True)},
        "best": asdict(best), "best_score": max(h["score"] for h in history),
        "iou_sensor_only": _per_kind(data, None), "iou_defaults": _per_kind(data, GeoParams()),
        "iou_best": _per_kind(data, best), "evaluated": len(history), "wall_s": wall, "history": history,
    }
    print(f"best GeoParams: {report['best']}")
    print(f"mean whole-cube IoU {report['best_score']:.4f} over {report['n_cubes']} cubes, {len(history)} settings, "
          f"{wall:.0f} s")
    for key in ("iou_sensor_only", "iou_defaults", "iou_best"):
        print(f"  {key:16s} " + "  ".join(f"{k} {v:.4f}" for k, v in report[key].items()))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
