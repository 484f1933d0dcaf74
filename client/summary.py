"""What a robot run records and reports: one record per pose and per request, and the run's JSON summary."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from occdiff.client.robot import RobotLoop

__all__ = ["PoseRecord", "PredictionRecord", "median_p90", "run_summary"]


@dataclass
class PredictionRecord:
    """One request of a round and how it ended.

    Times in seconds; ``submitted_pose`` / ``merged_pose`` are pose indices.
    """

    request_id: str
    round: int
    kind: str  # "rc" | "fc"
    origin: tuple[int, int, int]
    n_samples: int
    submitted_pose: int
    unknown_fraction: float
    ok: bool | None = None
    error: str | None = None
    message: str | None = None  # the failure's full message
    transport: str | None = None
    server: str | None = None
    attempts: int = 0
    latency_s: float | None = None
    queued_s: float | None = None
    compute_s: float | None = None
    batch_size: int | None = None
    merged_pose: int | None = None
    merged_voxels: dict[str, int] = field(default_factory=dict)
    merge_ms: float | None = None
    occupied_only: bool = False  # the cube sent had no free voxel (its frequency takes that regime's map)


@dataclass
class PoseRecord:
    """What one pose did. Times in milliseconds."""

    index: int
    stamp: float
    origin: tuple[float, float, float]
    points: int
    status: str
    in_flight: int  # requests submitted and not finished after this pose
    timings_ms: dict[str, float]


def median_p90(values: list[float]) -> dict[str, float | int | None]:
    """Count, median, 90th percentile, max and mean of ``values`` (all None when there are none)."""
    if not values:
        return {"n": 0, "median": None, "p90": None, "max": None, "mean": None}
    a = np.asarray(values, dtype=np.float64)
    return {"n": len(a), "median": float(np.median(a)), "p90": float(np.percentile(a, 90)),
            "max": float(a.max()), "mean": float(a.mean())}


def run_summary(loop: RobotLoop) -> dict[str, Any]:
    """Everything a report needs of a run, JSON-ready (:meth:`RobotLoop.summary`)."""
    recs = list(loop.predictions.values())
    done = [r for r in recs if r.ok is not None]
    ok = [r for r in done if r.ok]
    failed = Counter(r.error for r in done if not r.ok)
    by_kind: dict[str, Any] = {}
    for kind in ("rc", "fc"):
        rs = [r for r in recs if r.kind == kind]
        by_kind[kind] = {"submitted": len(rs), "ok": sum(1 for r in rs if r.ok),
                         "unknown_fraction_mean": float(np.mean([r.unknown_fraction for r in rs])) if rs else None}
    return {
        "source": loop.source.name,
        "poses": len(loop.poses),
        "model_id": loop.model_id,
        "geometry": loop.geometry.to_dict() if loop.geometry is not None else None,
        "merge": list(loop.config.merge),
        "pacing": loop.pacing_summary(),
        "sensor_height": loop.sensor_height,
        "cube_anchor_m": loop.config.cube_anchor_m,  # None: cubes cut around the sensor
        "final": loop.history[-1] if loop.history else None,
        "predictions": {
            "rounds": loop.counts["rounds"], "rounds_deferred_busy": loop.counts["rounds_deferred_busy"],
            "submitted": len(recs), "ok": len(ok), "failed": dict(failed),
            "unfinished": len(recs) - len(done), "by_kind": by_kind,
            "latency_s": median_p90([r.latency_s for r in ok if r.latency_s is not None]),
            "compute_s": median_p90([r.compute_s for r in ok if r.compute_s is not None]),
            "queued_s": median_p90([r.queued_s for r in ok if r.queued_s is not None]),
            "transports": dict(Counter(r.transport for r in ok)),
            "first_failure": loop.first_failure,
            "server_limits": {"max_samples": loop.max_samples, "max_queue_samples": loop.max_in_flight_samples},
        },
        "status": loop.status,
        "availability": list(loop.events),
        "map": {name: {"observed_voxels": m.n_observed, "predicted_voxels": int(len(m.predicted_voxels())),
                       "scans": m.scans} for name, m in loop.maps.items()},
        "timings_ms": {k: median_p90(v) for k, v in loop.timings.items()},
        "history": loop.history,
    }
