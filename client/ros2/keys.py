"""rmw_zenoh's names on the wire: data keys, type names, type hashes, QoS strings and the
liveliness tokens of the ROS graph. Pure functions, no Zenoh.

Data key of a topic (one per publisher and subscription)::

    <domain_id>/<topic without leading or trailing '/'>/<dds type name>/<type hash>
    0/ouster/points/sensor_msgs::msg::dds_::PointCloud2_/RIHS01_9198...

Liveliness token of an entity (``ros2 node list`` / ``ros2 topic list`` read these)::

    @ros2_lv/<domain_id>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node name>
        [/<topic>/<dds type name>/<type hash>/<qos>]     (publishers and subscriptions)

where ``kind`` is ``NN`` (node), ``MP`` (publisher), ``MS`` (subscription), ``SS`` / ``SC``
(services); every ``/`` inside a field is written ``%`` (the root namespace and enclave ``/``
become ``%``, ``/tf`` becomes ``%tf``). The QoS field lists reliability, durability,
``history,depth``, ``deadline s,ns``, ``lifespan s,ns`` and ``liveliness kind,lease s,ns``
separated by ``:``, each left empty where it equals rmw_zenoh's default (reliable, volatile,
keep-last 42, infinite durations, automatic liveliness).

Type hashes: ROS 2 Iron and later put ``RIHS01_<sha256 hex>`` of the type description in the key
(computed here with rosbags' ``Typestore.hash_rihs01``); rmw_zenoh on Humble, which has no type
hashes, writes ``TypeHashNotSupported``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Literal

from occdiff.shared.errors import ConfigError

__all__ = ["ADMIN_SPACE", "DISTROS", "NO_TYPE_HASH", "Distro", "EntityKind", "LivelinessToken", "Qos",
           "dds_type_name", "entity_gid", "mangle", "parse_liveliness", "topic_key"]

ADMIN_SPACE = "@ros2_lv"
NO_TYPE_HASH = "TypeHashNotSupported"
Distro = Literal["humble", "jazzy", "kilted", "rolling"]
DISTROS: tuple[str, ...] = ("humble", "jazzy", "kilted", "rolling")
EntityKind = Literal["NN", "MP", "MS", "SS", "SC"]
_KINDS = ("NN", "MP", "MS", "SS", "SC")

# rmw enum values (rmw/types.h)
RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
_DEFAULT_DEPTH = 42


def mangle(name: str) -> str:
    """A name as one key-expression chunk: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def _demangle(chunk: str) -> str:
    return chunk.replace("%", "/")


def _check_topic(topic: str) -> str:
    if not isinstance(topic, str) or not topic.strip("/"):
        raise ConfigError(f"a ROS topic must be a non-empty name like '/ouster/points', got {topic!r}",
                          field="topic")
    if any(c in topic for c in "*$?#% "):
        raise ConfigError(f"ROS topic {topic!r} holds a character Zenoh keys cannot carry", field="topic")
    return "/" + topic.strip("/")


def dds_type_name(msgtype: str) -> str:
    """The DDS-style type name rmw_zenoh writes: ``sensor_msgs/msg/PointCloud2`` ->
    ``sensor_msgs::msg::dds_::PointCloud2_``."""
    parts = msgtype.split("/")
    if len(parts) != 3 or not all(parts):
        raise ConfigError(f"a ROS message type must read 'pkg/msg/Name', got {msgtype!r}", field="msgtype")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key(domain_id: int, topic: str, msgtype: str, type_hash: str) -> str:
    """The data key of ``topic`` (``/ouster/points``) carrying ``msgtype`` (``pkg/msg/Name``)."""
    if not isinstance(domain_id, int) or isinstance(domain_id, bool) or not 0 <= domain_id <= 232:
        raise ConfigError(f"ROS domain id must be an int in [0, 232], got {domain_id!r}", field="domain_id")
    return f"{domain_id}/{_check_topic(topic).strip('/')}/{dds_type_name(msgtype)}/{type_hash}"


