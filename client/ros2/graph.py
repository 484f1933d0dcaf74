"""occdiff as a ROS 2 node on rmw_zenoh's wire: one Zenoh session (client mode) with the node's
liveliness token, subscriptions and publishers that speak rmw_zenoh's keys, CDR payloads and
attachments. The only module of :mod:`occdiff.client.ros2` that touches Zenoh.

Subscriptions listen on ``<domain>/<topic>/<type>/*`` (any type hash: a robot on another distro
is still heard; the hash seen is logged once when it is not the expected one). A transient-local
subscription (``/tf_static``) is a Zenoh advanced subscriber that asks late-joining publishers for
their history, as rmw_zenoh's cached publishers expect. Every sample's attachment is read (both
layouts) and its sequence number checked per publisher GID: gaps are counted, since rmw_zenoh
publishes with congestion control *drop* and Zenoh may drop a large sample.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from occdiff.client.ros2.attachment import Attachment
from occdiff.client.ros2.keys import (
    KEEP_LAST,
    RELIABLE,
    TRANSIENT_LOCAL,
    VOLATILE,
    LivelinessToken,
    Qos,
    entity_gid,
    topic_key,
)
from occdiff.client.ros2.messages import Codec
from occdiff.shared.errors import ConfigError, DataError, TransportError

__all__ = ["Publisher", "Received", "RosGraph", "SequenceTracker"]

log = logging.getLogger(__name__)

SENSOR_QOS = Qos(reliability=2, durability=VOLATILE, history=KEEP_LAST, depth=5)
STATIC_QOS = Qos(reliability=RELIABLE, durability=TRANSIENT_LOCAL, history=KEEP_LAST, depth=1)


@dataclass(frozen=True)
class Received:
    """One sample as it arrived. ``payload``: CDR bytes; ``attachment``: None when absent or unreadable;
    ``t_received``: monotonic seconds."""

    topic: str
    payload: bytes
    attachment: Attachment | None
    t_received: float


class SequenceTracker:
    """Gaps in each publisher's sequence numbers (rmw_zenoh numbers a publisher's samples 1, 2, ...)."""

    def __init__(self) -> None:
        self.last: dict[bytes, int] = {}
        self.gaps = 0
        self.reordered = 0
        self.lock = threading.Lock()

    def see(self, att: Attachment) -> int:
        """Record one sample; returns how many samples were missed just before it."""
        with self.lock:
            prev = self.last.get(att.gid)
            if prev is not None and att.sequence_number <= prev:
                self.reordered += 1
                return 0
            self.last[att.gid] = att.sequence_number
            missed = 0 if prev is None else att.sequence_number - prev - 1
            self.gaps += missed
            return missed


class Publisher:
    """A ROS 2 publisher: puts CDR payloads with rmw_zenoh's attachment on the topic's key."""

    def __init__(self, graph: RosGraph, topic: str, msgtype: str, qos: Qos, token: LivelinessToken) -> None:
        self.topic, self.msgtype, self.qos = topic, msgtype, qos
        self.key = topic_key(graph.domain_id, topic, msgtype, graph.codec.type_hash(msgtype))
        self.gid = entity_gid(token.key())
        self._seq = 0
        self._lock = threading.Lock()
        import zenoh

        self._pub = graph.session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE if qos.reliability == RELIABLE else zenoh.Reliability.BEST_EFFORT)
        self._token = graph.session.liveliness().declare_token(token.key())
        self.published = 0

    def publish(self, msg: Any, codec: Codec) -> int:
        """Encode and put one message; returns its payload size in bytes."""
        payload = codec.encode(msg)
        with self._lock:
            self._seq += 1
            att = Attachment(self._seq, time.time_ns(), self.gid).encode()
            self._pub.put(payload, attachment=att)
            self.published += 1
        return len(payload)

    def close(self) -> None:
        entities: tuple[Any, ...] = (self._token, self._pub)
        for e in entities:
            try:
                e.undeclare()
            except Exception:  # already gone with the session
                pass


class RosGraph:
    """One node on the ROS graph over Zenoh.

    Args:
        endpoints: Zenoh locators of the router (the robot's ``rmw_zenohd``, e.g.
            ``tcp/192.168.1.10:7447``); the session connects as a client.
        codec: the distro's :class:`~occdiff.client.ros2.messages.Codec`.
        domain_id: ``ROS_DOMAIN_ID``.
        node, namespace: the node's ROS name.
        zenoh_config: a Zenoh JSON5 file loaded first (TLS), as for the prediction transports.
    """

    def __init__(self, endpoints: Sequence[str], codec: Codec, *, domain_id: int = 0, node: str = "occdiff",
                 namespace: str = "/", zenoh_config: str | None = None) -> None:
        import zenoh

        from occdiff.client.transports.zenoh import zenoh_config as make_config

        self.codec, self.domain_id, self.node, self.namespace = codec, domain_id, node, namespace
        cfg = make_config(list(endpoints), mode="client", config_file=zenoh_config)
        # rmw_zenoh's advanced publishers and subscribers order history by sample timestamps
        cfg.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
        try:
            self.session = zenoh.open(cfg)
        except Exception as exc:  # zenoh's ZError: router unreachable, bad locator
            raise TransportError(f"cannot open a Zenoh session to {list(endpoints)}: {exc}") from None
        self.zid = str(self.session.info.zid())
        self._next_id = 0
        self.node_id = self._new_id()
        self._entities: list[Any] = []
        self.counts: Counter[str] = Counter()
        self.sequences = SequenceTracker()
        self._hash_warned: set[str] = set()
        node_token = LivelinessToken(domain_id, self.zid, self.node_id, self.node_id, "NN", node, namespace)
        self._entities.append(self.session.liveliness().declare_token(node_token.key()))

    def _new_id(self) -> int:
        i = self._next_id
        self._next_id += 1
        return i

    def _token(self, kind: str, topic: str, msgtype: str, qos: Qos) -> LivelinessToken:
        return LivelinessToken(self.domain_id, self.zid, self.node_id, self._new_id(), kind, self.node, self.namespace,
                               topic=topic, type_name=self.codec.dds_name(msgtype),
                               type_hash=self.codec.type_hash(msgtype), qos=qos)

    def advertise(self, topic: str, msgtype: str, qos: Qos | None = None) -> Publisher:
        q = qos if qos is not None else Qos(depth=1)
        pub = Publisher(self, topic, msgtype, q, self._token("MP", topic, msgtype, q))
        self._entities.append(pub)
        return pub

    def subscribe(self, topic: str, msgtype: str, callback: Callable[[Received], None], *,
                  qos: Qos | None = None) -> None:
        """Call ``callback`` (on a Zenoh thread: keep it short) for every sample of ``topic``."""
        import zenoh
        import zenoh.ext

        q = qos if qos is not None else SENSOR_QOS
        expected = self.codec.type_hash(msgtype)
        key = topic_key(self.domain_id, topic, msgtype, "*")

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                got_hash = str(sample.key_expr).rsplit("/", 1)[-1]
                if got_hash != expected and got_hash not in self._hash_warned:
                    self._hash_warned.add(got_hash)
                    log.warning("%s: a publisher sends type hash %s, %s expects %s (another ROS 2 distro?)",
                                topic, got_hash, self.codec.distro, expected)
                att = None
                if sample.attachment is not None:
                    try:
                        att = Attachment.decode(sample.attachment.to_bytes())
                    except DataError as exc:
                        self.counts["attachment_errors"] += 1
                        log.error("%s: unreadable attachment: %s", topic, exc.message)
                else:
                    self.counts["attachment_missing"] += 1
                if att is not None:
                    missed = self.sequences.see(att)
                    if missed:
                        self.counts[f"sequence_gaps {topic}"] += missed
                        log.warning("%s: %d sample(s) lost before sequence number %d", topic, missed,
                                    att.sequence_number)
                callback(Received(topic, sample.payload.to_bytes(), att, time.monotonic()))
            except Exception:  # a callback bug must not kill Zenoh's thread silently
                self.counts["callback_errors"] += 1
                log.exception("%s: sample handler failed", topic)

        sub: Any
        if q.durability == TRANSIENT_LOCAL:
            sub = zenoh.ext.declare_advanced_subscriber(
                self.session, key, on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=max(1, q.depth)),
                subscriber_detection=True)
        else:
            sub = self.session.declare_subscriber(key, on_sample)
        token = self.session.liveliness().declare_token(self._token("MS", topic, msgtype, q).key())
        self._entities += [sub, token]

    def close(self) -> None:
        for e in reversed(self._entities):
            try:
                if isinstance(e, Publisher):
                    e.close()
                else:
                    e.undeclare()
            except Exception:  # undeclaring twice, or the session already closed
                pass
        self._entities.clear()
        self.session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> RosGraph:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def check_node_name(name: str) -> str:
    if not name or not name.replace("_", "a").isalnum() or name[0].isdigit():
        raise ConfigError(f"a ROS node name is letters, digits and '_' (not first a digit), got {name!r}",
                          field="node")
    return name
