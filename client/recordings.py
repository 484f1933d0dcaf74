"""Recorded data as robot-loop input: a folder of point clouds with poses, or a ROS 1 / ROS 2 bag.

Both yield :class:`~occdiff.client.scans.Frame` objects (points and sensor origin in the map frame),
so the loop cannot tell a recording from the simulator.

**Folder** (:class:`FolderRecording`): point clouds ``*.pcd`` (ascii / binary / binary_compressed),
``*.ply`` or ``*.npy`` (``(N, 3)`` or ``(N, >=3)`` float, x y z first) beside a pose file:

- ``poses.csv``: a header row, then one row per cloud. Columns ``x, y, z`` (sensor position,
  metres, map frame) are required; the orientation is ``qx, qy, qz, qw`` (a unit quaternion,
  sensor to map) or ``yaw`` (radians about z), identity when neither is given; ``file`` names the
  cloud (relative to the folder; without it the clouds are the folder's point files sorted by
  name, one per row); ``stamp`` (seconds) is optional.
- ``poses.json``: ``{"frame": "sensor" | "map", "poses": [{"file": ..., "stamp": ..., "position":
  [x, y, z], "orientation": [qx, qy, qz, qw]} or "yaw": ..., ...]}`` (or just the list).

Points are in the sensor frame (the pose moves them into the map frame) unless the JSON's
``frame`` or the ``points_frame`` argument says ``"map"``.

**Bag** (:class:`BagRecording`, read with rosbags, pure Python): a ROS 1 ``.bag`` file, a ROS 2
bag folder (``metadata.yaml`` beside sqlite3 ``.db3`` or MCAP ``.mcap`` files) or a bare ``.mcap``
file (the schemas it embeds describe its messages; ``ros2 bag record -s mcap`` writes one). Clouds are ``sensor_msgs/PointCloud2`` (fields x, y, z of any
numeric type, either byte order, padded rows); the sensor's pose at each cloud's stamp comes from
the TF tree: ``tf2_msgs/TFMessage`` on ``/tf`` and ``/tf_static`` plus ``nav_msgs/Odometry``
(which adds the edge ``header.frame_id -> child_frame_id``). Dynamic transforms are interpolated
(linear in position, slerp in rotation); a cloud whose stamp lies more than ``max_gap_s`` outside
the transforms it needs, or whose frame is not connected to the map frame, is skipped and counted
(:attr:`BagRecording.skipped`). The map frame is ``map_frame``, else the odometry's
``header.frame_id``, else the root of the cloud frame's tree.

Errors: :class:`~occdiff.shared.errors.DataError` for anything that cannot be read, naming the
file, topic or field: a truncated or corrupt bag (an MCAP file cut short, as a killed recorder
leaves it, has no footer: ``mcap recover`` from the MCAP command line tools rewrites what it holds)
is reported when it is opened or at the message that cannot be read.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

from occdiff.client.scans import Frame, ScanSource, yaw_of_quaternion
from occdiff.shared.errors import DataError, OccdiffError

__all__ = ["BagRecording", "FolderRecording", "Transform", "open_recording", "pointcloud2_xyz"]

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]
PointsFrame = Literal["sensor", "map"]
POINT_SUFFIXES = (".pcd", ".ply", ".npy")


# ------------------------------------------------------------------------------------ transforms

@dataclass(frozen=True)
class Transform:
    """A rigid transform ``parent <- child``: ``p_parent = R(q) p_child + t``.

    Attributes:
        t: ``(3,)`` translation, metres.
        q: ``(4,)`` unit quaternion ``(x, y, z, w)``.
    """

    t: F64
    q: F64

    @staticmethod
    def identity() -> Transform:
        return Transform(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))

    @staticmethod
    def make(t: Any, q: Any) -> Transform:
        tt = np.asarray(t, dtype=np.float64).reshape(3)
        qq = np.asarray(q, dtype=np.float64).reshape(4)
        n = float(np.linalg.norm(qq))
        if not (np.all(np.isfinite(tt)) and np.isfinite(n) and n > 1e-9):
            raise DataError(f"bad transform: translation {tt.tolist()}, quaternion {qq.tolist()}", field="pose")
        return Transform(tt, qq / n)

    def matrix(self) -> F64:
        """``(3, 3)`` rotation matrix."""
        return np.asarray(Rotation.from_quat(self.q).as_matrix(), dtype=np.float64)

    def apply(self, points: Any) -> F64:
        """``(N, 3)`` points of the child frame in the parent frame (float64)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        r = self.matrix()
        x, y, z = p.T
        # column by column: a BLAS product of an (N, 3) array is several times slower (and its
        # threads fight over a small CPU)
        return np.stack([x * r[i, 0] + y * r[i, 1] + z * r[i, 2] + self.t[i] for i in range(3)], axis=1)

    def __matmul__(self, other: Transform) -> Transform:
        """``self @ other``: ``a <- b`` composed with ``b <- c`` gives ``a <- c``."""
        q = (Rotation.from_quat(self.q) * Rotation.from_quat(other.q)).as_quat()
        return Transform(self.matrix() @ other.t + self.t, np.asarray(q, dtype=np.float64))

    def inverse(self) -> Transform:
        inv = Rotation.from_quat(self.q).inv()
        return Transform(-np.asarray(inv.apply(self.t), dtype=np.float64), np.asarray(inv.as_quat(), dtype=np.float64))

    @property
    def yaw(self) -> float:
        return float(yaw_of_quaternion(self.q))


