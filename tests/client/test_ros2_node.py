"""``occdiff ros`` on real Zenoh, no ROS: a fake robot that writes what rmw_zenoh writes replays a
simulated drive (clouds + TF, ``/tf_static`` from a cached publisher sent before occdiff joins);
the map equals what ``occdiff robot`` builds from the same messages in a bag; the published
PointCloud2 / Octomap / MarkerArray decode with rosbags; the graph shows occdiff's node and
topics; bad input is a log line and a counter."""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from bag_writers import write_bag
from rmw_zenoh_writer import DDS, HASHES, FakeRobot, zconfig

from occdiff import testing
from occdiff.client.recordings import open_recording
from occdiff.client.robot import RobotConfig, RobotLoop
from occdiff.client.ros2.node import RosConfig, RosRobot
from occdiff.client.ros2.octree import read_binary_octree
from occdiff.client.scans import LidarSettings, SimulatedSource
from occdiff.testing import free_port, start_test_server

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
    return testing.wait_for(pred, timeout_s)


def taken(ros, topic):
    """How many samples of ``topic`` occdiff's callbacks have taken in."""
    return ros.clouds.received if topic == "/points" else ros.counts["tf_messages"]


def replay(robot, ros, msgs, after_cloud=None):
    """Publish the drive's messages (not ``/tf_static``) one at a time: each goes out once occdiff has
    taken the one before, so no sample meets a queue that a loaded CPU has not drained (with congestion
    control *drop*, Zenoh would drop it: this test checks the map, the counting of losses is tested
    with sequence numbers skipped on purpose). ``after_cloud()`` runs after each cloud is taken."""
    for i, (topic, raw) in enumerate(msgs):
        if topic == "/tf_static":
            continue
        n = taken(ros, topic)
        robot.put(topic, raw)
        assert wait_for(lambda t=topic, n=n: taken(ros, t) > n), f"message {i} ({topic}) never came: {ros.stats()}"
        if topic == "/points" and after_cloud is not None:
            after_cloud()


def publish_all(ros, out):
    """Have occdiff publish its outputs until one of each has arrived after this call (occdiff's own
    publishers drop on congestion, as rmw_zenoh's do; a missed round is resent, a few times at most)."""
    for _ in range(5):
        before = {t: len(out.got.get(t, [])) for t in OUTPUT_TOPICS}
        ros.publish(wait=True)
        if wait_for(lambda b=before: all(len(out.got.get(t, [])) > b[t] for t in OUTPUT_TOPICS), 5.0):
            return
    raise AssertionError(f"occdiff's outputs never all arrived: {ros.stats()}")


def subscribed(robot, zid):
    """Whether the robot's session sees occdiff's three subscriptions (their liveliness tokens)."""
    got = [str(r.ok.key_expr) for r in robot.session.liveliness().get(f"@ros2_lv/0/{zid}/**", timeout=2)]
    return sum("/MS/" in k for k in got) == 3


OUTPUT_TOPICS = {"occdiff/map": "sensor_msgs/msg/PointCloud2", "occdiff/octomap": "octomap_msgs/msg/Octomap",
                 "occdiff/frontiers": "visualization_msgs/msg/MarkerArray"}


class Outputs:
    """A plain subscriber on occdiff's output keys (written out here: golden strings)."""

    def __init__(self, endpoint):
        self.session = zenoh.open(zconfig("client", endpoint))
        self.got: dict[str, list[tuple[bytes, bytes]]] = {}
        self.subs = []
        for topic, msgtype in OUTPUT_TOPICS.items():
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


@pytest.mark.slow
def test_live_map_equals_the_bag_map_and_outputs_decode(bag, router):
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
            replay(robot, ros, msgs)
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
            publish_all(ros, out)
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
    ts = octomap_typestore()
    payload, att = out.got["occdiff/map"][-1]
    assert len(att) == 33 and att[16] == 16
    header, rec = map_cloud_records(ts, payload)
    assert header.frame_id == "odom"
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


def octomap_typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg("std_msgs/Header header\nbool binary\nstring id\nfloat64 resolution\nint8[] data\n",
                                   "octomap_msgs/msg/Octomap"))
    return ts


def map_cloud_records(ts, payload):
    """The published map PointCloud2 as ``(header, records x y z probability observed)``."""
    cloud = ts.deserialize_cdr(payload, "sensor_msgs/msg/PointCloud2")
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "probability", "observed"]
    rec = np.frombuffer(cloud.data.tobytes(), dtype=np.dtype({"names": ["x", "y", "z", "p", "o"],
                                                              "formats": ["<f4"] * 4 + ["u1"],
                                                              "offsets": [0, 4, 8, 12, 16], "itemsize": 20}))
    return cloud.header, rec


def voxel_set(a):
    return {tuple(int(x) for x in v) for v in a}


