"""Small recordings for tests: simulated frames written as a folder of point files or as ROS 1 /
ROS 2 bags with rosbags' own writers (the reader under test never sees how they were made)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from occdiff.client.scans import Frame


def sensor_frame_points(frame: Frame) -> np.ndarray:
    """The frame's map-frame points in the sensor frame (sensor at the origin, heading +x)."""
    c, s = math.cos(frame.yaw), math.sin(frame.yaw)
    d = frame.points.astype(np.float64) - frame.origin
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def yaw_quat(yaw: float) -> list[float]:
    return [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]


def write_folder(path: Path, frames: list[Frame], *, fmt: str = "npy", poses: str = "csv",
                 points_frame: str = "sensor") -> Path:
    """Clouds ``0000.<fmt>``... and ``poses.csv`` (quaternions) or ``poses.json`` (yaw)."""
    from occdiff.sim.loaders import write_pcd, write_ply

    path.mkdir(parents=True, exist_ok=True)
    rows = []
    for f in frames:
        pts = sensor_frame_points(f) if points_frame == "sensor" else f.points.astype(np.float64)
        name = f"{f.index:04d}.{fmt}"
        if fmt == "npy":
            np.save(path / name, pts)
        elif fmt == "pcd":
            write_pcd(path / name, pts)
        else:
            write_ply(path / name, pts)
        rows.append((name, f.stamp, f.origin, f.yaw))
    if poses == "csv":
        lines = ["file,stamp,x,y,z,qx,qy,qz,qw"]
        for name, stamp, o, yaw in rows:
            q = yaw_quat(yaw)
            lines.append(",".join([name, repr(stamp), *(repr(float(v)) for v in o), *(repr(v) for v in q)]))
        (path / "poses.csv").write_text("\n".join(lines) + "\n")
    else:
        doc = {"frame": points_frame,
               "poses": [{"file": n, "stamp": s, "position": [float(v) for v in o], "yaw": y} for n, s, o, y in rows]}
        (path / "poses.json").write_text(json.dumps(doc))
    return path


def _time(ts, t: float):
    sec = int(math.floor(t))
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))


def _header(ts, t: float, frame: str, ros1: bool):
    kw = {"seq": 0} if ros1 else {}
    return ts.types["std_msgs/msg/Header"](stamp=_time(ts, t), frame_id=frame, **kw)


def cloud_msg(ts, t: float, frame: str, pts: np.ndarray, *, ros1: bool, padded: bool = False):
    """A PointCloud2: float32 x y z (+ a float32 intensity and 4 pad bytes when ``padded``)."""
    field = ts.types["sensor_msgs/msg/PointField"]
    fields = [field(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
    step = 12
    if padded:
        fields.append(field(name="intensity", offset=12, datatype=7, count=1))
        step = 20
    rec = np.zeros((len(pts), step), dtype=np.uint8)
    rec[:, :12] = np.ascontiguousarray(pts.astype("<f4")).view(np.uint8).reshape(-1, 12)
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, t, frame, ros1), height=1, width=len(pts), fields=fields, is_bigendian=False,
        point_step=step, row_step=step * len(pts), data=rec.reshape(-1), is_dense=True)


def _transform(ts, t: float, parent: str, child: str, xyz, q, *, ros1: bool):
    g = ts.types
    tr = g["geometry_msgs/msg/Transform"](translation=g["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                                          rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    return g["geometry_msgs/msg/TransformStamped"](header=_header(ts, t, parent, ros1), child_frame_id=child,
                                                   transform=tr)


def _odom(ts, t: float, xyz, q, *, ros1: bool):
    g = ts.types
    pose = g["geometry_msgs/msg/Pose"](position=g["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
                                       orientation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
    zero = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    twist = g["geometry_msgs/msg/TwistWithCovariance"](twist=g["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                                       covariance=np.zeros(36))
    return g["nav_msgs/msg/Odometry"](header=_header(ts, t, "odom", ros1), child_frame_id="base_link",
                                      pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                                      twist=twist)


MOUNT = 0.4  # base_link -> lidar, metres up (a static transform)


def write_bag(path: Path, frames: list[Frame], *, ros1: bool, poses: str = "odom", padded: bool = False,
              storage: str = "sqlite3") -> Path:
    """A bag with ``/points`` (frame ``lidar``), ``/tf_static`` (base_link -> lidar) and the robot's
    pose as ``/odom`` (odom -> base_link) or as ``/tf``; poses at every cloud stamp and between.
    ROS 2 bags are stored as ``storage`` (``sqlite3`` or ``mcap``)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.LATEST)
    if ros1:
        from rosbags.typesys import get_types_from_msg

        # rosbags' Noetic store has no tf2_msgs; its definition is one line
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        ser = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
        ser = ts.serialize_cdr
    with writer:
        kw = {"typestore": ts}
        c_pts = writer.add_connection("/points", "sensor_msgs/msg/PointCloud2", **kw)
        c_static = writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", **kw)
        c_pose = (writer.add_connection("/odom", "nav_msgs/msg/Odometry", **kw) if poses == "odom"
                  else writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", **kw))
        tfm = ts.types["tf2_msgs/msg/TFMessage"]
        t0 = 100.0
        static = tfm(transforms=[_transform(ts, t0, "base_link", "lidar", (0.0, 0.0, MOUNT), (0, 0, 0, 1), ros1=ros1)])
        writer.write(c_static, int(t0 * 1e9), ser(static, "tf2_msgs/msg/TFMessage"))
        # the base pose at each cloud, and one halfway to the next (interpolation must reproduce it)
        base = [(f.stamp + t0, f.origin - np.array([0, 0, MOUNT]), f.yaw) for f in frames]
        samples = []
        for i, (t, p, yaw) in enumerate(base):
            samples.append((t, p, yaw))
            if i + 1 < len(base):
                t1, p1, y1 = base[i + 1]
                dy = math.atan2(math.sin(y1 - yaw), math.cos(y1 - yaw))
                samples.append(((t + t1) / 2, (p + p1) / 2, yaw + dy / 2))
        for t, p, yaw in samples:
            q = yaw_quat(yaw)
            if poses == "odom":
                writer.write(c_pose, int(t * 1e9), ser(_odom(ts, t, p, q, ros1=ros1), "nav_msgs/msg/Odometry"))
            else:
                msg = tfm(transforms=[_transform(ts, t, "odom", "base_link", p, q, ros1=ros1)])
                writer.write(c_pose, int(t * 1e9), ser(msg, "tf2_msgs/msg/TFMessage"))
        for f, (t, _p, _y) in zip(frames, base, strict=True):
            msg = cloud_msg(ts, t, "lidar", sensor_frame_points(f), ros1=ros1, padded=padded)
            writer.write(c_pts, int(t * 1e9) + 1, ser(msg, "sensor_msgs/msg/PointCloud2"))
    return path