def _slerp(a: F64, b: F64, s: float) -> F64:
    """The rotation ``s`` of the way from ``a`` to ``b`` (quaternions ``(x, y, z, w)``), the shorter way round."""
    return np.asarray(Slerp([0.0, 1.0], Rotation.from_quat(np.stack([a, b])))(s).as_quat(), dtype=np.float64)


def _yaw_quaternion(yaw: float) -> F64:
    return np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


# ------------------------------------------------------------------------------------ point files

def read_points(path: Path) -> F64:
    """x, y, z ``(N, 3)`` float64 of a ``.pcd``, ``.ply`` or ``.npy`` file."""
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            arr = np.load(path, allow_pickle=False)
            if arr.ndim != 2 or arr.shape[1] < 3 or not np.issubdtype(arr.dtype, np.number):
                raise DataError(f"{path}: .npy points must be an (N, 3) numeric array, got {arr.dtype} {arr.shape}",
                                field="points")
            return np.asarray(arr[:, :3], dtype=np.float64)
        # the simulator's map loaders parse PCD and PLY; loaded only for folder recordings
        from occdiff.sim.loaders import read_pcd, read_ply

        if suffix == ".pcd":
            return np.asarray(read_pcd(path), dtype=np.float64)
        if suffix == ".ply":
            return np.asarray(read_ply(path), dtype=np.float64)
    except OccdiffError:
        raise
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: cannot read points: {exc}", field="points") from None
    raise DataError(f"{path}: point files must be .pcd, .ply or .npy", field="points")


# ------------------------------------------------------------------------------------ folder

@dataclass(frozen=True)
class _PoseRow:
    file: Path
    stamp: float
    pose: Transform