SHIPPED_MODEL = Path(__file__).resolve().parents[2] / "models" / "occdiff-cpu"


@pytest.fixture(scope="module")
def prediction_server(tmp_path_factory):
    """A real ``occdiff serve`` (Zenoh, loopback) with the shipped CPU model, one sample per engine
    batch so that a request's answer does not depend on what it was batched with."""
    pytest.importorskip("torch")
    if (SHIPPED_MODEL / "occdiff_model.json").is_file():
        model = SHIPPED_MODEL
    else:
        import torch

        from occdiff.model.unet import build_unet, make_card, save_model

        torch.manual_seed(0)
        model = tmp_path_factory.mktemp("models") / "tiny"
        save_model(model, build_unet("tiny"), make_card("tiny-ros", "tiny"))
    srv = start_test_server(model, zenoh_endpoint=f"tcp/127.0.0.1:{free_port()}", server_id="ros-it",
                            extra_args=["--max-batch-samples", "1"], log_dir=tmp_path_factory.mktemp("serve"))
    yield srv
    srv.kill()


PREDICT = ["--merge", "pmm", "--predict-every", "2", "--rc-samples", "1", "--fc-samples", "1", "--frontiers", "1",
           "--steps", "2", "--deadline-s", "60"]


@pytest.mark.slow
def test_live_against_a_real_server_merges_and_publishes_the_predictions_occdiff_robot_makes(
        bag, router, prediction_server, tmp_path):
    """The drive replayed on the ROS graph, each cloud's round answered and merged before the next
    cloud (as ``occdiff robot``'s lockstep pacing does): the merged map (sensor and predictions) is
    voxel for voxel the one ``occdiff robot --recording`` builds against the same server, and the
    published cloud marks the predicted voxels (observed = 0)."""
    from occdiff.cli import main as cli_main
    from occdiff.client.frontiers import FrontierConfig
    from occdiff.client.mapping.map import OccupancyMap
    from occdiff.client.transports import ClientConfig, PredictionClient

    srv = prediction_server
    msgs = bag_messages(bag)
    robot = FakeRobot(router, TOPICS)
    out = Outputs(router)
    client = PredictionClient(ClientConfig(robot_id="ros-robot", zenoh=(srv.zenoh_endpoint,), deadline_s=60.0))
    rcfg = RobotConfig(merge=("pmm",), predict_every=2, rc_samples=1, fc_samples=1, frontier=FrontierConfig(n_max=1),
                       steps=2, deadline_s=60.0)
    stop = threading.Event()
    try:
        for topic, raw in msgs:
            if topic == "/tf_static":
                robot.put(topic, raw)
        ros = RosRobot(RosConfig(endpoints=(router,), cloud_topic="/points", map_frame="odom", queue_depth=100),
                       rcfg, client)
        loop = ros.loop
        # the model's description first, as occdiff robot's lockstep waits for it (a round needs its cube size)
        assert wait_for(lambda: loop._fetched is not None or loop.geometry is not None, 60), loop.status
        worker = threading.Thread(target=ros.spin, kwargs={"stop": stop})
        worker.start()

        def answered():  # the cloud mapped, and every round sent so far merged (or failed), before the next one
            # (the first round compiles the frontier kernels: tens of seconds on a loaded CPU)
            assert wait_for(lambda: ros.counts["clouds_mapped"] == taken(ros, "/points"), 120), ros.stats()
            assert wait_for(lambda: all(r.ok is not None for r in list(loop.predictions.values())), 120), loop.status

        try:
            assert wait_for(lambda: ros.counts["tf_static_messages"] == 1) and wait_for(robot.matched)
            assert wait_for(lambda: subscribed(robot, ros.graph.zid))
            replay(robot, ros, msgs, after_cloud=answered)
            assert ros.counts["clouds_mapped"] == N_FRAMES, ros.stats()
            publish_all(ros, out)
        finally:
            stop.set()
            worker.join(30)
        stats = ros.stats()
        live = loop.primary
        preds = dict(loop.predictions)
        ros.close()
    finally:
        out.close()
        robot.close()
        client.close()
    assert stats["sequence_gaps"] == 0 and stats["clouds_dropped_queue"] == 0, stats
    assert not any(k.startswith("dropped_") for k in stats["counts"]), stats
    kinds = [r.kind for r in preds.values()]
    assert all(r.ok for r in preds.values()), [(r.error, r.message) for r in preds.values()]
    assert kinds.count("rc") == 3 and kinds.count("fc") >= 1, kinds  # rounds at clouds 0, 2 and 4

    # occdiff robot on the same bag against the same server
    ref_out = tmp_path / "robot"
    assert cli_main(["robot", "--recording", str(bag), "--server", srv.zenoh_endpoint, "--out", str(ref_out),
                     "--robot-id", "bag-robot", "--no-pictures", "--no-progress", "--metrics-every", "0",
                     "--save-map", *PREDICT]) == 0
    ref = OccupancyMap.load(ref_out / "map.npz")
    ref_preds = json.loads((ref_out / "predictions.json").read_text())
    assert [r["kind"] for r in ref_preds] == kinds and all(r["ok"] for r in ref_preds)
    assert ref.scans == live.scans == N_FRAMES
    for view in ("sensor", "merged"):
        assert voxel_set(ref.occupied_voxels(view)) == voxel_set(live.occupied_voxels(view)), view
        assert voxel_set(ref.free_voxels(view)) == voxel_set(live.free_voxels(view)), view
    merged, sensed = voxel_set(live.occupied_voxels("merged")), voxel_set(live.occupied_voxels("sensor"))
    assert len(merged - sensed) > 100  # the predictions added occupied voxels

    # what RViz / Foxglove get: the merged map, the predicted voxels marked
    ts = octomap_typestore()
    header, rec = map_cloud_records(ts, out.got["occdiff/map"][-1][0])
    assert header.frame_id == "odom"
    res = live.resolution
    keys = np.floor(np.stack([rec["x"], rec["y"], rec["z"]], 1) / res).astype(np.int64)
    assert voxel_set(keys) == merged
    unseen = ~live.is_observed(live.voxel_center(keys))
    np.testing.assert_array_equal(rec["o"], (~unseen).astype(np.uint8))
    assert int((rec["o"] == 0).sum()) > 100  # predicted voxels, published as such
    np.testing.assert_allclose(rec["p"], live.probability(live.voxel_center(keys), "merged"), rtol=1e-6)
    assert np.all(rec["p"] >= 0.5) and np.all(rec["p"] <= 1.0)
    octo = ts.deserialize_cdr(out.got["occdiff/octomap"][-1][0], "octomap_msgs/msg/Octomap")
    occ, free = read_binary_octree(octo.data.tobytes())
    assert voxel_set(occ) == merged and voxel_set(free) == voxel_set(live.free_voxels("merged"))
    markers = ts.deserialize_cdr(out.got["occdiff/frontiers"][-1][0], "visualization_msgs/msg/MarkerArray")
    assert markers.markers[0].action == 3 and len(markers.markers) == 2 and len(markers.markers[1].points) >= 1


