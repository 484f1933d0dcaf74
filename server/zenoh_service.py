"""The Zenoh front-end (keys in :mod:`occdiff.shared.keys`, behaviour in ``docs/server.md``).

- declares the liveliness token ``occdiff/v1/servers/{server_id}`` once the model is warm;
- subscribes to ``occdiff/v1/servers/{server_id}/requests/*``: the callback only stamps the receipt time and
  hands the bytes to an intake thread (a slow callback would stall the whole session's receive path) through a
  bounded :class:`~occdiff.shared.handoff.HandoffQueue`: when the intake falls behind a flood, the oldest
  request is dropped and counted in ``occdiff_zenoh_handoff_dropped_total{queue="requests"}``, never waited on;
- the intake thread runs :meth:`PredictionService.handle`; answers go to a reply thread that publishes them
  on ``occdiff/v1/predictions/{robot_id}``, reliable with congestion control BLOCK (DROP lost replies
  under load), so neither the session nor the engine thread waits on the other;
- answers queries on ``occdiff/v1/servers/{server_id}/model`` with the ``GET /v1/model`` JSON, from a thread of
  its own fed the same way (``queue="model_queries"``).

``mode="router"``: the service's own Zenoh session is the router robots connect to (listens on the endpoint);
``mode="client"``: it connects to an existing router. Scouting is always off.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future, wait
from pathlib import Path
from typing import Any, Literal

import zenoh

from occdiff.server.service import PredictionService, Reply
from occdiff.shared import keys
from occdiff.shared.errors import ConfigError, FieldValueError, MessageTooLarge, OccdiffError
from occdiff.shared.handoff import HandoffClosed, HandoffQueue
from occdiff.shared.protocol import CONTENT_TYPE, PredictRequest, encode, error_reply_from_exception
from occdiff.shared.zenoh_config import zenoh_config

__all__ = ["ZenohService", "server_config"]

log = logging.getLogger(__name__)

_MAX_PUBLISHERS = 1024  # one cached publisher per robot; the least recently used beyond this is undeclared
_STOP = object()


def server_config(endpoint: str, mode: Literal["router", "client"], config_file: Path | None = None) -> zenoh.Config:
    """A Zenoh config for the server: ``router`` listens on ``endpoint``, ``client`` connects to it.

    Multicast and gossip scouting are off. ``config_file`` (JSON5: TLS, access control) is loaded first;
    mode, endpoints and scouting are then set from the arguments.
    """
    if mode not in ("router", "client"):
        raise ConfigError(f"zenoh mode must be 'router' or 'client', got {mode!r}", field="zenoh_mode")
    if mode == "router":
        return zenoh_config("router", listen=[endpoint], connect=[], config_file=config_file)
    return zenoh_config("client", connect=[endpoint], listen=[], config_file=config_file)


class ZenohService:
    """Serves :class:`PredictionService` over one Zenoh session. Use as a context manager or call
    :meth:`start` / :meth:`close`; :meth:`announce` declares the liveliness token (after warm-up).

    ``queue_capacity``: most received requests (and most model queries) waiting for their thread; past that
    the oldest is dropped and counted in the service's metrics."""

    def __init__(self, service: PredictionService, *, endpoint: str, mode: Literal["router", "client"] = "router",
                 server_id: str | None = None, config_file: Path | None = None,
                 max_payload_bytes: int | None = None, queue_capacity: int = 256) -> None:
        if not isinstance(queue_capacity, int) or isinstance(queue_capacity, bool) or queue_capacity < 1:
            raise ConfigError(f"queue_capacity must be an int >= 1, got {queue_capacity!r}", field="queue_capacity")
        self.service = service
        self.endpoint = endpoint
        self.mode = mode
        self.server_id = keys.validate_id(server_id or service.server_id, "server_id")
        self.config_file = config_file
        self.max_payload_bytes = max_payload_bytes or service.max_message_bytes
        self._prefix = keys.requests_wildcard(self.server_id)[:-1]  # ".../requests/"
        self._origin = keys.origin_attachment(self.server_id)  # on every reply: robots drop a server they did not ask
        self._session: zenoh.Session | None = None
        self._subscriber: Any = None
        self._queryable: Any = None
        self._token: Any = None
        self._publishers: OrderedDict[str, Any] = OrderedDict()
        dropped = service.metrics.handoff_dropped
        self._intake: HandoffQueue[tuple[float, str, bytes]] = HandoffQueue(
            queue_capacity, name="requests", on_drop=lambda _i: dropped.labels(queue="requests").inc())
        self._queries: HandoffQueue[Any] = HandoffQueue(
            queue_capacity, name="model_queries", on_drop=lambda _q: dropped.labels(queue="model_queries").inc())
        for name in ("requests", "model_queries"):
            dropped.labels(queue=name)  # shown at 0 from the start
        self._replies: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self.published = 0
        self.unroutable = 0
        self._flush_timeout_s = 10.0

    # ----------------------------------------------------------------------------------------- lifecycle

    def start(self) -> ZenohService:
        cfg = server_config(self.endpoint, self.mode, self.config_file)
        try:
            self._session = zenoh.open(cfg)
        except Exception as exc:  # ZError: endpoint in use, unreachable router, bad TLS files
            raise ConfigError(f"cannot open a Zenoh {self.mode} session on {self.endpoint}: {exc}",
                              field="zenoh") from None
        self._threads = [threading.Thread(target=self._intake_loop, name="occdiff-zenoh-intake", daemon=True),
                         threading.Thread(target=self._reply_loop, name="occdiff-zenoh-replies", daemon=True),
                         threading.Thread(target=self._query_loop, name="occdiff-zenoh-queries", daemon=True)]
        for t in self._threads:
            t.start()
        self._subscriber = self._session.declare_subscriber(keys.requests_wildcard(self.server_id), self._on_sample)
        self._queryable = self._session.declare_queryable(keys.model_key(self.server_id),
                                                          self._on_model_query)
        return self

    def announce(self) -> None:
        """Declare the liveliness token: robots see this server from now on."""
        if self._session is not None and self._token is None:
            self._token = self._session.liveliness().declare_token(keys.server_token_key(self.server_id))

    def withdraw(self) -> None:
        """Undeclare the liveliness token (robots stop choosing this server); requests still get answers."""
        token, self._token = self._token, None
        if token is not None:
            try:
                token.undeclare()
            except Exception:  # the session may already be closing
                log.debug("liveliness token undeclare failed", exc_info=True)

    def close(self, *, flush_timeout_s: float = 10.0) -> None:
        """Stop taking requests, wait (up to ``flush_timeout_s``) for the answers in flight, close the session."""
        self.withdraw()
        sub, self._subscriber = self._subscriber, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:
                log.debug("subscriber undeclare failed", exc_info=True)
        if self._threads:
            self._flush_timeout_s = flush_timeout_s
            self._intake.close()  # what was received before still gets its answer
            self._queries.close()
            for t in self._threads:
                t.join(flush_timeout_s)
            self._threads = []
        session, self._session = self._session, None
        if session is not None:
            session.close()

    def __enter__(self) -> ZenohService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------------------- receive

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # the callback runs on Zenoh's receive path: stamp and hand over, nothing else
        self._intake.put((time.monotonic(), str(sample.key_expr), sample.payload.to_bytes()))

    def _on_model_query(self, query: zenoh.Query) -> None:
        self._queries.put(query)  # answered from the query thread; a query dropped unanswered just times out

    def _query_loop(self) -> None:
        while True:
            try:
                query = self._queries.get()
            except HandoffClosed:
                return
            try:
                body = json.dumps(self.service.model_info()).encode()
                query.reply(query.key_expr, body, encoding="application/json")
            except Exception:
                log.exception("could not answer a model query")
            finally:
                query.drop()  # the querier's get() ends now, not when this object is collected

    def _intake_loop(self) -> None:
        pending: list[Future[Reply]] = []
        while True:
            try:
                received, key, data = self._intake.get()
            except HandoffClosed:
                break
            robot = key[len(self._prefix):] if key.startswith(self._prefix) else ""
            try:
                keys.validate_id(robot, "robot_id")
            except ValueError:
                self.unroutable += 1  # no robot to answer: the key cannot name a predictions topic
                log.warning("dropped a request on %r: no valid robot id in its key", key)
                continue
            if len(data) > self.max_payload_bytes:
                self._replies.put(self._error_reply(MessageTooLarge(
                    f"payload of {len(data)} bytes exceeds the limit of {self.max_payload_bytes} bytes"), robot))
                continue

            def check(req: PredictRequest, robot: str = robot) -> None:
                if req.robot_id != robot:
                    raise FieldValueError(f"field 'robot_id' = {req.robot_id!r} does not match the key's robot "
                                          f"{robot!r} (publish on {keys.requests_key(self.server_id, req.robot_id)})",
                                          field="robot_id")

            fut = self.service.handle(data, transport="zenoh", received_s=received, robot_id_hint=robot, check=check)
            fut.add_done_callback(lambda f, robot=robot: None if f.cancelled() else self._replies.put((robot, f.result())))
            pending.append(fut)
            pending = [f for f in pending if not f.done()]
        # drain: let everything accepted before the stop be answered, then stop the reply thread
        _, late = wait(pending, timeout=self._flush_timeout_s)
        if late:
            log.warning("%d Zenoh request(s) still unanswered at close", len(late))
        self._replies.put(_STOP)

    def _error_reply(self, exc: OccdiffError, robot: str) -> tuple[str, Reply]:
        self.service.metrics.observe_request("zenoh", exc, 0.0)
        body = encode(error_reply_from_exception(exc, robot_id=robot))
        return (robot, Reply(body=body, error=exc, robot_id=robot))

    # ----------------------------------------------------------------------------------------- reply

    def _reply_loop(self) -> None:
        while True:
            item = self._replies.get()
            if item is _STOP:
                return
            robot, reply = item
            try:
                self._publisher(robot).put(reply.body, encoding=CONTENT_TYPE, attachment=self._origin)
                self.published += 1
            except Exception:
                log.exception("could not publish the answer to robot %s", robot)

    def _publisher(self, robot: str) -> Any:
        pub = self._publishers.get(robot)
        if pub is not None:
            self._publishers.move_to_end(robot)
            return pub
        assert self._session is not None
        pub = self._session.declare_publisher(keys.predictions_key(robot),
                                              congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE)
        self._publishers[robot] = pub
        if len(self._publishers) > _MAX_PUBLISHERS:
            _, old = self._publishers.popitem(last=False)
            old.undeclare()
        return pub
