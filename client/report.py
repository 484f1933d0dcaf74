"""The report folder of a robot-loop run (``occdiff robot --out DIR``, ``occdiff demo``).

Files written (all under ``out``):

- ``metrics.json``: :meth:`RobotLoop.summary` without the timings: final and over-time map metrics
  (BL vs merged), prediction counts and latencies, the availability events, the config;
- ``timings.json``: per-step timing statistics (ms) and every pose's timings;
- ``predictions.json``: one record per request (kind, origin, samples, latency, server times, merged voxels);
- ``overview.png``: the whole map from above (sensor only | merged | ground truth);
- ``snapshot-NN.png``: Fig.-1-like views around the robot during the run;
- ``metrics.png``: IoU / precision / recall over the run;
- ``README.md``: a short human summary linking the rest.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import DataError

if TYPE_CHECKING:
    from occdiff.client.robot import RobotLoop

__all__ = ["format_summary", "json_default", "write_report"]

REGIONS = ("explored", "explored_unobserved", "frontier", "frontier_unobserved")


def json_default(o: Any) -> Any:
    """``json.dumps(default=...)`` for numpy scalars and arrays, paths and sets."""
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, set | frozenset):
        return sorted(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _dump(path: Path, obj: Any) -> Path:
    path.write_text(json.dumps(obj, indent=2, default=json_default, allow_nan=False) + "\n")
    return path


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def format_summary(summary: dict[str, Any]) -> list[str]:
    """Markdown lines: the final metrics table and the prediction statistics."""
    lines: list[str] = []
    final = summary.get("final") or {}
    methods = ["bl", *summary.get("merge", [])]
    if any(r in final for r in REGIONS):
        lines += ["| region | map | IoU | precision | recall | predicted occupied | true occupied |",
                  "|---|---|---|---|---|---|---|"]
        for region in REGIONS:
            block = final.get(region)
            if not block:
                continue
            for m in methods:
                s = block.get(m)
                if s is None:
                    continue
                name = "sensor only (BL)" if m == "bl" else f"merged ({m.upper()})"
                lines.append(f"| {region} | {name} | {_fmt(s['iou'])} | {_fmt(s['precision'])} | {_fmt(s['recall'])} "
                             f"| {s['predicted']} | {s['true']} |")
        lines.append("")
    p = summary.get("predictions", {})
    lat, comp = p.get("latency_s", {}), p.get("compute_s", {})
    kinds = p.get("by_kind", {})
    lines += [f"- prediction rounds: {p.get('rounds', 0)} (deferred while the server was busy: "
              f"{p.get('rounds_deferred_busy', 0)}); requests {p.get('submitted', 0)}, merged {p.get('ok', 0)}, "
              f"failed {sum(p.get('failed', {}).values())} {p.get('failed') or ''}, unfinished {p.get('unfinished', 0)}",
              f"- robot-centric cubes: {kinds.get('rc', {}).get('ok', 0)} merged, unknown share "
              f"{_fmt(kinds.get('rc', {}).get('unknown_fraction_mean'))}; frontier-centric: "
              f"{kinds.get('fc', {}).get('ok', 0)} merged, unknown share "
              f"{_fmt(kinds.get('fc', {}).get('unknown_fraction_mean'))}",
              f"- request latency (submit to result) median {_fmt(lat.get('median'), 2)} s, p90 "
              f"{_fmt(lat.get('p90'), 2)} s; server compute median {_fmt(comp.get('median'), 2)} s; "
              f"transports {p.get('transports') or {}}"]
    t = summary.get("timings_ms", {})

    def med(k: str) -> str:
        return _fmt((t.get(k) or {}).get("median"), 1)

    lines.append(f"- per pose (median ms): scan source {med('source')}, map insert {med('insert')}, "
                 f"merge {med('merge')} (per cube {med('merge_cube')}), frontier selection {med('frontiers')}, "
                 f"cube cut + submit {med('submit')}, evaluation {med('metrics')}")
    first = p.get("first_failure")
    if first:
        lines.append(f"- first failed request: {first['request_id']} at pose {first['pose']}: {first['code']}: "
                     f"{first['message']}")
    ev = summary.get("availability", [])
    if ev:
        lines.append("- prediction availability: " + "; ".join(
            f"pose {e['pose']}: {e['status']} ({e['reason']})" for e in ev[-8:]))
    return lines


def _overview_snapshot(loop: RobotLoop) -> tuple[Any, Any]:
    """The primary map's occupied extent (sliced at the region geometry's heights) and its truth."""
    from occdiff.client.render import MapSnapshot, take_snapshot

    m = loop.primary
    occ = m.occupied_voxels("sensor")
    if len(occ) == 0 or not loop.trajectory:
        return None, None
    traj = np.asarray(loop.trajectory)
    rg = loop.config.region_geometry
    oz = rg.origin_for_center(np.median(traj, axis=0))[2]
    pred = m.occupied_voxels("merged")
    allv = np.concatenate([occ, pred]) if len(pred) else occ
    lo = allv.min(axis=0) - 5
    hi = allv.max(axis=0) + 6
    lo_t = (int(lo[0]), int(lo[1]), int(oz))
    shape = (rg.nz, int(hi[0] - lo[0]), int(hi[1] - lo[1]))
    snap: MapSnapshot = take_snapshot(m, lo_t, shape, robot=traj[-1], trajectory=traj,
                                      title=f"{loop.source.name}: whole map after {len(loop.poses)} poses")
    truth = None
    if loop.truth is not None:
        nz, nx, ny = shape
        occ_t = np.asarray(loop.truth.occupied_block(lo_t, (nx, ny, nz)), dtype=bool).transpose(2, 0, 1)
        truth = np.where(occ_t, OCCUPIED, FREE).astype(np.uint8)
        # only what the robot's explored region covers, so the panels compare like with like
        region = loop.explored
        if region.box is not None:
            mask = np.zeros(shape, dtype=bool)
            rlo, rsh = region.box
            a = np.array([rlo[2] - lo_t[2], rlo[0] - lo_t[0], rlo[1] - lo_t[1]])
            src = [slice(max(0, -a[i]), min(rsh[i], shape[i] - a[i])) for i in range(3)]
            dst = [slice(max(0, a[i]), max(0, a[i]) + (src[i].stop - src[i].start)) for i in range(3)]
            if all(s.stop > s.start for s in src):
                mask[tuple(dst)] = region.mask[tuple(src)]
            truth = np.where(mask, truth, UNKNOWN).astype(np.uint8)
    return snap, truth


def write_report(loop: RobotLoop, out: str | Path, *, title: str = "occdiff robot run",
                 notes: Sequence[str] = (), pictures: bool = True, wall_s: float | None = None) -> dict[str, Path]:
    """Write the report folder (see the module docstring); returns the files by name."""
    from occdiff.client.render import plot_metrics, render_overview, render_snapshot

    folder = Path(out)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise DataError(f"cannot create the report folder {folder}: {exc}", field="out") from None
    summary = loop.summary()
    timings = summary.pop("timings_ms")
    summary["config"] = loop.config.to_dict()
    if wall_s is not None:
        summary["wall_s"] = round(wall_s, 2)
    files: dict[str, Path] = {}
    files["metrics"] = _dump(folder / "metrics.json", summary)
    files["timings"] = _dump(folder / "timings.json", {"summary_ms": timings,
                                                       "poses": [dataclasses.asdict(p) for p in loop.poses]})
    files["predictions"] = _dump(folder / "predictions.json",
                                 [dataclasses.asdict(r) for r in loop.predictions.values()])
    t_pics = time.perf_counter()
    if pictures:
        snap, truth = _overview_snapshot(loop)
        if snap is not None:
            files["overview"] = render_overview(snap, folder / "overview.png", truth=truth)
        for i, s in enumerate(loop.snapshots):
            files[f"snapshot-{i:02d}"] = render_snapshot(s, folder / f"snapshot-{i:02d}.png")
        if loop.history and any("explored" in h for h in loop.history):
            files["metrics_plot"] = plot_metrics(loop.history, folder / "metrics.png")
    pics_s = time.perf_counter() - t_pics
    summary_full = dict(summary, timings_ms=timings)
    lines = [f"# {title}", ""]
    lines += [f"- source: `{loop.source.name}`, {len(loop.poses)} poses; merge: "
              f"{', '.join(m.upper() for m in loop.config.merge)}; model: `{loop.model_id}`"]
    if wall_s is not None:
        lines.append(f"- wall time: {wall_s:.1f} s (pictures {pics_s:.1f} s)")
    lines += [f"- {n}" for n in notes]
    lines += ["", "## Map quality against ground truth (occupied voxels)", "",
              "Regions: *explored* = the union of the 6.4 x 6.4 x 2.3 m cubes around every pose; *frontier* = "
              "the union of the frontier-centric cubes requested; *_unobserved* = the part the sensor has not "
              "observed (where only predictions can add anything).", ""]
    lines += format_summary(summary_full)
    lines += ["", "## Files", ""]
    for p in files.values():
        lines.append(f"- [{p.name}]({p.name})")
    pics = [p for p in files.values() if p.suffix == ".png"]
    if pics:
        lines += ["", "## Pictures", "", "Observed occupied voxels green, predicted red (light: floor), frontiers "
                  "yellow, graph vertices gray, trajectory purple; dashed boxes: the cubes of that round (blue RC, "
                  "orange FC).", ""]
        lines += [f"![{p.stem}]({p.name})" for p in pics]
    files["readme"] = folder / "README.md"
    files["readme"].write_text("\n".join(lines) + "\n")
    return files
