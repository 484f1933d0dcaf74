"""``occdiff ros`` on real Zenoh, no ROS: a fake robot that writes what rmw_zenoh writes replays a
simulated drive (clouds + TF, ``/tf_static`` from a cached publisher sent before occdiff joins);
the map equals what ``occdiff robot`` builds from the same messages in a bag; the published
PointCloud2 / Octomap / MarkerArray decode with rosbags; the graph shows occdiff's node and
topics; bad input is a log line and a counter."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest
import zenoh
from bag_writers import write_bag
from rmw_zenoh_writer import DDS, HASHES, FakeRobot, zconfig

from occdiff.client.recordings import open_recording
from occdiff.client.robot import RobotConfig, RobotLoop
from occdiff.client.ros2.node import RosConfig, RosRobot
from occdiff.client.ros2.octree import read_binary_octree
from occdiff.client.scans import LidarSettings, SimulatedSource
from occdiff.testing import free_port

pytestmark = pytest.mark.integration

N_FRAMES = 5
TOPICS = {"/points": "sensor_msgs/msg/PointCloud2", "/tf": "tf2_msgs/msg/TFMessage",
          "/tf_static": "tf2_msgs/msg/TFMessage"}


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    from occdiff.sim.buildings import make_world

    frames = list(SimulatedSource(make_world("env2"), LidarSettings(columns=256), max_frames=N_FRAMES))
    return write_bag(tmp_path_factory.mktemp("ros") / "bag", frames, ros1=False, poses="tf")


@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zconfig("router", endpoint)):
        yield endpoint


def bag_messages(path):
    """``[(topic, cdr bytes)]`` in the bag's order (the bytes a robot would have published)."""
    from rosbags.rosbag2 import Reader

    with Reader(path) as r:
        return [(c.topic, bytes(raw)) for c, _t, raw in r.messages()]


