"""The ROS 2 messages ``occdiff ros`` reads and writes, as CDR through rosbags' typestores (pure
Python, no ROS). Pure functions: bytes in, message objects or numpy arrays out, and back.

Payloads are CDR with its 4-byte encapsulation header (``00 01 00 00``: little-endian plain CDR),
exactly the bytes rmw_zenoh puts in a sample. ``octomap_msgs/msg/Octomap`` is not in rosbags'
stores: it is registered here from its ``.msg`` definition.

Errors: :class:`~occdiff.shared.errors.DataError` for a payload that does not decode, naming the
type.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.client.ros2.keys import NO_TYPE_HASH, dds_type_name
from occdiff.shared.errors import ConfigError, DataError

__all__ = ["MAP_FIELDS", "MARKER_ARRAY", "OCTOMAP", "ODOMETRY", "POINTCLOUD2", "TF_MESSAGE", "Codec",
           "codec"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ODOMETRY = "nav_msgs/msg/Odometry"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
OCTOMAP = "octomap_msgs/msg/Octomap"

OCTOMAP_MSG = """\
std_msgs/Header header
bool binary
string id
float64 resolution
int8[] data
"""

#: the map cloud's point layout: x, y, z float32 metres (voxel centres, map frame), the merged
#: view's occupancy probability, and 1 where the sensor observed the voxel, 0 where it is predicted
MAP_FIELDS = (("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("probability", 12, 7), ("observed", 16, 2))
_MAP_DTYPE = np.dtype({"names": ["x", "y", "z", "probability", "observed"],
                       "formats": ["<f4", "<f4", "<f4", "<f4", "u1"], "offsets": [0, 4, 8, 12, 16],
                       "itemsize": 20})
_STORES = {"humble": "ROS2_HUMBLE", "jazzy": "ROS2_JAZZY", "kilted": "ROS2_KILTED", "rolling": "LATEST"}


class Codec:
    """The typestore of one ROS 2 distro, with the helpers to build and read our messages.

    Args:
        distro: ``humble``, ``jazzy``, ``kilted`` or ``rolling``.
    """

    def __init__(self, distro: str) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        if distro not in _STORES:
            raise ConfigError(f"distro must be one of {sorted(_STORES)}, got {distro!r}", field="distro")
        self.distro = distro
        self.store = get_typestore(getattr(Stores, _STORES[distro]))
        if OCTOMAP not in self.store.fielddefs:
            self.store.register(get_types_from_msg(OCTOMAP_MSG, OCTOMAP))
        self.types = self.store.types

    def type_hash(self, msgtype: str) -> str:
        """The type-hash chunk of a data key: ``RIHS01_<hex>``, or ``TypeHashNotSupported`` on Humble."""
        if self.distro == "humble":
            return str(NO_TYPE_HASH)
        return str(self.store.hash_rihs01(msgtype))

    def dds_name(self, msgtype: str) -> str:
        return str(dds_type_name(msgtype))

    # ------------------------------------------------------------------ CDR
    def encode(self, msg: Any) -> bytes:
        """CDR with the encapsulation header."""
        return bytes(self.store.serialize_cdr(msg, msg.__msgtype__))

    def decode(self, raw: bytes | bytearray | memoryview, msgtype: str) -> Any:
        """A message from CDR bytes; :class:`DataError` for anything that does not decode."""
        b = bytes(raw)
        if len(b) < 4 or b[0] != 0 or b[1] not in (0, 1):
            raise DataError(f"{msgtype}: payload of {len(b)} bytes has no CDR encapsulation header "
                            f"({b[:4].hex()})", field=msgtype)
        try:
            return self.store.deserialize_cdr(b, msgtype)
        except Exception as exc:  # rosbags raises struct / index / its own errors on bad bytes
            raise DataError(f"{msgtype}: malformed CDR payload ({len(b)} bytes): {type(exc).__name__}: {exc}",
                            field=msgtype) from None

    # ------------------------------------------------------------------ builders
    def header(self, frame_id: str, stamp_s: float) -> Any:
        sec = int(np.floor(stamp_s))
        nsec = min(int(round((stamp_s - sec) * 1e9)), 999_999_999)
        return self.types["std_msgs/msg/Header"](self.types["builtin_interfaces/msg/Time"](sec, nsec), frame_id)

    def pointcloud2(self, xyz: Any, frame_id: str, stamp_s: float) -> Any:
        """An unorganized ``PointCloud2`` of ``(N, 3)`` float32 points (fields x, y, z)."""
        p = np.ascontiguousarray(np.asarray(xyz, dtype="<f4").reshape(-1, 3))
        F = self.types["sensor_msgs/msg/PointField"]
        fields = [F("x", 0, 7, 1), F("y", 4, 7, 1), F("z", 8, 7, 1)]
        return self.types[POINTCLOUD2](self.header(frame_id, stamp_s), 1, len(p), fields, False, 12, 12 * len(p),
                                       p.view(np.uint8).reshape(-1), True)

    def map_cloud(self, centres: Any, probability: Any, observed: Any, frame_id: str, stamp_s: float) -> Any:
        """The map as a ``PointCloud2`` of voxel centres with the fields of :data:`MAP_FIELDS`."""
        c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
        arr = np.zeros(len(c), dtype=_MAP_DTYPE)
        arr["x"], arr["y"], arr["z"] = c[:, 0], c[:, 1], c[:, 2]
        arr["probability"] = np.asarray(probability, dtype=np.float32).reshape(-1)
        arr["observed"] = np.asarray(observed, dtype=bool).reshape(-1)
        F = self.types["sensor_msgs/msg/PointField"]
        fields = [F(n, off, dt, 1) for n, off, dt in MAP_FIELDS]
        return self.types[POINTCLOUD2](self.header(frame_id, stamp_s), 1, len(c), fields, False,
                                       _MAP_DTYPE.itemsize, _MAP_DTYPE.itemsize * len(c),
                                       arr.view(np.uint8).reshape(-1), True)

    def octomap(self, data: bytes, resolution: float, frame_id: str, stamp_s: float) -> Any:
        """A binary ``octomap_msgs/msg/Octomap`` (id ``OcTree``) around a binary octree stream."""
        return self.types[OCTOMAP](self.header(frame_id, stamp_s), True, "OcTree", float(resolution),
                                   np.frombuffer(data, dtype=np.int8).copy())

    def frontier_markers(self, positions: Any, frame_id: str, stamp_s: float, *, scale: float = 0.4) -> Any:
        """A ``MarkerArray``: delete the previous markers, then one sphere list (namespace
        ``frontiers``) at ``(N, 3)`` metres."""
        t = self.types
        Marker: Any = t["visualization_msgs/msg/Marker"]
        P = t["geometry_msgs/msg/Point"]
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        pose = t["geometry_msgs/msg/Pose"](P(0.0, 0.0, 0.0), t["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0))
        kw = _marker_defaults(t, Marker)
        header = self.header(frame_id, stamp_s)
        clear = Marker(header=header, ns="frontiers", id=0, type=Marker.SPHERE_LIST, action=Marker.DELETEALL,
                       pose=pose, scale=t["geometry_msgs/msg/Vector3"](scale, scale, scale),
                       color=t["std_msgs/msg/ColorRGBA"](0.1, 0.4, 1.0, 0.9), points=[], **kw)
        spheres = Marker(header=header, ns="frontiers", id=1, type=Marker.SPHERE_LIST, action=Marker.ADD,
                         pose=pose, scale=t["geometry_msgs/msg/Vector3"](scale, scale, scale),
                         color=t["std_msgs/msg/ColorRGBA"](0.1, 0.4, 1.0, 0.9),
                         points=[P(float(x), float(y), float(z)) for x, y, z in pos], **kw)
        return t[MARKER_ARRAY]([clear, spheres] if len(pos) else [clear])

    # ------------------------------------------------------------------ readers
    @staticmethod
    def map_cloud_arrays(msg: Any) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.bool_]]:
        """``(centres (N, 3), probability (N,), observed (N,))`` of a cloud :meth:`map_cloud` built."""
        arr = np.asarray(msg.data, dtype=np.uint8).view(_MAP_DTYPE)
        xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1)
        return xyz, arr["probability"].copy(), arr["observed"].astype(bool)


def _marker_defaults(t: Any, Marker: Any) -> dict[str, Any]:
    """The Marker fields we leave empty; the set differs between distros (Humble has no texture
    or mesh file)."""
    import inspect

    names = set(inspect.signature(Marker).parameters)
    kw: dict[str, Any] = {"lifetime": t["builtin_interfaces/msg/Duration"](0, 0), "frame_locked": False,
                          "colors": [], "text": "", "mesh_resource": "", "mesh_use_embedded_materials": False}
    if "texture_resource" in names:
        kw["texture_resource"] = ""
        kw["texture"] = t["sensor_msgs/msg/CompressedImage"](
            t["std_msgs/msg/Header"](t["builtin_interfaces/msg/Time"](0, 0), ""), "", np.zeros(0, np.uint8))
        kw["uv_coordinates"] = []
    if "mesh_file" in names:
        kw["mesh_file"] = t["visualization_msgs/msg/MeshFile"]("", np.zeros(0, np.uint8))
    return {k: v for k, v in kw.items() if k in names}


@functools.lru_cache(maxsize=8)
def codec(distro: str) -> Codec:
    """The shared :class:`Codec` of ``distro`` (typestores are built once)."""
    return Codec(distro)
