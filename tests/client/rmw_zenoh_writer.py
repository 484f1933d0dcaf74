"""A stand-in for a ROS 2 robot on rmw_zenoh: it writes what rmw_zenoh writes, built here by hand
from rmw_zenoh's documented formats (not with occdiff's own key builders, so the two are checked
against each other): data keys ``<domain>/<topic>/<dds type>/<type hash>``, CDR payloads,
the 33-byte (or the older labelled) attachment, liveliness tokens, and ``/tf_static`` from a
cached (advanced) publisher that late subscribers query."""

from __future__ import annotations

import struct
import time

import zenoh
import zenoh.ext

from occdiff.shared.zenoh_config import zenoh_config
from occdiff.testing import no_start_delay

# golden strings: rmw_zenoh on Jazzy / Kilted / Rolling (RIHS01) and Humble (no type hashes)
HASHES = {
    "sensor_msgs/msg/PointCloud2": "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "visualization_msgs/msg/MarkerArray": "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf",
    "octomap_msgs/msg/Octomap": "RIHS01_9891a19a05b70ec20aa8f45db3f8300b9ab80afff32c61c549d25087da9625b0",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}
DDS = {
    "sensor_msgs/msg/PointCloud2": "sensor_msgs::msg::dds_::PointCloud2_",
    "tf2_msgs/msg/TFMessage": "tf2_msgs::msg::dds_::TFMessage_",
    "nav_msgs/msg/Odometry": "nav_msgs::msg::dds_::Odometry_",
    "visualization_msgs/msg/MarkerArray": "visualization_msgs::msg::dds_::MarkerArray_",
    "octomap_msgs/msg/Octomap": "octomap_msgs::msg::dds_::Octomap_",
}


# batches of 64 kB a link may queue (Zenoh's default: 2, less than one 190 kB test cloud; the most: 16)
QUEUE_BATCHES = 16


def zconfig(mode: str, endpoint: str) -> zenoh.Config:
    """A session of the stand-ins (router, robot, observers). Their links may queue a few clouds: with
    congestion control *drop* (rmw_zenoh's), a sample that finds the queue full is dropped once the
    link's sender has not drained it within 1 ms (50 ms for a fragmented one), which a loaded CPU
    can stall for; the tests that count losses make them on purpose (sequence numbers skipped)."""
    if mode == "router":
        cfg = no_start_delay(zenoh_config("router", listen=[endpoint]))
    else:
        cfg = zenoh_config(mode, connect=[endpoint], listen=[])  # type: ignore[arg-type]
    cfg.insert_json5("transport/link/tx/queue/size/data", str(QUEUE_BATCHES))
    cfg.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
    return cfg


def attachment(seq: int, gid: bytes, *, labelled: bool = False) -> bytes:
    ts = time.time_ns()
    if labelled:
        return (b"\x0fsequence_number" + struct.pack("<q", seq) + b"\x10source_timestamp" + struct.pack("<q", ts)
                + b"\x0asource_gid" + b"\x10" + gid)
    return struct.pack("<q", seq) + struct.pack("<q", ts) + b"\x10" + gid


class FakeRobot:
    """One node ``/fake_robot`` publishing ``topics`` (name -> msgtype), through a client session."""

    def __init__(self, endpoint: str, topics: dict[str, str], *, domain: int = 0, distro: str = "jazzy",
                 labelled: bool = False, static_topics: tuple[str, ...] = ("/tf_static",)) -> None:
        self.session = zenoh.open(zconfig("client", endpoint))
        self.zid = str(self.session.info.zid())
        self.labelled = labelled
        self.tokens = [self.session.liveliness().declare_token(f"@ros2_lv/{domain}/{self.zid}/0/0/NN/%/%/fake_robot")]
        self.pubs: dict[str, object] = {}
        self.seq: dict[str, int] = {}
        self.gid: dict[str, bytes] = {}
        for i, (topic, msgtype) in enumerate(topics.items(), start=1):
            h = "TypeHashNotSupported" if distro == "humble" else HASHES[msgtype]
            key = f"{domain}/{topic.strip('/')}/{DDS[msgtype]}/{h}"
            static = topic in static_topics
            qos = ":1:,1:,:,:,," if static else "::,10:,:,:,,"
            self.tokens.append(self.session.liveliness().declare_token(
                f"@ros2_lv/{domain}/{self.zid}/0/{i}/MP/%/%/fake_robot/{topic.replace('/', '%')}/{DDS[msgtype]}/{h}/{qos}"))
            if static:
                self.pubs[topic] = zenoh.ext.declare_advanced_publisher(
                    self.session, key, congestion_control=zenoh.CongestionControl.DROP,
                    cache=zenoh.ext.CacheConfig(1), publisher_detection=True)
            else:
                self.pubs[topic] = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP)
            self.seq[topic] = 0
            self.gid[topic] = bytes([i] * 16)

    def put(self, topic: str, cdr: bytes, *, skip: int = 0, attach: bytes | None | bool = True) -> None:
        """Publish one CDR payload (``skip``: pretend that many samples were lost before it;
        ``attach``: True for rmw_zenoh's attachment, None for none, bytes for those bytes)."""
        self.seq[topic] += 1 + skip
        att = attachment(self.seq[topic], self.gid[topic], labelled=self.labelled) if attach is True else attach
        if att is None:
            self.pubs[topic].put(cdr)
        else:
            self.pubs[topic].put(cdr, attachment=att)

    def matched(self) -> bool:
        """Whether every plain publisher has a matching subscriber (Zenoh's routing has settled)."""
        return all(p.matching_status.matching for p in self.pubs.values() if isinstance(p, zenoh.Publisher))

    def close(self) -> None:
        for t in self.tokens:
            t.undeclare()
        for p in self.pubs.values():
            p.undeclare()
        self.session.close()
