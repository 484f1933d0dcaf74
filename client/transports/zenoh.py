"""The Zenoh predictor: one client-mode session, live servers by liveliness, replies matched by id.

Key expressions (:mod:`occdiff.shared.keys`): servers announce ``occdiff/v1/servers/{server_id}``
as liveliness tokens; this side publishes requests on
``occdiff/v1/servers/{server_id}/requests/{robot_id}`` (reliable, congestion control BLOCK) and
listens on ``occdiff/v1/predictions/{robot_id}`` for results and errors. A reply whose attachment does
not name the server its request went to (:func:`occdiff.shared.keys.origin_attachment`) is dropped and
counted in ``stats["foreign_replies"]``; one for no request in flight in ``stats["unmatched_replies"]``.

Threads, and why:

- *connector*: a client-mode session cannot open while its router is down, so the session is
  opened in the background, retried until it works; until then no server is live and callers fall
  back at once. Once open, Zenoh reconnects by itself after a router restart.
- *sender*: ``put`` with congestion control BLOCK may wait on a full link; the caller (a robot's
  map loop) must never wait, so puts happen here.
- *dispatcher*: Zenoh callbacks only append to a bounded queue (a slow callback would stall the
  session's receive path), one for replies and one for liveliness changes
  (:class:`~occdiff.shared.handoff.HandoffQueue`, ``queue_capacity`` items each); this thread
  decodes replies, completes futures, applies liveliness changes and fires per-request timeouts.
  Futures are completed outside every lock. When the dispatcher falls behind a flood, a full queue
  drops its oldest item, counted in ``stats["dropped_replies"]`` / ``stats["dropped_liveliness"]``
  (a dropped reply's request ends by its deadline): the session itself never waits.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

import zenoh

from occdiff.shared import keys
from occdiff.shared.errors import (
    ConfigError,
    DeadlineExceeded,
    FieldValueError,
    NoServerAvailable,
    OccdiffError,
    ServerInternal,
    TransportError,
)
from occdiff.shared.handoff import HandoffQueue
from occdiff.shared.protocol import ErrorReply, PredictRequest, PredictResponse, decode, encode
from occdiff.shared.zenoh_config import zenoh_config as shared_zenoh_config

from .base import ClosesOnExit, ModelInfo, check_response, fail_future, resolve_future

__all__ = ["ZenohPredictor", "zenoh_config"]

log = logging.getLogger(__name__)

def zenoh_config(endpoints: Sequence[str], *, mode: str = "client", config_file: str | None = None) -> zenoh.Config:
    """A Zenoh config that connects to ``endpoints`` (e.g. ``["tcp/127.0.0.1:7447"]``) and nothing
    else: multicast and gossip scouting off, no listening socket in client mode.

    ``config_file`` (JSON5, e.g. the TLS settings for ``tls/`` endpoints: ``root_ca_certificate``,
    with mTLS ``connect_certificate`` / ``connect_private_key``) is loaded first; mode, endpoints and
    scouting are then set from the arguments (docs/deployment.md, "Zenoh TLS")."""
    eps = [endpoints] if isinstance(endpoints, str) else list(endpoints)
    if not eps or not all(isinstance(e, str) and "/" in e for e in eps):
        raise ConfigError(f"endpoints must be Zenoh locators like 'tcp/127.0.0.1:7447', got {endpoints!r}")
    if mode not in ("client", "peer"):
        raise ConfigError(f"mode must be 'client' or 'peer', got {mode!r}")
    return shared_zenoh_config(mode, connect=eps, listen=[], config_file=config_file)  # type: ignore[arg-type]


@dataclass(eq=False)
class _Pending:
    request: PredictRequest
    future: Future[PredictResponse]
    server_id: str
    deadline: float  # time.monotonic()
    budget_s: float
    payload: bytes


_STOP = object()


class ZenohPredictor(ClosesOnExit):
    """Predictions over Zenoh from any live occdiff server reachable through ``endpoints``.

    Args:
        endpoints: router locators, e.g. ``["tcp/127.0.0.1:7447"]``.
        timeout_s: default wait for one request, seconds, when :meth:`submit` names none.
        reconnect_s: ``(first, max)`` seconds between tries to open the session while the router
            is unreachable (doubling in between).
        config: a ready :class:`zenoh.Config` instead of building one from ``endpoints``.
        queue_capacity: most replies, and most liveliness changes, waiting for the dispatcher;
            past that the oldest is dropped and counted.

    Listeners added with :meth:`add_listener` hear ``(server_id, alive)`` on each liveliness
    change, from the dispatcher thread (keep them short; never block there).
    """

    name = "zenoh"

    def __init__(self, endpoints: Sequence[str] | str, *, timeout_s: float = 30.0,
                 reconnect_s: tuple[float, float] = (0.1, 2.0), config: zenoh.Config | None = None,
                 queue_capacity: int = 1024) -> None:
        if not timeout_s > 0:
            raise ConfigError(f"timeout_s must be > 0, got {timeout_s!r}")
        if not isinstance(queue_capacity, int) or isinstance(queue_capacity, bool) or queue_capacity < 1:
            raise ConfigError(f"queue_capacity must be an int >= 1, got {queue_capacity!r}", field="queue_capacity")
        self.endpoints = [endpoints] if isinstance(endpoints, str) else list(endpoints)
        self._config = config if config is not None else zenoh_config(self.endpoints)
        self.timeout_s = float(timeout_s)
        self._reconnect = (float(reconnect_s[0]), float(reconnect_s[1]))
        self._lock = threading.Lock()
        self._live_changed = threading.Condition(self._lock)
        self._closed = threading.Event()
        self._session: zenoh.Session | None = None
        self._live_sub: Any = None
        self._live: set[str] = set()
        self._pending: dict[str, _Pending] = {}
        self._outstanding: Counter[str] = Counter()
        self._heap: list[tuple[float, int, str]] = []
        self._seq = itertools.count()
        self._subscribed: dict[str, Any] = {}  # robot_id -> zenoh subscriber of its predictions
        self._publishers: dict[str, Any] = {}  # request key -> publisher (sender thread only)
        self._listeners: list[Callable[[str, bool], None]] = []
        self.stats: Counter[str] = Counter()
        self._wake = threading.Event()  # the dispatcher has something to do (or a new earliest deadline)
        # the callbacks' hand-off queues; drops are counted under each queue's lock
        self._replies: HandoffQueue[tuple[bytes, bytes | None]] = HandoffQueue(
            queue_capacity, name="replies", wake=self._wake, on_drop=lambda _r: self._count_drop("dropped_replies"))
        self._liveliness: HandoffQueue[tuple[str, bool]] = HandoffQueue(
            queue_capacity, name="liveliness", wake=self._wake,
            on_drop=lambda _e: self._count_drop("dropped_liveliness"))
        self._sends: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._threads = [
            threading.Thread(target=self._connect_loop, name="occdiff-zenoh-connect", daemon=True),
            threading.Thread(target=self._dispatch_loop, name="occdiff-zenoh-dispatch", daemon=True),
            threading.Thread(target=self._send_loop, name="occdiff-zenoh-send", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def __repr__(self) -> str:
        return f"ZenohPredictor({self.endpoints!r}, live={sorted(self.live_servers())})"

    # ------------------------------------------------------------------------------------ state

    @property
    def connected(self) -> bool:
        """Whether the session is open (it may still see no server)."""
        return self._session is not None

    def live_servers(self) -> set[str]:
        """Ids of the servers whose liveliness token is currently seen."""
        with self._lock:
            return set(self._live)

    def outstanding(self) -> dict[str, int]:
        """Requests in flight per server id."""
        with self._lock:
            return {k: v for k, v in self._outstanding.items() if v}

    def add_listener(self, fn: Callable[[str, bool], None]) -> None:
        """Call ``fn(server_id, alive)`` on each liveliness change (from the dispatcher thread)."""
        with self._lock:
            self._listeners.append(fn)

    def wait_for_servers(self, n: int = 1, *, timeout_s: float = 10.0) -> set[str]:
        """Block until at least ``n`` servers are live (or ``timeout_s`` passes); returns the live set.
        For tools and tests; a robot's loop should read :meth:`live_servers` instead."""
        end = time.monotonic() + timeout_s
        with self._live_changed:
            while len(self._live) < n and not self._closed.is_set():
                left = end - time.monotonic()
                if left <= 0:
                    break
                self._live_changed.wait(left)
            return set(self._live)

    # ------------------------------------------------------------------------------------ submit

    def submit(self, request: PredictRequest, *, timeout_s: float | None = None,
               server_id: str | None = None) -> Future[PredictResponse]:
        """Publish ``request`` to ``server_id`` (None: the live server with the fewest requests in
        flight) without blocking. The future fails with
        :class:`~occdiff.shared.errors.NoServerAvailable` at once when that server is not live,
        with :class:`~occdiff.shared.errors.TransportError` when the server's token disappears
        while the request is in flight, and with :class:`~occdiff.shared.errors.DeadlineExceeded`
        when no reply came within ``timeout_s`` seconds from now."""
        budget = self.timeout_s if timeout_s is None else float(timeout_s)
        now = time.monotonic()
        fut: Future[PredictResponse] = Future()
        fut.set_running_or_notify_cancel()
        # a request is valid once built (the server's decoder checked it then): the server can always
        # decode it and answer with its request id
        request = request.within(budget)  # the server drops it unanswered once this side stopped waiting
        payload = encode(request)
        error: OccdiffError | None = None
        with self._lock:
            if self._closed.is_set():
                error = TransportError("Zenoh predictor is closed")
            elif server_id is None:
                server_id = min(self._live, key=lambda s: (self._outstanding[s], s), default=None)
                if server_id is None:
                    error = NoServerAvailable(f"no occdiff server is live on Zenoh via {self.endpoints}")
            elif server_id not in self._live:
                error = NoServerAvailable(f"server {server_id!r} is not live on Zenoh")
            if error is None and request.request_id in self._pending:
                error = FieldValueError(f"request id {request.request_id!r} is already in flight",
                                        field="request_id")
            if error is None:
                assert server_id is not None
                p = _Pending(request, fut, server_id, now + budget, budget, payload)
                self._pending[request.request_id] = p
                self._outstanding[server_id] += 1
                heapq.heappush(self._heap, (p.deadline, next(self._seq), request.request_id))
                self.stats["submitted"] += 1
        if error is not None:
            fail_future(fut, error)
            return fut
        self._wake.set()  # this may be the earliest deadline
        self._sends.put(p)
        return fut

    def _finish(self, request_id: str, *, expect: _Pending | None = None) -> _Pending | None:
        """Remove a pending request (under the lock); None when it is gone already."""
        with self._lock:
            p = self._pending.get(request_id)
            if p is None or (expect is not None and p is not expect):
                return None
            del self._pending[request_id]
            self._outstanding[p.server_id] -= 1
            if self._outstanding[p.server_id] <= 0:
                del self._outstanding[p.server_id]
            return p

    # ------------------------------------------------------------------------------------ threads

    def _connect_loop(self) -> None:
        delay = self._reconnect[0]
        while not self._closed.is_set():
            try:
                session = zenoh.open(self._config)
            except zenoh.ZError as exc:
                self.stats["connect_failures"] += 1
                log.debug("Zenoh session to %s not open yet: %s", self.endpoints, exc)
                self._closed.wait(delay)
                delay = min(delay * 2, self._reconnect[1])
                continue
            with self._lock:
                if self._closed.is_set():
                    session.close()  # type: ignore[no-untyped-call]
                    return
                # set before any server can be seen live: whoever sees one finds the session
                self._session = session
            try:
                # history=True: tokens already present are reported as PUTs right away
                self._live_sub = session.liveliness().declare_subscriber(
                    keys.SERVERS_WILDCARD, self._on_liveliness, history=True)
            except zenoh.ZError as exc:
                log.warning("Zenoh liveliness subscription failed: %s", exc)
                with self._lock:
                    self._session = None
                try:
                    session.close()  # type: ignore[no-untyped-call]
                except zenoh.ZError:
                    pass  # close() got there first
                self._closed.wait(delay)
                continue
            log.info("Zenoh session open via %s", self.endpoints)
            return

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        sid = keys.server_id_from_token(str(sample.key_expr))
        if sid is not None:
            self._liveliness.put((sid, sample.kind == zenoh.SampleKind.PUT))

    def _on_reply(self, sample: zenoh.Sample) -> None:
        origin = sample.attachment
        self._replies.put((sample.payload.to_bytes(), None if origin is None else origin.to_bytes()))

    def _count_drop(self, key: str) -> None:
        self.stats[key] += 1
        if self.stats[key] == 1 or self.stats[key] % 1000 == 0:
            log.warning("Zenoh dispatcher behind: %d %s dropped so far (oldest first)", self.stats[key],
                        key.removeprefix("dropped_"))

    def dropped(self) -> dict[str, int]:
        """Items the Zenoh callbacks handed off and a full queue dropped: ``{"replies": n, "liveliness": m}``."""
        return {"replies": self._replies.dropped, "liveliness": self._liveliness.dropped}

    def _send_loop(self) -> None:
        while True:
            p = self._sends.get()
            if p is _STOP:
                return
            if isinstance(p, tuple):  # ("forget", server_id)
                for key in [k for k in self._publishers if k.startswith(keys.server_token_key(p[1]) + "/")]:
                    self._undeclare(self._publishers.pop(key))
                continue
            with self._lock:
                still = self._pending.get(p.request.request_id) is p
                session = self._session
            if not still:
                continue
            try:
                if session is None:
                    raise TransportError("Zenoh session is not open")
                self._ensure_subscribed(session, p.request.robot_id)
                key = keys.requests_key(p.server_id, p.request.robot_id)
                pub = self._publishers.get(key)
                if pub is None:
                    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                    reliability=zenoh.Reliability.RELIABLE)
                    self._publishers[key] = pub
                pub.put(p.payload)
                self.stats["sent"] += 1
            except (zenoh.ZError, TransportError, ValueError) as exc:
                if self._finish(p.request.request_id, expect=p) is not None:
                    err = exc if isinstance(exc, TransportError) else TransportError(
                        f"cannot publish request {p.request.request_id} to {p.server_id}: {exc}")
                    fail_future(p.future, err)

    @staticmethod
    def _undeclare(entity: Any) -> None:
        try:
            entity.undeclare()
        except zenoh.ZError as exc:
            log.debug("undeclare: %s", exc)

    def _ensure_subscribed(self, session: zenoh.Session, robot_id: str) -> None:
        if robot_id in self._subscribed:
            return
        # declared before the first request of this robot goes out on the same link, so the
        # router knows the subscription before any server can answer
        sub = session.declare_subscriber(keys.predictions_key(robot_id), self._on_reply)
        with self._lock:
            self._subscribed[robot_id] = sub

    def _dispatch_loop(self) -> None:
        while not self._closed.is_set():
            with self._lock:
                wait = (self._heap[0][0] - time.monotonic()) if self._heap else None
            self._wake.wait(None if wait is None else max(0.0, wait))
            self._wake.clear()  # before taking: whatever comes after this sets it again
            while not self._closed.is_set():
                # one reply at a time, so a flood waits in the bounded queue (and drops there), not here
                replies, changes = self._replies.drain(1), self._liveliness.drain()
                for payload, origin in replies:
                    self._dispatch(self._handle_reply, payload, keys.origin_from_attachment(origin))
                for sid, alive in changes:
                    self._dispatch(self._handle_liveliness, sid, alive)
                self._dispatch(self._expire)
                if not replies and not changes:
                    break

    @staticmethod
    def _dispatch(fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # keep the dispatcher alive whatever a reply holds
            log.exception("Zenoh dispatcher error")

    def _handle_reply(self, payload: bytes, origin: str | None) -> None:
        """``origin``: the server id the reply's attachment names (None: none)."""
        try:
            msg = decode(payload)
        except OccdiffError as exc:
            self.stats["undecodable_replies"] += 1
            log.warning("dropped an undecodable Zenoh reply: %s", exc.message)
            return
        rid = msg.request_id if isinstance(msg, PredictResponse | ErrorReply) else None
        with self._lock:
            asked = self._pending.get(rid) if rid is not None else None
        if asked is not None and origin != asked.server_id:
            # not from the server this request went to: dropped, the request keeps waiting for its own
            self.stats["foreign_replies"] += 1
            log.warning("dropped a reply to request %s from %s: it was sent to server %s", rid,
                        f"server {origin}" if origin else "a sender that names no server", asked.server_id)
            return
        p = self._finish(rid, expect=asked) if asked is not None else None
        if p is None:
            # a late reply after a timeout or a resend, or for another listener of this robot
            self.stats["unmatched_replies"] += 1
            return
        if isinstance(msg, PredictResponse):
            try:
                resp = check_response(p.request, msg)
            except ServerInternal as exc:
                fail_future(p.future, exc)
                return
            self.stats["replies"] += 1
            resolve_future(p.future, resp)
        elif isinstance(msg, ErrorReply):
            self.stats["error_replies"] += 1
            fail_future(p.future, msg.to_exception())
        else:
            fail_future(p.future, ServerInternal(f"server {p.server_id} answered with a {type(msg).__name__}"))

    def _handle_liveliness(self, sid: str, alive: bool) -> None:
        with self._live_changed:
            changed = (sid not in self._live) if alive else (sid in self._live)
            if alive:
                self._live.add(sid)
            else:
                self._live.discard(sid)
            self._live_changed.notify_all()
            lost = [] if alive else [p for p in self._pending.values() if p.server_id == sid]
            listeners = list(self._listeners)
        if not changed:
            return
        log.info("occdiff server %s %s", sid, "is live" if alive else "went away")
        for p in lost:
            if self._finish(p.request.request_id, expect=p) is not None:
                self.stats["lost_with_server"] += 1
                fail_future(p.future, TransportError(
                    f"server {sid} went away with request {p.request.request_id} in flight"))
        if not alive:
            self._sends.put(("forget", sid))  # its publishers, on the thread that owns them
        for fn in listeners:
            try:
                fn(sid, alive)
            except Exception:
                log.exception("liveliness listener failed")

    def _expire(self) -> None:
        now = time.monotonic()
        expired: list[_Pending] = []
        with self._lock:
            while self._heap and self._heap[0][0] <= now:
                _, _, rid = heapq.heappop(self._heap)
                p = self._pending.get(rid)
                if p is not None and p.deadline <= now:
                    expired.append(p)
        for p in expired:
            if self._finish(p.request.request_id, expect=p) is not None:
                self.stats["timeouts"] += 1
                fail_future(p.future, DeadlineExceeded(
                    f"no Zenoh reply from server {p.server_id} for request {p.request.request_id} "
                    f"within {p.budget_s:.3g} s"))

    # ------------------------------------------------------------------------------------ describe

    def model_info(self, *, timeout_s: float = 5.0, server_id: str | None = None) -> ModelInfo:
        """The model description of ``server_id`` (None: any live server), by a Zenoh query on
        :func:`~occdiff.shared.keys.model_key`. Blocks up to ``timeout_s``."""
        end = time.monotonic() + timeout_s
        live = self.wait_for_servers(1, timeout_s=timeout_s) if server_id is None else self.live_servers()
        session = self._session
        if session is None or not live:
            raise NoServerAvailable(f"no occdiff server is live on Zenoh via {self.endpoints}")
        targets = [server_id] if server_id is not None else sorted(live, key=lambda s: self.outstanding().get(s, 0))
        for sid in targets:
            left = end - time.monotonic()
            if left <= 0:
                break
            try:
                replies = session.get(keys.model_key(sid), timeout=left)
                for reply in replies:
                    if reply.ok is None:
                        continue
                    try:
                        d = json.loads(reply.ok.payload.to_bytes())
                    except ValueError:
                        raise ServerInternal(f"server {sid} sent a model description that is not JSON") from None
                    return ModelInfo.from_dict(d)
            except zenoh.ZError as exc:
                raise TransportError(f"model query to {sid} failed: {exc}") from None
        raise NoServerAvailable(f"no live server answered a model query on {keys.PREFIX}/servers/<id>/{keys.MODEL_SUFFIX} "
                                f"within {timeout_s:g} s")

    # ------------------------------------------------------------------------------------ close

    def close(self) -> None:
        """Fail what is in flight, stop the threads and close the session. Idempotent."""
        with self._lock:
            if self._closed.is_set():
                return
            self._closed.set()
            self._live_changed.notify_all()
            pending = list(self._pending.values())
            self._pending.clear()
            self._outstanding.clear()
            session, self._session = self._session, None
        for p in pending:
            fail_future(p.future, TransportError("Zenoh predictor was closed"))
        self._replies.close()
        self._liveliness.close()
        self._wake.set()
        self._sends.put(_STOP)
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=5.0)
        if session is not None:
            try:
                session.close()  # type: ignore[no-untyped-call]
            except zenoh.ZError as exc:
                log.debug("closing the Zenoh session: %s", exc)