def test_cloud_queue_drops_the_oldest_counts_and_logs_at_a_bounded_rate(caplog):
    from occdiff.client.ros2.graph import Received
    from occdiff.client.ros2.node import CloudQueue

    q = CloudQueue(2, log_every_s=3600)
    caplog.set_level(logging.WARNING)
    for i in range(20):  # a burst at ten times the rate the loop takes them
        q.put(Received("/points", bytes([i]), None, float(i)))
    assert (q.received, q.dropped, len(q)) == (20, 18, 2)
    assert [q.get(0).payload, q.get(0).payload, q.get(0.01)] == [b"\x12", b"\x13", None]  # the newest two kept
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["/points: cloud queue full (depth 2): the oldest cloud dropped unmapped, 1 since the last "
                     "report, 1 in all (clouds come faster than the map takes them)"]
    q.log_every_s = 0.0
    q.put(Received("/points", b"a", None, 0.0))
    q.put(Received("/points", b"b", None, 0.0))
    q.put(Received("/points", b"c", None, 0.0))
    assert len(caplog.records) == 2  # the 17 drops the rate limit kept quiet are in the next report
    assert "dropped unmapped, 18 since the last report, 19 in all" in caplog.records[-1].getMessage()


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
                 "(tf not yet)", "(tf stale)", "3 sample(s) lost before sequence number", "unreadable attachment",
                 "/points: cloud queue full (depth 2): the oldest cloud dropped unmapped"):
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


def test_occdiff_ros_prints_zenohs_own_log_when_the_router_refuses(tmp_path):
    """Zenoh's log (its reason for a refused link, a bad certificate) is switched on for `occdiff ros`,
    as for the other commands that open sessions: a fresh process, so no other test has set it up."""
    import os
    import subprocess
    import sys

    port = free_port()  # nothing listens there
    env = {k: v for k, v in os.environ.items() if k != "RUST_LOG"}
    proc = subprocess.run([sys.executable, "-m", "occdiff", "ros", "--router", f"tcp/127.0.0.1:{port}",
                           "--duration-s", "0.5"], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert f"occdiff ros: error: cannot open a Zenoh session to ['tcp/127.0.0.1:{port}']" in proc.stderr
    assert "Traceback" not in proc.stderr
    said = proc.stdout + proc.stderr
    assert "WARN" in said and f"Unable to connect to tcp/127.0.0.1:{port}!" in said, said  # Zenoh's own line