def wait_for(pred, timeout_s=20.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def subscribed(robot, zid):
    """Whether the robot's session sees occdiff's three subscriptions (their liveliness tokens)."""
    got = [str(r.ok.key_expr) for r in robot.session.liveliness().get(f"@ros2_lv/0/{zid}/**", timeout=2)]
    return sum("/MS/" in k for k in got) == 3


class Outputs:
    """A plain subscriber on occdiff's output keys (written out here: golden strings)."""

    def __init__(self, endpoint):
        self.session = zenoh.open(zconfig("client", endpoint))
        self.got: dict[str, list[tuple[bytes, bytes]]] = {}
        self.subs = []
        for topic, msgtype in (("occdiff/map", "sensor_msgs/msg/PointCloud2"),
                               ("occdiff/octomap", "octomap_msgs/msg/Octomap"),
                               ("occdiff/frontiers", "visualization_msgs/msg/MarkerArray")):
            key = f"0/{topic}/{DDS[msgtype]}/{HASHES[msgtype]}"
            self.subs.append(self.session.declare_subscriber(key, self._on(topic)))

    def _on(self, topic):
        def cb(sample):
            self.got.setdefault(topic, []).append((sample.payload.to_bytes(), sample.attachment.to_bytes()))
        return cb

    def close(self):
        for s in self.subs:
            s.undeclare()
        self.session.close()


def test_live_map_equals_the_bag_map_and_outputs_decode(bag, router):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    msgs = bag_messages(bag)
    robot = FakeRobot(router, TOPICS)
    out = Outputs(router)
    stop = threading.Event()
    try:
        for topic, raw in msgs:  # the static transform goes out before occdiff exists
            if topic == "/tf_static":
                robot.put(topic, raw)
        ros = RosRobot(RosConfig(endpoints=(router,), cloud_topic="/points", map_frame="odom", queue_depth=100),
                       RobotConfig(predict_every=0))
        worker = threading.Thread(target=ros.spin, kwargs={"stop": stop})
        worker.start()
        try:
            assert wait_for(lambda: ros.counts["tf_static_messages"] == 1), "no /tf_static from the cache"
            assert wait_for(lambda: subscribed(robot, ros.graph.zid)), "occdiff's subscriptions never showed"
            assert wait_for(robot.matched), "the robot's publishers never matched occdiff's subscriptions"
            for topic, raw in msgs:
                if topic != "/tf_static":
                    robot.put(topic, raw)
                    time.sleep(0.01)
            assert wait_for(lambda: ros.counts["clouds_mapped"] == N_FRAMES), ros.stats()
            # the graph: occdiff's node, subscriptions and publishers as `ros2 node/topic list` reads them
            zid = ros.graph.zid
            tokens = {str(r.ok.key_expr) for r in out.session.liveliness().get(f"@ros2_lv/0/{zid}/**", timeout=5)}
            assert f"@ros2_lv/0/{zid}/0/0/NN/%/%/occdiff" in tokens
            h = HASHES["sensor_msgs/msg/PointCloud2"]
            assert f"@ros2_lv/0/{zid}/0/1/MS/%/%/occdiff/%points/{DDS['sensor_msgs/msg/PointCloud2']}/{h}/2::,5:,:,:,," in tokens
            assert any(f"/MS/%/%/occdiff/%tf_static/{DDS['tf2_msgs/msg/TFMessage']}/" in t and t.endswith("/:1:,1:,:,:,,")
                       for t in tokens)
            assert sum("/MP/%/%/occdiff/%occdiff%" in t for t in tokens) == 3
            time.sleep(0.2)
            n0 = len(out.got.get("occdiff/octomap", []))
            ros.publish(wait=True)
            assert wait_for(lambda: len(out.got.get("occdiff/octomap", [])) > n0)
        finally:
            stop.set()
            worker.join(10)
        stats = ros.stats()
        assert stats["clouds_dropped_queue"] == 0 and stats["sequence_gaps"] == 0
        assert not any(k.startswith("dropped_") for k in stats["counts"]), stats
        live = ros.loop.primary
        ros.close()
    finally:
        out.close()
        robot.close()

    ref = RobotLoop(open_recording(bag), None, RobotConfig(predict_every=0, snapshots=0))
    ref.run(progress=False)
    assert ref.primary.scans == live.scans == N_FRAMES
    for view in ("sensor", "merged"):
        a = {tuple(v) for v in ref.primary.occupied_voxels(view)}
        assert a == {tuple(v) for v in live.occupied_voxels(view)}
        assert {tuple(v) for v in ref.primary.free_voxels(view)} == {tuple(v) for v in live.free_voxels(view)}
    assert len(a) > 1000

    # what a ROS 2 tool would read, decoded with rosbags' own typestore
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg("std_msgs/Header header\nbool binary\nstring id\nfloat64 resolution\nint8[] data\n",
                                   "octomap_msgs/msg/Octomap"))
    payload, att = out.got["occdiff/map"][-1]
    assert len(att) == 33 and att[16] == 16
    cloud = ts.deserialize_cdr(payload, "sensor_msgs/msg/PointCloud2")
    assert cloud.header.frame_id == "odom" and [f.name for f in cloud.fields] == ["x", "y", "z", "probability", "observed"]
    rec = np.frombuffer(cloud.data.tobytes(), dtype=np.dtype({"names": ["x", "y", "z", "p", "o"],
                                                              "formats": ["<f4"] * 4 + ["u1"],
                                                              "offsets": [0, 4, 8, 12, 16], "itemsize": 20}))
    res = live.resolution
    got = {tuple(v) for v in np.floor(np.stack([rec["x"], rec["y"], rec["z"]], 1) / res).astype(int)}
    assert got == {tuple(v) for v in ref.primary.occupied_voxels("merged")}
    assert np.all(rec["o"] == 1) and np.all(rec["p"] > 0.5)
    octo = ts.deserialize_cdr(out.got["occdiff/octomap"][-1][0], "octomap_msgs/msg/Octomap")
    assert octo.binary and octo.id == "OcTree" and octo.resolution == pytest.approx(res)
    occ, free = read_binary_octree(octo.data.tobytes())
    assert {tuple(v) for v in occ} == {tuple(v) for v in ref.primary.occupied_voxels("merged")}
    assert {tuple(v) for v in free} == {tuple(v) for v in ref.primary.free_voxels("merged")}
    markers = ts.deserialize_cdr(out.got["occdiff/frontiers"][-1][0], "visualization_msgs/msg/MarkerArray")
    assert markers.markers[0].action == 3 and markers.markers[0].header.frame_id == "odom"


