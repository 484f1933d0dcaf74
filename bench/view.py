"""What the live view (``--view rerun+save:``) costs the robot loop: env2's whole tour, sensor only,
the map logged every 4 poses (the cadence of a prediction round at ``--predict-every 4``), once
with the view and once without. Measures the time the view takes on the loop's thread (building
frames: the map's voxel sets, colours, thinning) per pose and per map frame, the whole run's wall
time both ways, the frames logged and dropped, and the size of the ``.rrd``.

    python -m occdiff.bench.view --json bench/results/view-cpu.json [--columns 1024] [--max-points 200000]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.bench import module_main


def _stats(ms: list[float]) -> dict[str, float | int]:
    a = np.asarray(ms, dtype=np.float64)
    return {"n": len(a), "median": round(float(np.median(a)), 3), "p99": round(float(np.percentile(a, 99)), 3),
            "max": round(float(a.max()), 3)}


def run_once(columns: int, view_path: Path | None, max_points: int, map_every: int) -> dict[str, Any]:
    from occdiff.client.robot import RobotConfig, RobotLoop
    from occdiff.client.scans import LidarSettings
    from occdiff.client.view import ViewSpec
    from occdiff.client.view.frames import FrameBuilder, LiveView
    from occdiff.client.view.rerun_sink import RerunSink
    from occdiff.sim.buildings import make_world

    cfg = RobotConfig(lidar=LidarSettings(columns=columns), metrics_every=0, snapshots=0)
    pose_ms: list[float] = []
    map_ms: list[float] = []
    out: dict[str, Any] = {}

    class Timed(LiveView):
        def on_pose(self, loop: Any, rec: Any) -> None:
            n = self.builder._last_map_pose
            t = time.perf_counter()
            super().on_pose(loop, rec)
            ms = (time.perf_counter() - t) * 1e3
            (map_ms if self.builder._last_map_pose != n else pose_ms).append(ms)

    with RobotLoop(make_world("env2"), None, cfg) as loop:
        view = None
        if view_path is not None:
            sink = RerunSink(ViewSpec("save", path=view_path), command="bench view")
            sink.start()
            view = Timed(FrameBuilder(max_points=max_points, map_every=map_every), sink)
            view.attach(loop)
        t = time.perf_counter()
        loop.run(progress=False)
        out["loop_s"] = round(time.perf_counter() - t, 3)
        if view is not None:
            t = time.perf_counter()
            view.close()
            out["close_s"] = round(time.perf_counter() - t, 3)
            out.update(frames_logged=sink.logged, frames_dropped=sink.dropped, frames_thinned=view.builder.thinned,
                       view_ms_per_pose=_stats(pose_ms), view_ms_per_map_frame=_stats(map_ms))
            assert view_path is not None
            out["rrd_mb"] = round(view_path.stat().st_size / 2**20, 2)
        out["poses"] = len(loop.poses)
        out["observed_occupied_voxels"] = int(len(loop.primary.occupied_voxels("sensor")))
        out["loop_ms_per_pose"] = _stats(loop.timings["total"])
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=None, help="write the result here")
    parser.add_argument("--columns", type=int, default=1024, help="simulated LiDAR columns (64 beams each)")
    parser.add_argument("--max-points", type=int, default=200_000, help="the view's cap per layer")
    parser.add_argument("--map-every", type=int, default=4, help="poses between map frames")


def run(args: argparse.Namespace) -> int:
    from occdiff.shared.machine import describe_machine as machine

    run_once(64, None, args.max_points, args.map_every)  # compile the map's kernels first
    with tempfile.TemporaryDirectory() as tmp:
        with_view = run_once(args.columns, Path(tmp) / "bench.rrd", args.max_points, args.map_every)
    without = run_once(args.columns, None, args.max_points, args.map_every)
    result = {"machine": machine(), "world": "env2 (whole tour, sensor only)", "columns": args.columns,
              "max_points": args.max_points, "map_every": args.map_every, "with_view": with_view,
              "without_view": without,
              "wall_overhead": round(with_view["loop_s"] / without["loop_s"] - 1.0, 4)}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__, raw_description=True))
