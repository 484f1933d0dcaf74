"""``occdiff ros`` under an OS1-64's load: 65,536-point clouds at 10 Hz with their transforms,
published over a real Zenoh router in rmw_zenoh's format, mapped by :class:`RosRobot` with the map,
octomap and frontiers published at 2 Hz. Measures cloud-to-map-update latency (sample received
-> scan in the map) and counts every cloud not mapped (queue drops, sequence gaps).

    python -m occdiff.bench.ros --json bench/results/ros-cpu.json [--seconds 30]

``--label`` names the code measured in the JSON (e.g. ``before`` / ``after`` when two versions are
run one after the other on the same machine, which is the only fair comparison on a shared CPU).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.bench import module_main, write_json

TARGET_P99_MS = 100.0


def frames(n: int) -> list[Any]:
    from occdiff.client.scans import LidarSettings, SimulatedSource
    from occdiff.sim.buildings import make_world

    return list(SimulatedSource(make_world("env2"), LidarSettings(columns=1024, spacing=0.25), max_frames=n))


def sensor_points(f: Any) -> np.ndarray:
    c, s = math.cos(f.yaw), math.sin(f.yaw)
    d = f.points.astype(np.float64) - f.origin
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def bench(seconds: float, rate_hz: float, publish_hz: float, n_frames: int, label: str | None = None) -> dict[str, Any]:
    import zenoh

    from occdiff.client.robot import RobotConfig
    from occdiff.client.ros2.graph import RosGraph
    from occdiff.client.ros2.keys import Qos
    from occdiff.client.ros2.messages import POINTCLOUD2, TF_MESSAGE, codec
    from occdiff.client.ros2.node import RosConfig, RosRobot
    from occdiff.commands_router import RouterSettings, router_config
    from occdiff.shared.machine import describe_machine as machine
    from occdiff.testing import free_port

    c = codec("jazzy")
    fr = frames(n_frames)
    clouds = []
    for f in fr:  # a full revolution of 64 x 1024 beams; no-return beams are NaN rows, as a driver sends
        pts = np.full((64 * 1024, 3), np.nan, dtype=np.float32)
        sp = sensor_points(f)
        pts[:len(sp)] = sp
        clouds.append(pts)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rec: dict[str, Any] = {"benchmark": "ros", "label": label, "machine": machine(),
                           "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                           "settings": {"seconds": seconds, "cloud_hz": rate_hz, "publish_hz": publish_hz,
                                        "points_per_cloud": int(clouds[0].shape[0]), "poses": n_frames,
                                        "max_range_m": 7.0}}
    rec["machine"]["load_avg_1min_start"] = os.getloadavg()[0]
    with zenoh.open(router_config(RouterSettings(listen=(endpoint,), config_file=None, duration_s=None))):
        robot = RosGraph([endpoint], c, node="fake_ouster")
        pub_cloud = robot.advertise("/ouster/points", POINTCLOUD2, Qos(reliability=2, depth=5))
        pub_tf = robot.advertise("/tf", TF_MESSAGE, Qos(depth=100))
        ros = RosRobot(RosConfig(endpoints=(endpoint,), publish_hz=publish_hz), RobotConfig(predict_every=0))
        time.sleep(1.0)
        stop = threading.Event()
        worker = threading.Thread(target=ros.spin, kwargs={"stop": stop})
        worker.start()
        t = c.types
        sent = 0
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < seconds:
                f = fr[sent % len(fr)]
                stamp = 1000.0 + sent / rate_hz
                tr = t["geometry_msgs/msg/Transform"](t["geometry_msgs/msg/Vector3"](*(float(v) for v in f.origin)),
                                                      t["geometry_msgs/msg/Quaternion"](0.0, 0.0, math.sin(f.yaw / 2),
                                                                                        math.cos(f.yaw / 2)))
                msg = t[TF_MESSAGE]([t["geometry_msgs/msg/TransformStamped"](c.header("map", stamp), "os_sensor", tr)])
                pub_tf.publish(msg, c)
                pub_cloud.publish(c.pointcloud2(clouds[sent % len(fr)], "os_sensor", stamp), c)
                sent += 1
                time.sleep(max(0.0, t0 + sent / rate_hz - time.monotonic()))
            time.sleep(1.0)
        finally:
            stop.set()
            worker.join(30)
        stats = ros.stats()
        ins = np.asarray(ros.loop.timings["insert"])
        stats["insert_ms"] = {"median": float(np.median(ins)), "p99": float(np.percentile(ins, 99))} if len(ins) else None
        ros.close()
        robot.close()
    rec["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    mapped = stats["counts"].get("clouds_mapped", 0)
    lat = stats["latency_ms"] or {}
    rec["result"] = {"clouds_sent": sent, "clouds_received": stats["clouds_received"], "clouds_mapped": mapped,
                     "dropped_queue": stats["clouds_dropped_queue"], "sequence_gaps": stats["sequence_gaps"],
                     "other_drops": {k: v for k, v in stats["counts"].items() if k.startswith("dropped_")},
                     "latency_ms": lat, "publish_ms": stats["publish_ms"], "published": stats["counts"].get("published"),
                     "snapshot_on_loop_thread_ms": stats.get("snapshot_ms"),
                     "map_observed_voxels": stats["map"]["observed_voxels"],
                     "insert_ms": stats["insert_ms"]}
    accounted = mapped + stats["clouds_dropped_queue"] + stats["sequence_gaps"] + sum(
        rec["result"]["other_drops"].values())
    rec["targets"] = {"latency_p99_<=100ms": bool(lat and lat["p99"] <= TARGET_P99_MS),
                      "every_cloud_mapped_or_dropped_by_policy": accounted >= sent and stats["sequence_gaps"] == 0}
    return rec


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--publish-hz", type=float, default=2.0)
    parser.add_argument("--poses", type=int, default=20)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--label", default=None, help="names the code measured (e.g. a commit) in the JSON")


def run(args: argparse.Namespace) -> int:
    rec = bench(args.seconds, args.rate_hz, args.publish_hz, args.poses, args.label)
    print(json.dumps(rec["result"], indent=1), json.dumps(rec["targets"]))
    if args.json:
        write_json(args.json, rec)
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__.splitlines()[0]))
