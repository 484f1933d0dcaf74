"""``occdiff ros``: the robot loop on a live ROS 2 robot over rmw_zenoh, with no ROS installed.

    occdiff ros --router tcp/192.168.1.10:7447 --cloud-topic /ouster/points --map-frame map \\
        --server tcp/10.0.0.5:7447

occdiff joins the robot's Zenoh router (``ros2 run rmw_zenoh_cpp rmw_zenohd``) as a client, reads
the clouds and the robot's transforms, builds the map, asks the prediction server for predictions
(``--server``, as for ``occdiff robot``; ``none``: sensor only) and publishes the merged map and the
frontiers back on the robot's ROS graph, where ``ros2 topic list``, RViz and Foxglove see them.
"""

from __future__ import annotations

import argparse
import os
import time

from occdiff.client.robot_cli import add_cube_anchor_argument, add_server_arguments
from occdiff.client.view import add_view_argument

__all__ = ["add_arguments", "run"]

TOPICS_HELP = """\
topics read:
  CLOUD_TOPIC          sensor_msgs/msg/PointCloud2 (best effort, depth 5); points in the cloud's
                       header.frame_id
  /tf                  tf2_msgs/msg/TFMessage, the robot's dynamic transforms
  /tf_static           tf2_msgs/msg/TFMessage, transient local (history asked from the
                       publisher's cache on joining)
  ODOM_TOPIC           nav_msgs/msg/Odometry, only with --odom-topic: adds the transform
                       header.frame_id -> child_frame_id
topics written (reliable, volatile, depth 1; stamped with the latest cloud's stamp):
  MAP_TOPIC            sensor_msgs/msg/PointCloud2 in MAP_FRAME: the centres of the occupied
                       voxels of the merged map, fields x y z (float32, metres), probability
                       (float32) and observed (uint8: 1 seen by the sensor, 0 predicted only)
  OCTOMAP_TOPIC        octomap_msgs/msg/Octomap in MAP_FRAME: the merged map as a binary OcTree
                       (occupied and free)
  FRONTIER_TOPIC       visualization_msgs/msg/MarkerArray in MAP_FRAME: a DELETEALL marker, then
                       one sphere list (namespace "frontiers") at the frontiers of the last round
frames:
  MAP_FRAME            the fixed frame the map is built in; every cloud is transformed
                       MAP_FRAME <- header.frame_id at its stamp (chain resolved, interpolated)
  SENSOR_FRAME         where the beams start (default: the cloud's own frame)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = TOPICS_HELP
    ros = parser.add_argument_group("ROS 2 graph")
    ros.add_argument("--router", action="append", default=None, metavar="LOCATOR",
                     help="the robot's Zenoh router, e.g. tcp/192.168.1.10:7447 (repeatable; default "
                          "tcp/127.0.0.1:7447)")
    ros.add_argument("--zenoh-config", default=None, metavar="FILE",
                     help="Zenoh JSON5 file loaded first (TLS) (default: $OCCDIFF_ZENOH_CONFIG)")
    ros.add_argument("--domain-id", type=int, default=None, help="ROS domain id (default: $ROS_DOMAIN_ID, else 0)")
    ros.add_argument("--distro", choices=("humble", "jazzy", "kilted", "rolling"), default="jazzy",
                     help="the robot's ROS 2 distro: type hashes and message layouts (default jazzy)")
    ros.add_argument("--node-name", default="occdiff", help="occdiff's ROS node name (default occdiff)")
    ros.add_argument("--namespace", default="/", help="occdiff's ROS namespace (default /)")
    top = parser.add_argument_group("topics and frames")
    top.add_argument("--cloud-topic", default="/ouster/points", help="PointCloud2 input (default /ouster/points)")
    top.add_argument("--tf-topic", default="/tf", help="dynamic transforms ('' to ignore; default /tf)")
    top.add_argument("--tf-static-topic", default="/tf_static", help="static transforms (default /tf_static)")
    top.add_argument("--odom-topic", default=None, help="an Odometry input as one more transform (default none)")
    top.add_argument("--map-frame", default="map", help="the fixed frame of the map (default map)")
    top.add_argument("--sensor-frame", default=None, help="the frame the beams start from (default: the cloud's)")
    top.add_argument("--map-topic", default="/occdiff/map", help="map PointCloud2 output (default /occdiff/map)")
    top.add_argument("--octomap-topic", default="/occdiff/octomap",
                     help="map Octomap output (default /occdiff/octomap)")
    top.add_argument("--frontier-topic", default="/occdiff/frontiers",
                     help="frontier MarkerArray output (default /occdiff/frontiers)")
    top.add_argument("--publish-hz", type=float, default=2.0, help="output rate, Hz (default 2)")
    top.add_argument("--queue-depth", type=int, default=1,
                     help="clouds waiting at most; a newer cloud drops the oldest, counted (default 1: "
                          "always the newest cloud)")
    top.add_argument("--tf-wait-s", type=float, default=0.3,
                     help="seconds a cloud waits for its transform before it is dropped (default 0.3)")
    srv = parser.add_argument_group("predictions")
    add_server_arguments(srv, server_help="tcp/HOST:PORT (Zenoh) or http://HOST:PORT of a prediction server, "
                                          "repeatable; 'none' (default): the sensor-only map",
                         robot_id_help="this robot's id at the server (default robot)")
    srv.add_argument("--predict-every", type=int, default=4, help="clouds between prediction rounds")
    add_cube_anchor_argument(srv)
    srv.add_argument("--merge", choices=("pmm", "osmm"), default="pmm", help="merge method (default pmm)")
    srv.add_argument("--deadline-s", type=float, default=15.0, help="budget of one request, seconds")
    run_ = parser.add_argument_group("run")
    run_.add_argument("--duration-s", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    run_.add_argument("--stats-every-s", type=float, default=10.0, help="seconds between status lines")
    add_view_argument(run_)


def run(args: argparse.Namespace) -> int:
    import json
    import logging
    import threading

    from occdiff.client.robot import RobotConfig
    from occdiff.client.robot_cli import parse_servers
    from occdiff.client.ros2.node import RosConfig, RosRobot
    from occdiff.client.view import open_view

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    domain = args.domain_id if args.domain_id is not None else int(os.environ.get("ROS_DOMAIN_ID") or 0)
    zcfg = args.zenoh_config if args.zenoh_config is not None else os.environ.get("OCCDIFF_ZENOH_CONFIG") or None
    cfg = RosConfig(endpoints=tuple(args.router or ("tcp/127.0.0.1:7447",)), zenoh_config=zcfg, domain_id=domain,
                    distro=args.distro, node=args.node_name, namespace=args.namespace, cloud_topic=args.cloud_topic,
                    tf_topic=args.tf_topic, tf_static_topic=args.tf_static_topic, odom_topic=args.odom_topic,
                    map_frame=args.map_frame, sensor_frame=args.sensor_frame, map_topic=args.map_topic,
                    octomap_topic=args.octomap_topic, frontier_topic=args.frontier_topic,
                    publish_hz=args.publish_hz, queue_depth=args.queue_depth, tf_wait_s=args.tf_wait_s)
    zenoh_servers, http = parse_servers(args.server or ["none"])
    client = None
    if zenoh_servers or http:
        from occdiff.client.transports import ClientConfig, PredictionClient

        token = args.token if args.token is not None else os.environ.get("OCCDIFF_API_TOKEN") or None
        client = PredictionClient(ClientConfig(robot_id=args.robot_id, zenoh=zenoh_servers, http=http, token=token,
                                               deadline_s=args.deadline_s, zenoh_config=zcfg))
    robot = RobotConfig(merge=(args.merge,), predict_every=args.predict_every if client is not None else 0,
                        deadline_s=args.deadline_s, cube_anchor_m=args.cube_anchor)
    stop = threading.Event()
    t0 = time.monotonic()
    try:
        with open_view(args.view, command="occdiff ros") as view, RosRobot(cfg, robot, client) as ros:
            view.attach(ros.loop)
            print(f"occdiff ros: node {cfg.namespace.rstrip('/')}/{cfg.node} on {list(cfg.endpoints)} (domain "
                  f"{domain}, {cfg.distro}); reading {cfg.cloud_topic}, publishing {cfg.map_topic}, "
                  f"{cfg.octomap_topic}, {cfg.frontier_topic} in {cfg.map_frame}", flush=True)
            try:
                while not stop.is_set():
                    left = None if args.duration_s is None else args.duration_s - (time.monotonic() - t0)
                    if left is not None and left <= 0:
                        break
                    ros.spin(min(args.stats_every_s, left) if left is not None else args.stats_every_s)
                    s = ros.stats()
                    lat = s["latency_ms"]
                    print(f"occdiff ros: {s['counts'].get('clouds_mapped', 0)} clouds mapped, "
                          f"{s['clouds_dropped_queue']} dropped (queue), {s['sequence_gaps']} lost (sequence gaps), "
                          f"latency p99 {lat['p99']:.0f} ms" if lat else "occdiff ros: no cloud mapped yet",
                          flush=True)
            except KeyboardInterrupt:
                pass
            print(json.dumps(ros.stats(), indent=1), flush=True)
    finally:
        if client is not None:
            client.close()
    return 0