@dataclass(frozen=True)
class Qos:
    """The QoS of one endpoint, as rmw values (reliability 1 reliable / 2 best effort; durability
    1 transient local / 2 volatile; history 1 keep last / 2 keep all)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 10

    def key(self) -> str:
        """The QoS field of a liveliness token (defaults left empty, as rmw_zenoh writes it)."""
        rel = "" if self.reliability == RELIABLE else str(self.reliability)
        dur = "" if self.durability == VOLATILE else str(self.durability)
        hist = "" if self.history == KEEP_LAST else str(self.history)
        depth = "" if self.depth == _DEFAULT_DEPTH else str(self.depth)
        return f"{rel}:{dur}:{hist},{depth}:,:,:,,"

    @staticmethod
    def parse(text: str) -> Qos:
        parts = text.split(":")
        if len(parts) < 3 or "," not in parts[2]:
            raise ConfigError(f"not an rmw_zenoh QoS field: {text!r}", field="qos")
        hist, depth = parts[2].split(",", 1)
        try:
            return Qos(int(parts[0]) if parts[0] else RELIABLE, int(parts[1]) if parts[1] else VOLATILE,
                       int(hist) if hist else KEEP_LAST, int(depth) if depth else _DEFAULT_DEPTH)
        except ValueError:
            raise ConfigError(f"not an rmw_zenoh QoS field: {text!r}", field="qos") from None


@dataclass(frozen=True)
class LivelinessToken:
    """One entity of the ROS graph, as its liveliness token says.

    Attributes:
        domain_id, zid: the ROS domain and the Zenoh session id (hex) of the process.
        node_id, entity_id: decimal ids unique in that session (a node's entity id is its node id).
        kind: ``NN``, ``MP``, ``MS``, ``SS`` or ``SC``.
        enclave, namespace, node: ROS names (``/`` for the root).
        topic, type_name, type_hash, qos: only for publishers, subscriptions and services.
    """

    domain_id: int
    zid: str
    node_id: int
    entity_id: int
    kind: str
    node: str
    namespace: str = "/"
    enclave: str = "/"
    topic: str | None = None
    type_name: str | None = None
    type_hash: str | None = None
    qos: Qos | None = None

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ConfigError(f"entity kind must be one of {_KINDS}, got {self.kind!r}", field="kind")
        if not self.node or "/" in self.node:
            raise ConfigError(f"a ROS node name must be non-empty without '/', got {self.node!r}", field="node")
        if self.kind != "NN" and (self.topic is None or self.type_name is None or self.type_hash is None
                                  or self.qos is None):
            raise ConfigError(f"a {self.kind} token needs topic, type name, type hash and QoS", field="topic")

    def key(self) -> str:
        head = (f"{ADMIN_SPACE}/{self.domain_id}/{self.zid}/{self.node_id}/{self.entity_id}/{self.kind}/"
                f"{mangle(self.enclave)}/{mangle(self.namespace)}/{mangle(self.node)}")
        if self.kind == "NN":
            return head
        assert self.topic is not None and self.type_name is not None and self.type_hash is not None
        assert self.qos is not None
        return f"{head}/{mangle(_check_topic(self.topic))}/{self.type_name}/{self.type_hash}/{self.qos.key()}"


def parse_liveliness(key: str) -> LivelinessToken:
    """The entity a liveliness token key describes (:class:`ConfigError` for anything else)."""
    parts = str(key).split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or parts[5] not in _KINDS or any(not p for p in parts):
        raise ConfigError(f"not an rmw_zenoh liveliness token: {key!r}", field="liveliness")
    try:
        domain, nid, eid = int(parts[1]), int(parts[3]), int(parts[4])
    except ValueError:
        raise ConfigError(f"not an rmw_zenoh liveliness token: {key!r}", field="liveliness") from None
    common = dict(domain_id=domain, zid=parts[2], node_id=nid, entity_id=eid, kind=parts[5],
                  enclave=_demangle(parts[6]), namespace=_demangle(parts[7]), node=_demangle(parts[8]))
    if parts[5] == "NN":
        return LivelinessToken(**common)  # type: ignore[arg-type]
    if len(parts) < 13:
        raise ConfigError(f"a {parts[5]} liveliness token without topic fields: {key!r}", field="liveliness")
    return LivelinessToken(**common, topic=_demangle(parts[9]), type_name=parts[10],  # type: ignore[arg-type]
                           type_hash=parts[11], qos=Qos.parse(parts[12]))


def entity_gid(token_key: str) -> bytes:
    """16 bytes that identify an entity, derived from its liveliness token key (rmw_zenoh hashes
    the same key with XXH3-128; subscribers only compare GIDs, so any stable 16-byte digest works)."""
    return hashlib.blake2b(token_key.encode(), digest_size=16).digest()
