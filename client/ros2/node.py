"""``occdiff ros``'s loop: live clouds and transforms in, the robot loop's map and frontiers out.

Threads and queues::

    Zenoh thread ── cloud sample ──> CloudQueue (bounded: the oldest is dropped, counted)
    Zenoh thread ── /tf, /tf_static, odometry ──> TfBuffer (decoded at once: small)
    loop thread: take a cloud -> decode -> transform at its stamp -> RobotLoop.process (map,
                 merge, predict) -> every 1 / publish_hz s copy the map (its pools: a few ms)
    publishing thread: from that copy, the voxel sets, then encode them (map cloud, octomap,
                 frontiers) and put them on Zenoh (one copy waiting at most: a newer one replaces it)

The loop thread is the only one that touches the live map. A cloud whose transform is not there yet
waits up to ``tf_wait_s`` (transforms often arrive just after the cloud); past that, or when its
frame is unknown, it is dropped with an error in the log and a count in :attr:`RosRobot.counts`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from occdiff.client.recordings import Transform, pointcloud2_xyz
from occdiff.client.robot import RobotConfig, RobotLoop
from occdiff.client.ros2.graph import STATIC_QOS, Qos, Received, RosGraph
from occdiff.client.ros2.messages import (
    MARKER_ARRAY,
    OCTOMAP,
    ODOMETRY,
    POINTCLOUD2,
    TF_MESSAGE,
    Codec,
    codec,
)
from occdiff.client.ros2.octree import binary_octree
from occdiff.client.scans import Frame
from occdiff.shared.errors import ConfigError, DataError, OccdiffError

__all__ = ["CloudQueue", "LiveSource", "RosConfig", "RosRobot"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RosConfig:
    """Where ``occdiff ros`` listens and what it publishes. Built once at the entry point.

    Attributes:
        endpoints: Zenoh locators of the router (the robot's ``rmw_zenohd``).
        zenoh_config: a Zenoh JSON5 file loaded first (TLS), or None.
        domain_id: ``ROS_DOMAIN_ID``.
        distro: ``humble``, ``jazzy``, ``kilted`` or ``rolling`` (type hashes and message layouts).
        node, namespace: occdiff's ROS node name.
        cloud_topic: ``sensor_msgs/msg/PointCloud2`` input.
        tf_topic, tf_static_topic: ``tf2_msgs/msg/TFMessage`` inputs ('' to ignore one).
        odom_topic: ``nav_msgs/msg/Odometry`` input adding ``header.frame_id -> child_frame_id``
            (None: transforms only).
        map_frame: the fixed frame the map is built and published in.
        sensor_frame: the frame the beams start from (None: the cloud's ``header.frame_id``).
        map_topic, octomap_topic, frontier_topic: outputs (PointCloud2 / Octomap / MarkerArray).
        publish_hz: how often the outputs are published.
        queue_depth: clouds waiting for the loop at most; a newer one drops the oldest.
        tf_wait_s: seconds a cloud may wait for its transform.
        max_gap_s: seconds a stamp may lie beyond the transforms it needs.
    """

    endpoints: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    zenoh_config: str | None = None
    domain_id: int = 0
    distro: str = "jazzy"
    node: str = "occdiff"
    namespace: str = "/"
    cloud_topic: str = "/ouster/points"
    tf_topic: str = "/tf"
    tf_static_topic: str = "/tf_static"
    odom_topic: str | None = None
    map_frame: str = "map"
    sensor_frame: str | None = None
    map_topic: str = "/occdiff/map"
    octomap_topic: str = "/occdiff/octomap"
    frontier_topic: str = "/occdiff/frontiers"
    publish_hz: float = 2.0
    queue_depth: int = 1
    tf_wait_s: float = 0.3
    max_gap_s: float = 0.2

    def __post_init__(self) -> None:
        object.__setattr__(self, "endpoints", tuple(self.endpoints))
        if not self.endpoints:
            raise ConfigError("occdiff ros needs a Zenoh router endpoint (tcp/HOST:PORT)", field="endpoints")
        if not (isinstance(self.queue_depth, int) and self.queue_depth >= 1):
            raise ConfigError(f"queue_depth must be an int >= 1, got {self.queue_depth!r}", field="queue_depth")
        for name in ("publish_hz", "tf_wait_s", "max_gap_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v >= 0 and np.isfinite(v)) or (name == "publish_hz" and v <= 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}", field=name)
        if not self.map_frame:
            raise ConfigError("map_frame must name a frame", field="map_frame")


class CloudQueue:
    """A bounded FIFO between a Zenoh thread and the loop: putting into a full queue drops the
    oldest item (counted in :attr:`dropped`, logged at most every ``log_every_s``), so a slow map
    never blocks the session."""

    def __init__(self, depth: int, *, log_every_s: float = 5.0) -> None:
        self._q: deque[Received] = deque()
        self.depth = depth
        self.dropped = 0
        self.received = 0
        self.log_every_s = log_every_s
        self._logged_at = -math.inf
        self._logged_dropped = 0
        self._cv = threading.Condition()

    def put(self, item: Received) -> None:
        with self._cv:
            self.received += 1
            if len(self._q) >= self.depth:
                old = self._q.popleft()
                self.dropped += 1
                now = time.monotonic()
                if now - self._logged_at >= self.log_every_s:
                    log.warning("%s: cloud queue full (depth %d): the oldest cloud dropped unmapped, %d since the "
                                "last report, %d in all (clouds come faster than the map takes them)", old.topic,
                                self.depth, self.dropped - self._logged_dropped, self.dropped)
                    self._logged_at, self._logged_dropped = now, self.dropped
            self._q.append(item)
            self._cv.notify()

    def get(self, timeout_s: float) -> Received | None:
        with self._cv:
            if not self._q:
                self._cv.wait(timeout_s)
            return self._q.popleft() if self._q else None

    def __len__(self) -> int:
        return len(self._q)


class LiveSource:
    """The robot loop's source for live data: it is fed frame by frame (:meth:`RosRobot.step`),
    so it has no frames of its own to iterate."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __len__(self) -> int:
        return 0

    def __iter__(self) -> Iterator[Frame]:
        return iter(())


class RosRobot:
    """The robot loop on live ROS 2 data.

    Args:
        config: topics, frames and rates.
        robot: the robot loop's settings (``max_poses`` and ``snapshots`` are ignored: a live
            run has no end known in advance).
        client: a prediction client (None: the sensor-only map).
        graph: an open :class:`RosGraph` to use (None: one is opened from ``config``).
    """

    def __init__(self, config: RosConfig, robot: RobotConfig | None = None, client: Any = None, *,
                 graph: RosGraph | None = None) -> None:
        from occdiff.client.ros2.tf import TfBuffer

        self.config = cfg = config
        self.codec: Codec = codec(cfg.distro)
        rcfg = robot if robot is not None else RobotConfig()
        import dataclasses

        rcfg = dataclasses.replace(rcfg, snapshots=0, max_poses=None, metrics_every=0)
        self.loop = RobotLoop(LiveSource(f"ros {cfg.cloud_topic}"), client, rcfg)
        self.tf = TfBuffer(cfg.max_gap_s)
        self.clouds = CloudQueue(cfg.queue_depth)
        self.counts: Counter[str] = Counter()
        self.latency_ms: list[float] = []
        self.publish_ms: list[float] = []
        self.snapshot_ms: list[float] = []
        self._own_graph = graph is None
        self.graph = graph if graph is not None else RosGraph(cfg.endpoints, self.codec, domain_id=cfg.domain_id,
                                                               node=cfg.node, namespace=cfg.namespace,
                                                               zenoh_config=cfg.zenoh_config)
        g = self.graph
        g.subscribe(cfg.cloud_topic, POINTCLOUD2, self.clouds.put)
        if cfg.tf_topic:
            g.subscribe(cfg.tf_topic, TF_MESSAGE, self._on_tf, qos=Qos(depth=100))
        if cfg.tf_static_topic:
            g.subscribe(cfg.tf_static_topic, TF_MESSAGE, self._on_tf_static, qos=STATIC_QOS)
        if cfg.odom_topic:
            g.subscribe(cfg.odom_topic, ODOMETRY, self._on_odom, qos=Qos(depth=10))
        self.pub_map = g.advertise(cfg.map_topic, POINTCLOUD2)
        self.pub_octomap = g.advertise(cfg.octomap_topic, OCTOMAP)
        self.pub_frontiers = g.advertise(cfg.frontier_topic, MARKER_ARRAY)
        self._next_publish = 0.0
        self._index = 0
        self._stamp = 0.0
        self._waiting: Received | None = None
        self._pub_cv = threading.Condition()
        self._pub_next: tuple[dict[str, Any], list[threading.Event]] | None = None
        self._pub_stop = False
        self._pub_thread = threading.Thread(target=self._publish_loop, name="occdiff-ros-publish", daemon=True)
        self._pub_thread.start()

    # ------------------------------------------------------------------ inputs (Zenoh threads)
    def _decode(self, rx: Received, msgtype: str) -> Any:
        try:
            return self.codec.decode(rx.payload, msgtype)
        except DataError as exc:
            self.counts["malformed"] += 1
            log.error("%s: message dropped: %s", rx.topic, exc.message)
            return None

    def _on_tf(self, rx: Received, static: bool = False) -> None:
        msg = self._decode(rx, TF_MESSAGE)
        if msg is None:
            return
        for ts in msg.transforms:
            tr, rot = ts.transform.translation, ts.transform.rotation
            stamp = ts.header.stamp.sec + ts.header.stamp.nanosec * 1e-9
            self.tf.add(ts.header.frame_id, ts.child_frame_id, stamp, [tr.x, tr.y, tr.z],
                        [rot.x, rot.y, rot.z, rot.w], static=static)
        self.counts["tf_static_messages" if static else "tf_messages"] += 1

    def _on_tf_static(self, rx: Received) -> None:
        self._on_tf(rx, static=True)

    def _on_odom(self, rx: Received) -> None:
        msg = self._decode(rx, ODOMETRY)
        if msg is None:
            return
        p = msg.pose.pose
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self.tf.add(msg.header.frame_id, msg.child_frame_id, stamp, [p.position.x, p.position.y, p.position.z],
                    [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w], static=False)
        self.counts["odom_messages"] += 1

    # ------------------------------------------------------------------ the loop
    def _frame(self, rx: Received) -> Frame | None | bool:
        """The cloud as a map-frame Frame; None: dropped; False: wait for its transform."""
        msg = self._decode(rx, POINTCLOUD2)
        if msg is None:
            return None
        cfg = self.config
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        frame_id = msg.header.frame_id.lstrip("/")
        pose = self.tf.lookup(cfg.map_frame, frame_id, stamp)
        origin_tf: Transform | None = pose
        if pose is not None and cfg.sensor_frame and cfg.sensor_frame != frame_id:
            origin_tf = self.tf.lookup(cfg.map_frame, cfg.sensor_frame, stamp)
        if pose is None or origin_tf is None:
            failed = frame_id if pose is None else cfg.sensor_frame
            why = self.tf.explain(cfg.map_frame, str(failed), stamp)
            if why == "tf_not_yet" and time.monotonic() - rx.t_received < cfg.tf_wait_s:
                return False
            self.counts[f"dropped_{why}"] += 1
            log.error("cloud at %.3f s in frame %r dropped: no transform %s <- %s (%s)", stamp, frame_id,
                      cfg.map_frame, failed, why.replace("_", " "))
            return None
        try:
            xyz = pointcloud2_xyz(msg)
        except DataError as exc:
            self.counts["malformed"] += 1
            log.error("%s: cloud dropped: %s", rx.topic, exc.message)
            return None
        pts = pose.apply(xyz).astype(np.float32)
        self._stamp = stamp
        return Frame(self._index, stamp, pts, origin_tf.t.copy(), origin_tf.yaw)

    def step(self, timeout_s: float = 0.05) -> bool:
        """Process at most one cloud (waiting up to ``timeout_s`` for one), merge finished
        predictions, publish when due; True when a cloud went into the map."""
        rx = self._waiting
        self._waiting = None
        if rx is None:
            rx = self.clouds.get(timeout_s)
        done = False
        if rx is not None:
            frame = self._frame(rx)
            if frame is False:
                # wait for the transform, but a newer cloud replaces it (the drop policy)
                if len(self.clouds):
                    self.counts["dropped_superseded"] += 1
                    log.error("cloud dropped: a newer one arrived before its transform")
                else:
                    self._waiting = rx
                    time.sleep(min(0.005, timeout_s))
            elif isinstance(frame, Frame):
                try:
                    self.loop.process(frame)
                except OccdiffError as exc:
                    self.counts["map_errors"] += 1
                    log.error("cloud at %.3f s not mapped: %s", frame.stamp, exc.message)
                else:
                    self._index += 1
                    done = True
                    self.counts["clouds_mapped"] += 1
                    self.latency_ms.append((time.monotonic() - rx.t_received) * 1e3)
        else:
            self.loop.poll()
        now = time.monotonic()
        if now >= self._next_publish and self.counts["clouds_mapped"]:
            self._next_publish = now + 1.0 / self.config.publish_hz
            self.publish()
        return done

    def spin(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Run :meth:`step` until ``stop`` is set or ``duration_s`` has passed."""
        end = None if duration_s is None else time.monotonic() + duration_s
        while (stop is None or not stop.is_set()) and (end is None or time.monotonic() < end):
            self.step()

    # ------------------------------------------------------------------ outputs
    def publish(self, *, wait: bool = False) -> None:
        """Publish the merged map (cloud and octomap) and the latest frontiers: the map is copied
        here (on the loop thread, between clouds; a copy of its pools), its voxel sets taken,
        encoded and sent by the publishing thread so that the next cloud does not wait for them
        (``wait``: block until sent)."""
        t = time.perf_counter()
        frontiers = self.loop._last_frontiers
        snap = {"map": self.loop.primary.copy(), "stamp": self._stamp,
                "frontiers": frontiers.positions.copy() if frontiers is not None else np.zeros((0, 3))}
        self.snapshot_ms.append((time.perf_counter() - t) * 1e3)
        done = threading.Event()
        with self._pub_cv:
            waiting = [done]
            if self._pub_next is not None:
                self.counts["publish_skipped"] += 1  # the previous one is still being sent: send the newest
                waiting += self._pub_next[1]  # whoever waited for the one replaced waits for this one
            self._pub_next = (snap, waiting)
            self._pub_cv.notify()
        if wait:
            done.wait(30)

    def _publish_loop(self) -> None:
        while True:
            with self._pub_cv:
                while self._pub_next is None and not self._pub_stop:
                    self._pub_cv.wait()
                if self._pub_next is None:
                    return
                snap, done = self._pub_next
                self._pub_next = None
            try:
                self._send(snap)
            except Exception:  # a bug in encoding must not stop the outputs for good
                self.counts["publish_errors"] += 1
                log.exception("publishing the map failed")
            finally:
                for event in done:
                    event.set()

    def _send(self, snap: dict[str, Any]) -> None:
        t = time.perf_counter()
        cfg, c, stamp, m = self.config, self.codec, snap["stamp"], snap["map"]
        occ = m.occupied_voxels("merged")
        centres = m.voxel_center(occ)
        self.pub_map.publish(c.map_cloud(centres, m.probability(centres, "merged"), m.is_observed(centres),
                                         cfg.map_frame, stamp), c)
        self.pub_octomap.publish(c.octomap(binary_octree(occ, m.free_voxels("merged")), m.resolution,
                                           cfg.map_frame, stamp), c)
        self.pub_frontiers.publish(c.frontier_markers(snap["frontiers"], cfg.map_frame, stamp), c)
        self.counts["published"] += 1
        self.publish_ms.append((time.perf_counter() - t) * 1e3)

    def stats(self) -> dict[str, Any]:
        """Counters and latencies, JSON-ready."""
        lat = np.asarray(self.latency_ms) if self.latency_ms else None
        pub = np.asarray(self.publish_ms) if self.publish_ms else None
        return {
            "counts": dict(self.counts) | {f"tf_{k}" if not k.startswith("tf") else k: v
                                           for k, v in self.tf.counts.items()} | dict(self.graph.counts),
            "clouds_received": self.clouds.received, "clouds_dropped_queue": self.clouds.dropped,
            "sequence_gaps": self.graph.sequences.gaps,
            "latency_ms": None if lat is None else {"n": len(lat), "median": float(np.median(lat)),
                                                    "p99": float(np.percentile(lat, 99)), "max": float(lat.max())},
            "publish_ms": None if pub is None else {"n": len(pub), "median": float(np.median(pub)),
                                                    "max": float(pub.max())},
            "snapshot_ms": None if not self.snapshot_ms else {"n": len(self.snapshot_ms),
                                                              "median": float(np.median(self.snapshot_ms)),
                                                              "max": float(np.max(self.snapshot_ms))},
            "map": {"observed_voxels": self.loop.primary.n_observed, "scans": self.loop.primary.scans},
            "predictions": self.loop.status,
        }

    def close(self) -> None:
        with self._pub_cv:
            self._pub_stop = True
            self._pub_cv.notify()
        self._pub_thread.join(30)
        self.loop.close()
        if self._own_graph:
            self.graph.close()

    def __enter__(self) -> RosRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