def _float(value: Any, where: str, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise DataError(f"{where}: {name} must be a number, got {value!r}", field=name) from None
    if not math.isfinite(v):
        raise DataError(f"{where}: {name} must be finite, got {value!r}", field=name)
    return v


class FolderRecording:
    """Point clouds in a folder with their sensor poses (see the module docstring for the files).

    Args:
        path: the folder.
        points_frame: ``"sensor"`` or ``"map"``; None: the JSON's ``frame``, else ``"sensor"``.
    """

    def __init__(self, path: str | Path, *, points_frame: PointsFrame | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise DataError(f"recording folder {self.path} does not exist", field="path")
        self.name = self.path.name
        csv_path, json_path = self.path / "poses.csv", self.path / "poses.json"
        frame: str | None = None
        if json_path.is_file():
            rows, frame = self._read_json(json_path)
        elif csv_path.is_file():
            rows = self._read_csv(csv_path)
        else:
            raise DataError(f"{self.path}: no poses.csv or poses.json", field="poses")
        self.points_frame: str = points_frame or frame or "sensor"
        if self.points_frame not in ("sensor", "map"):
            raise DataError(f"{self.path}: points frame must be 'sensor' or 'map', got {self.points_frame!r}",
                            field="frame")
        self.rows = self._resolve(rows)

    def _point_files(self) -> list[Path]:
        return sorted(p for p in self.path.iterdir() if p.suffix.lower() in POINT_SUFFIXES and p.is_file())

    def _resolve(self, rows: list[dict[str, Any]]) -> list[_PoseRow]:
        if not rows:
            raise DataError(f"{self.path}: the pose file lists no poses", field="poses")
        named = [r.get("file") for r in rows]
        if all(n in (None, "") for n in named):
            files = self._point_files()
            if len(files) != len(rows):
                raise DataError(f"{self.path}: {len(rows)} poses but {len(files)} point files (name each "
                                "cloud in a 'file' column to pair them explicitly)", field="file")
        elif any(n in (None, "") for n in named):
            raise DataError(f"{self.path}: some poses name a file and some do not", field="file")
        else:
            files = [self.path / str(n) for n in named]
        out = []
        for i, (r, f) in enumerate(zip(rows, files, strict=True)):
            where = f"{self.path} pose {i}"
            if not f.is_file():
                raise DataError(f"{where}: point file {f} does not exist", field="file")
            stamp = _float(r["stamp"], where, "stamp") if r.get("stamp") not in (None, "") else float(i)
            out.append(_PoseRow(f, stamp, self._pose(r, where)))
        return out

    @staticmethod
    def _pose(r: dict[str, Any], where: str) -> Transform:
        try:
            t = [_float(v, where, "position") for v in r["position"]]
        except KeyError:
            raise DataError(f"{where}: no position (x, y, z)", field="position") from None
        if len(t) != 3:
            raise DataError(f"{where}: position must be three numbers", field="position")
        q = r.get("orientation")
        if q is not None:
            qq = [_float(v, where, "orientation") for v in q]
            if len(qq) != 4:
                raise DataError(f"{where}: orientation must be a quaternion (qx, qy, qz, qw)", field="orientation")
            return Transform.make(t, qq)
        yaw = r.get("yaw")
        return Transform.make(t, _yaw_quaternion(_float(yaw, where, "yaw") if yaw not in (None, "") else 0.0))

    def _read_csv(self, p: Path) -> list[dict[str, Any]]:
        try:
            with p.open(newline="") as fh:
                reader = csv.DictReader(fh)
                cols = {c.strip() for c in (reader.fieldnames or [])}
                raw = list(reader)
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise DataError(f"{p}: cannot read: {exc}", field="poses") from None
        missing = {"x", "y", "z"} - cols
        if missing:
            raise DataError(f"{p}: missing column(s) {sorted(missing)} (need x, y, z; optional file, stamp, "
                            "qx, qy, qz, qw or yaw)", field=sorted(missing)[0])
        has_q = {"qx", "qy", "qz", "qw"} <= cols
        rows = []
        for r in raw:
            r = {k.strip(): (v.strip() if isinstance(v, str) else v) for k, v in r.items() if k is not None}
            row: dict[str, Any] = {"file": r.get("file"), "stamp": r.get("stamp"),
                                   "position": [r["x"], r["y"], r["z"]], "yaw": r.get("yaw")}
            if has_q:
                row["orientation"] = [r["qx"], r["qy"], r["qz"], r["qw"]]
            rows.append(row)
        return rows

    @staticmethod
    def _read_json(p: Path) -> tuple[list[dict[str, Any]], str | None]:
        try:
            doc = json.loads(p.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DataError(f"{p}: not valid JSON: {exc}", field="poses") from None
        frame = None
        if isinstance(doc, dict):
            frame = doc.get("frame")
            doc = doc.get("poses")
        if not isinstance(doc, list) or not all(isinstance(r, dict) for r in doc):
            raise DataError(f"{p}: expected a list of pose objects (or {{'poses': [...]}})", field="poses")
        return doc, frame

    def __len__(self) -> int:
        return len(self.rows)

    def __iter__(self) -> Iterator[Frame]:
        for i, row in enumerate(self.rows):
            pts = read_points(row.file)
            if self.points_frame == "sensor":
                pts = row.pose.apply(pts)
            yield Frame(i, row.stamp, pts.astype(np.float32), row.pose.t.copy(), row.pose.yaw)


# ------------------------------------------------------------------------------------ bags

_PC2_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def pointcloud2_xyz(msg: Any) -> F32:
    """x, y, z of a ``sensor_msgs/PointCloud2`` as ``(N, 3)`` float32 in the cloud's frame;
    non-finite points (no return) dropped."""
    fields = {f.name: f for f in msg.fields}
    for name in ("x", "y", "z"):
        if name not in fields:
            raise DataError(f"PointCloud2 has no field {name!r} (fields: {sorted(fields)})", field=name)
        if fields[name].datatype not in _PC2_TYPES:
            raise DataError(f"PointCloud2 field {name!r} has unknown datatype {fields[name].datatype}", field=name)
    order = ">" if msg.is_bigendian else "<"
    step, width, height, row_step = int(msg.point_step), int(msg.width), int(msg.height), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    if width * height == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if step <= 0 or row_step < width * step or data.size < row_step * (height - 1) + width * step:
        raise DataError(f"PointCloud2 data holds {data.size} bytes, too few for {height} x {width} points of "
                        f"{step} bytes (row_step {row_step})", field="data")
    for name in ("x", "y", "z"):
        if int(fields[name].offset) + np.dtype(_PC2_TYPES[fields[name].datatype]).itemsize > step:
            raise DataError(f"PointCloud2 field {name!r} lies past point_step {step}", field=name)
    if (order == "<" and step % 4 == 0 and (height == 1 or row_step == width * step)
            and [(int(fields[n].offset), fields[n].datatype) for n in ("x", "y", "z")] == [(0, 7), (4, 7), (8, 7)]):
        # the usual layout (float32 x y z first, rows unpadded): one view, one copy of the valid points
        n = width * height
        flat = data[:n * step].view("<f4").reshape(n, step // 4)[:, :3]
        ok = np.isfinite(flat[:, 0])
        ok &= np.isfinite(flat[:, 1])
        ok &= np.isfinite(flat[:, 2])
        return np.compress(ok, flat, axis=0)  # (boolean indexing of rows is ten times slower)
    dtype = np.dtype({"names": ["x", "y", "z"],
                      "formats": [order + _PC2_TYPES[fields[n].datatype] for n in ("x", "y", "z")],
                      "offsets": [int(fields[n].offset) for n in ("x", "y", "z")], "itemsize": step})
    rows = np.lib.stride_tricks.as_strided(data, shape=(height, width * step), strides=(row_step, 1))
    arr = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)
    return xyz[np.isfinite(xyz).all(axis=1)]


def _frame_id(name: str) -> str:
    return name.lstrip("/")  # ROS 1 writes "/odom", ROS 2 "odom"


def _stamp(header: Any) -> float:
    s = header.stamp
    return float(s.sec) + float(s.nanosec) * 1e-9


@dataclass
class _Edge:
    static: bool
    times: list[float]
    t: list[F64]
    q: list[F64]


class _TfBuffer:
    """Every transform of a bag, for looking up ``target <- source`` at a time."""

    def __init__(self, max_gap_s: float) -> None:
        self.max_gap_s = max_gap_s
        self.edges: dict[tuple[str, str], _Edge] = {}
        self.parent_of: dict[str, str] = {}

    def add(self, parent: str, child: str, stamp: float, t: Any, q: Any, *, static: bool) -> None:
        parent, child = _frame_id(parent), _frame_id(child)
        if not parent or not child or parent == child:
            return
        key = (parent, child)
        edge = self.edges.get(key)
        if edge is None:
            if self.parent_of.get(child, parent) != parent:
                raise DataError(f"frame {child!r} has two parents ({self.parent_of[child]!r} and {parent!r}) "
                                "in the bag's transforms", field="tf")
            edge = self.edges[key] = _Edge(static, [], [], [])
            self.parent_of[child] = parent
        tr = Transform.make(t, q)
        edge.times.append(stamp)
        edge.t.append(tr.t)
        edge.q.append(tr.q)

    def finish(self) -> None:
        for e in self.edges.values():
            order = np.argsort(e.times, kind="stable")
            e.times = [e.times[i] for i in order]
            e.t = [e.t[i] for i in order]
            e.q = [e.q[i] for i in order]

    def root(self, frame: str) -> str:
        f = _frame_id(frame)
        seen = set()
        while f in self.parent_of and f not in seen:
            seen.add(f)
            f = self.parent_of[f]
        return f

    def _edge_at(self, key: tuple[str, str], stamp: float) -> Transform | None:
        e = self.edges[key]
        if e.static or len(e.times) == 1:
            if not e.static and abs(stamp - e.times[0]) > self.max_gap_s:
                return None
            return Transform(e.t[-1], e.q[-1])
        times = e.times
        if stamp < times[0] - self.max_gap_s or stamp > times[-1] + self.max_gap_s:
            return None
        j = int(np.searchsorted(times, stamp))
        if j <= 0:
            return Transform(e.t[0], e.q[0])
        if j >= len(times):
            return Transform(e.t[-1], e.q[-1])
        t0, t1 = times[j - 1], times[j]
        if t1 - t0 > 2 * self.max_gap_s and min(stamp - t0, t1 - stamp) > self.max_gap_s:
            return None  # inside a gap in the transforms: no trustworthy pose
        s = 0.0 if t1 <= t0 else (stamp - t0) / (t1 - t0)
        return Transform(e.t[j - 1] + s * (e.t[j] - e.t[j - 1]), _slerp(e.q[j - 1], e.q[j], s))

    def _branches(self, target: str, source: str) -> tuple[list[str], list[str]] | None:
        """The frames from ``target`` and from ``source`` up to (not including) their lowest common
        ancestor, or None when they share no root (both ids already normalised)."""
        up_s, up_t = [source], [target]
        while up_s[-1] in self.parent_of and len(up_s) < 256:
            up_s.append(self.parent_of[up_s[-1]])
        while up_t[-1] in self.parent_of and len(up_t) < 256:
            up_t.append(self.parent_of[up_t[-1]])
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            return None
        return up_t[:up_t.index(common)], up_s[:up_s.index(common)]

    def lookup(self, target: str, source: str, stamp: float) -> Transform | None:
        """``target <- source`` at ``stamp`` seconds, or None when not known there."""
        target, source = _frame_id(target), _frame_id(source)
        if target == source:
            return Transform.identity()
        branches = self._branches(target, source)
        if branches is None:
            return None
        common_to_source = self._chain(branches[1], stamp)
        common_to_target = self._chain(branches[0], stamp)
        if common_to_source is None or common_to_target is None:
            return None
        return common_to_target.inverse() @ common_to_source

    def _chain(self, frames: list[str], stamp: float) -> Transform | None:
        """``ancestor <- frames[0]`` where ``frames`` climbs from a frame up to (not including) the ancestor."""
        out = Transform.identity()
        for f in reversed(frames):  # ancestor first: out = ancestor <- parent(f), then @ (parent(f) <- f)
            edge = self._edge_at((self.parent_of[f], f), stamp)
            if edge is None:
                return None
            out = out @ edge
        return out


PC2 = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
ODOM = ("nav_msgs/msg/Odometry", "nav_msgs/Odometry")
TF = ("tf2_msgs/msg/TFMessage", "tf2_msgs/TFMessage")


class BagRecording:
    """A ROS 1 ``.bag``, a ROS 2 bag folder or an ``.mcap`` file as frames (see the module docstring).

    Args:
        path: the ``.bag`` file, the ROS 2 bag folder or the ``.mcap`` file.
        cloud_topic: the PointCloud2 topic (None: the only one in the bag).
        odom_topic: an Odometry topic to use (None: every Odometry topic; ``""``: none, TF only).
        map_frame: the frame the map is built in (see the module docstring for the default).
        max_gap_s: seconds a cloud's stamp may lie beyond the transforms it needs.
    """

    def __init__(self, path: str | Path, *, cloud_topic: str | None = None, odom_topic: str | None = None,
                 map_frame: str | None = None, max_gap_s: float = 0.2) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(f"no bag at {self.path}", field="path")
        self.name = self.path.name
        self.max_gap_s = float(max_gap_s)
        self.skipped = 0
        self._tf = _TfBuffer(self.max_gap_s)
        odom_frames: list[str] = []
        with self._reader() as reader:
            conns = reader.connections
            clouds = [c for c in conns if c.msgtype in PC2]
            if cloud_topic is not None:
                clouds = [c for c in clouds if c.topic == cloud_topic]
                if not clouds:
                    raise DataError(f"{self.path}: no PointCloud2 topic {cloud_topic!r} (PointCloud2 topics: "
                                    f"{sorted({c.topic for c in conns if c.msgtype in PC2})})", field="cloud_topic")
            topics = sorted({c.topic for c in clouds})
            if not topics:
                raise DataError(f"{self.path}: the bag holds no sensor_msgs/PointCloud2 messages", field="cloud_topic")
            if len(topics) > 1:
                raise DataError(f"{self.path}: several PointCloud2 topics {topics}: choose one with cloud_topic",
                                field="cloud_topic")
            self.cloud_topic = topics[0]
            odoms = [c for c in conns if c.msgtype in ODOM]
            if odom_topic:
                odoms = [c for c in odoms if c.topic == odom_topic]
                if not odoms:
                    raise DataError(f"{self.path}: no Odometry topic {odom_topic!r}", field="odom_topic")
            elif odom_topic == "":
                odoms = []
            tfs = [c for c in conns if c.msgtype in TF]
            for conn, _t, raw in self._messages(reader, odoms + tfs):
                msg = self._decode(reader, raw, conn)
                if conn.msgtype in ODOM:
                    p = msg.pose.pose
                    self._tf.add(msg.header.frame_id, msg.child_frame_id, _stamp(msg.header),
                                 [p.position.x, p.position.y, p.position.z],
                                 [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w], static=False)
                    odom_frames.append(_frame_id(msg.header.frame_id))
                else:
                    static = conn.topic.rstrip("/").endswith("tf_static")
                    for ts in msg.transforms:
                        tr, rot = ts.transform.translation, ts.transform.rotation
                        self._tf.add(ts.header.frame_id, ts.child_frame_id, _stamp(ts.header),
                                     [tr.x, tr.y, tr.z], [rot.x, rot.y, rot.z, rot.w], static=static)
            self.n_frames = sum(int(c.msgcount) for c in clouds)
            if self.n_frames == 0:
                raise DataError(f"{self.path}: the PointCloud2 topic {self.cloud_topic!r} holds no messages",
                                field="cloud_topic")
        self._tf.finish()
        if not self._tf.edges:
            raise DataError(f"{self.path}: the bag holds no poses (no nav_msgs/Odometry and no /tf transforms)",
                            field="odom_topic")
        self.map_frame = _frame_id(map_frame) if map_frame else (odom_frames[0] if odom_frames else None)

    def _what(self) -> str:
        if self.path.suffix == ".mcap" or (self.path.is_dir() and any(self.path.glob("*.mcap"))):
            return "ROS 2 MCAP bag (truncated or corrupt?)"
        return "ROS 1 / ROS 2 bag"

    def _reader(self) -> Any:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        try:
            reader = AnyReader([self.path], default_typestore=get_typestore(Stores.LATEST))
            reader.open()
        except Exception as exc:  # rosbags raises its own tree (ReaderError, ...); translate at the edge
            raise DataError(f"{self.path}: not a readable {self._what()}: {type(exc).__name__}: {exc}",
                            field="path") from None
        return _Closing(reader)

    def _messages(self, reader: Any, connections: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
        """``reader.messages`` with the storage's own failures (a chunk cut short, a bad record
        length) as a :class:`DataError`; the caller's exceptions pass through untouched."""
        it = iter(reader.messages(connections=connections))
        n = 0
        while True:
            try:
                item = next(it)
            except StopIteration:
                return
            except Exception as exc:  # rosbags' storage readers raise anything from struct to zstd errors
                raise DataError(f"{self.path}: not a readable {self._what()}: reading "
                                f"{', '.join(sorted({c.topic for c in connections}))} failed after {n} message(s): "
                                f"{type(exc).__name__}: {exc}", field="path") from None
            n += 1
            yield item

    def _decode(self, reader: Any, raw: bytes, conn: Any) -> Any:
        try:
            return reader.deserialize(raw, conn.msgtype)
        except Exception as exc:
            raise DataError(f"{self.path}: cannot decode a {conn.msgtype} message on {conn.topic}: {exc}",
                            field=conn.topic) from None

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[Frame]:
        self.skipped = 0
        with self._reader() as reader:
            # connections belong to the reader that listed them: select this reader's own by topic
            clouds = [c for c in reader.connections if c.topic == self.cloud_topic and c.msgtype in PC2]
            for i, (conn, _t, raw) in enumerate(self._messages(reader, clouds)):
                msg = self._decode(reader, raw, conn)
                stamp = _stamp(msg.header)
                frame = _frame_id(msg.header.frame_id)
                target = self.map_frame or self._tf.root(frame)
                pose = self._tf.lookup(target, frame, stamp)
                if pose is None:
                    self.skipped += 1
                    continue
                pts = pose.apply(pointcloud2_xyz(msg))
                yield Frame(i, stamp, pts.astype(np.float32), pose.t.copy(), pose.yaw)


class _Closing:
    def __init__(self, reader: Any) -> None:
        self.reader = reader

    def __enter__(self) -> Any:
        return self.reader

    def __exit__(self, *exc: object) -> None:
        self.reader.close()


def open_recording(path: str | Path, **kwargs: Any) -> ScanSource:
    """A :class:`FolderRecording` (a folder with ``poses.csv``/``poses.json``) or a
    :class:`BagRecording` (a ``.bag`` file, a ROS 2 bag folder with ``metadata.yaml``, an ``.mcap``
    or ``.db3`` file of such a folder, a bare ``.mcap`` file); ``kwargs`` go to the class chosen."""
    p = Path(path)
    if p.is_dir() and ((p / "poses.csv").is_file() or (p / "poses.json").is_file()):
        return FolderRecording(p, **kwargs)
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
        p = p.parent
    if (p.is_file() and p.suffix in (".bag", ".mcap")) or (p.is_dir() and (p / "metadata.yaml").is_file()):
        return BagRecording(p, **kwargs)
    if not p.exists():
        raise DataError(f"no recording at {p}", field="recording")
    raise DataError(f"{p} is neither a folder of point clouds with poses.csv/poses.json, a ROS 1 .bag, a "
                    "ROS 2 bag folder (metadata.yaml) nor an .mcap file", field="recording")