def _tf_msg(c, stamp, parent, child, xyz=(0.0, 0.0, 0.0)):
    t = c.types
    tr = t["geometry_msgs/msg/Transform"](t["geometry_msgs/msg/Vector3"](*xyz),
                                          t["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0))
    return c.encode(t["tf2_msgs/msg/TFMessage"]([t["geometry_msgs/msg/TransformStamped"](
        c.header(parent, stamp), child, tr)]))


def _cloud(c, stamp, frame="lidar", n=200):
    rng = np.random.default_rng(int(stamp * 10))
    pts = rng.uniform(-3, 3, (n, 3)) + [0, 0, 1]
    return c.encode(c.pointcloud2(pts, frame, stamp))


@pytest.mark.parametrize(("robot_distro", "labelled"), [("jazzy", False), ("jazzy", True), ("humble", False)])
def test_bad_input_is_a_log_line_and_a_counter(router, caplog, robot_distro, labelled):
    from occdiff.client.ros2.messages import codec

    c = codec(robot_distro)
    robot = FakeRobot(router, TOPICS, distro=robot_distro, labelled=labelled)
    ros = RosRobot(RosConfig(endpoints=(router,), cloud_topic="/points", map_frame="odom", queue_depth=2,
                             tf_wait_s=0.2), RobotConfig(predict_every=0))
    caplog.set_level(logging.INFO)
    try:
        assert wait_for(lambda: subscribed(robot, ros.graph.zid)) and wait_for(robot.matched)
        robot.put("/tf_static", _tf_msg(c, 0.0, "base_link", "lidar", (0, 0, 0.5)))
        for k in range(11):
            robot.put("/tf", _tf_msg(c, 10.0 + 0.1 * k, "odom", "base_link", (0.1 * k, 0, 0)))
        assert wait_for(lambda: ros.counts["tf_messages"] == 11 and ros.counts["tf_static_messages"] == 1)

        def run_until(pred):
            end = time.monotonic() + 10
            while time.monotonic() < end and not pred():
                ros.step(0.02)
            return pred()

        robot.put("/points", _cloud(c, 10.5))  # a good cloud
        assert run_until(lambda: ros.counts["clouds_mapped"] == 1), ros.stats()
        robot.put("/points", b"\x00\x01\x00\x00garbage")  # malformed CDR
        assert run_until(lambda: ros.counts["malformed"] == 1)
        robot.put("/points", _cloud(c, 10.6, frame="camera"))  # a frame no transform names
        assert run_until(lambda: ros.counts["dropped_unknown_frame"] == 1)
        robot.put("/points", _cloud(c, 30.0))  # newer than every transform: waits, then dropped
        assert run_until(lambda: ros.counts["dropped_tf_not_yet"] == 1)
        robot.put("/points", _cloud(c, 1.0))  # older than every transform
        assert run_until(lambda: ros.counts["dropped_tf_stale"] == 1)
        robot.put("/points", _cloud(c, 10.7), skip=3)  # three clouds lost on the way
        assert run_until(lambda: ros.counts["clouds_mapped"] == 2)
        assert ros.graph.sequences.gaps == 3
        for k in range(20):  # a 10x burst while the loop is busy elsewhere: the queue keeps the newest 2
            robot.put("/points", _cloud(c, 10.0 + 0.05 * k, n=50))
        assert wait_for(lambda: ros.clouds.received >= 26)
        assert run_until(lambda: len(ros.clouds) == 0 and ros._waiting is None)
        stats = ros.stats()
        assert stats["clouds_dropped_queue"] >= 15 and ros.counts["clouds_mapped"] >= 3
        assert ros.graph.counts["attachment_errors"] == 0 and ros.graph.counts["attachment_missing"] == 0
        robot.put("/points", _cloud(c, 10.8), attach=b"\x01\x02")  # an unreadable attachment: counted, data kept
        n = ros.counts["clouds_mapped"]
        assert run_until(lambda: ros.counts["clouds_mapped"] == n + 1)
        assert ros.graph.counts["attachment_errors"] == 1
        ros.publish()
    finally:
        ros.close()
        robot.close()
    text = caplog.text
    for line in ("malformed CDR payload", "dropped: no transform odom <- camera (unknown frame)",
                 "(tf not yet)", "(tf stale)", "3 sample(s) lost before sequence number", "unreadable attachment"):
        assert line in text, line
    assert ("another ROS 2 distro" in text) == (robot_distro == "humble")


def test_occdiff_ros_command_runs_and_documents_topics(router, capsys):
    from occdiff.cli import main

    with pytest.raises(SystemExit):
        main(["ros", "--help"])
    helptext = capsys.readouterr().out
    for word in ("sensor_msgs/msg/PointCloud2", "tf2_msgs/msg/TFMessage", "/tf_static", "nav_msgs/msg/Odometry",
                 "octomap_msgs/msg/Octomap", "visualization_msgs/msg/MarkerArray", "MAP_FRAME", "SENSOR_FRAME"):
        assert word in helptext
    assert main(["ros", "--router", router, "--cloud-topic", "/points", "--map-frame", "odom", "--duration-s", "1",
                 "--stats-every-s", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "occdiff ros: node /occdiff on" in out and "no cloud mapped yet" in out and '"clouds_received": 0' in out
