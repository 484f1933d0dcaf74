"""The prediction client a robot uses: Zenoh first, HTTP as the fallback, never blocking.

:meth:`PredictionClient.submit` returns a :class:`~concurrent.futures.Future` at once; finished
requests also wait in a queue for :meth:`PredictionClient.poll` and may call a callback, so a map
loop can pick results up between scans. A request goes through attempts until one succeeds, its
deadline passes or ``max_attempts`` sends were made:

1. **Route.** A live Zenoh server not yet tried for this request and not suspended, picked by
   ``strategy`` (``"least_outstanding"``: fewest requests of this client in flight, ties in
   turn; ``"round_robin"``); otherwise an HTTP server that is not marked down. With nothing
   available the request waits (backing off) for a server to appear, until its deadline.
2. **Send** with an attempt budget (``attempt_timeout_s``, or half of what is left when another
   route exists, else all of it); the server is told the same budget and drops the request
   unanswered past it.
3. **On failure** that another route may fix (:func:`~occdiff.client.transports.base.is_retryable`):
   a Zenoh server that did not answer in time is *suspended* for ``suspend_s`` (requests go to
   HTTP meanwhile) until its liveliness token comes back or the time passes; an HTTP server that
   cannot be reached is marked down for ``suspend_s``; a request lost with a server that died is
   sent again elsewhere (nothing lost). A shed request (:class:`~occdiff.shared.errors.Overloaded`)
   is only re-sent to another server of the same transport, so shedding is not undone by
   sending the same work to the same machine by HTTP.

Every request ends, exactly once, with a :class:`PredictionResult`; the future's exception and
``PredictionResult.error`` are always errors of the tree, never foreign ones.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy.typing as npt

from occdiff.shared import keys
from occdiff.shared.cube import CubeGeometry
from occdiff.shared.errors import (
    ConfigError,
    DeadlineExceeded,
    NoServerAvailable,
    OccdiffError,
    Overloaded,
    TransportError,
)
from occdiff.shared.protocol import PredictRequest, PredictResponse, Sampler

from .base import ClosesOnExit, ModelInfo, Predictor, fail_future, is_retryable, resolve_future, to_tree

__all__ = ["ClientConfig", "PredictionClient", "PredictionResult", "choose_server"]

log = logging.getLogger(__name__)

Strategy = Literal["least_outstanding", "round_robin"]


@dataclass(frozen=True)
class ClientConfig:
    """How a :class:`PredictionClient` routes, waits and retries. Built once at the entry point.

    Attributes:
        robot_id: this robot's id (``[A-Za-z0-9_.-]``, at most 128 characters); replies come on
            ``occdiff/v1/predictions/{robot_id}``.
        zenoh: Zenoh router locators, e.g. ``("tcp/127.0.0.1:7447",)``; empty: no Zenoh.
        http: base URLs of HTTP servers, e.g. ``("http://127.0.0.1:8000",)``; empty: no fallback.
        token: bearer token for HTTP.
        deadline_s: default budget of one request from submit to result, seconds.
        attempt_timeout_s: budget of one attempt, seconds; None: half of what is left when
            another route exists, else all of it.
        max_attempts: most sends of one request (the first one included).
        strategy: how to pick among live Zenoh servers (and among HTTP servers).
        suspend_s: how long a Zenoh server that missed a deadline, or an unreachable HTTP
            server, is passed over, seconds.
        backoff_s: ``(first, max)`` wait between looks for a server while none is available.
        max_results: finished results kept for :meth:`PredictionClient.poll` (oldest dropped).
        http_max_in_flight: HTTP requests sent at once per server.
        zenoh_config: a Zenoh JSON5 file loaded under the endpoints (TLS certificates for
            ``tls/`` endpoints, see docs/deployment.md); None: plain defaults.
    """

    robot_id: str
    zenoh: tuple[str, ...] = ()
    http: tuple[str, ...] = ()
    token: str | None = None
    deadline_s: float = 10.0
    attempt_timeout_s: float | None = None
    max_attempts: int = 3
    strategy: Strategy = "least_outstanding"
    suspend_s: float = 2.0
    backoff_s: tuple[float, float] = (0.05, 0.5)
    max_results: int = 1024
    http_max_in_flight: int = 8
    zenoh_config: str | None = None

    def __post_init__(self) -> None:
        try:
            keys.validate_id(self.robot_id, "robot_id")
        except ValueError as exc:
            raise ConfigError(str(exc), field="robot_id") from None
        for name in ("zenoh", "http"):
            v = getattr(self, name)
            if isinstance(v, str):
                object.__setattr__(self, name, (v,))
            elif not isinstance(v, tuple):
                object.__setattr__(self, name, tuple(v))
        if not self.zenoh and not self.http:
            raise ConfigError("ClientConfig needs at least one Zenoh endpoint or HTTP URL")
        if not self.deadline_s > 0:
            raise ConfigError(f"deadline_s must be > 0 s, got {self.deadline_s!r}")
        if self.attempt_timeout_s is not None and not self.attempt_timeout_s > 0:
            raise ConfigError(f"attempt_timeout_s must be > 0 s or None, got {self.attempt_timeout_s!r}")
        if not isinstance(self.max_attempts, int) or self.max_attempts < 1:
            raise ConfigError(f"max_attempts must be an int >= 1, got {self.max_attempts!r}")
        if self.strategy not in ("least_outstanding", "round_robin"):
            raise ConfigError(f"strategy must be 'least_outstanding' or 'round_robin', got {self.strategy!r}")
        if not self.suspend_s >= 0:
            raise ConfigError(f"suspend_s must be >= 0 s, got {self.suspend_s!r}")
        if not 0 < self.backoff_s[0] <= self.backoff_s[1]:
            raise ConfigError(f"backoff_s must be (first, max) with 0 < first <= max, got {self.backoff_s!r}")
        if self.max_results < 0:
            raise ConfigError(f"max_results must be >= 0, got {self.max_results!r}")


@dataclass
class PredictionResult:
    """How one request ended.

    Attributes:
        request: what was sent (``request_id`` identifies it).
        response: the prediction, or None when it failed.
        error: why it failed (an error of :mod:`occdiff.shared.errors`), or None.
        transport: ``"zenoh"`` or ``"http"`` of the last attempt (None when none was sent).
        server: the Zenoh server id or HTTP URL of the last attempt.
        attempts: sends made.
        latency_s: seconds from submit to the end.
        tag: whatever the caller passed to :meth:`PredictionClient.submit`.
    """

    request: PredictRequest
    response: PredictResponse | None
    error: OccdiffError | None
    transport: str | None
    server: str | None
    attempts: int
    latency_s: float
    tag: Any = None

    @property
    def ok(self) -> bool:
        return self.response is not None

    @property
    def request_id(self) -> str:
        return str(self.request.request_id)


def choose_server(candidates: Sequence[str], outstanding: dict[str, int], turn: int,
                  strategy: Strategy = "least_outstanding") -> str | None:
    """Pick one of ``candidates`` (sorted ids): the one with the fewest requests in flight, ties
    broken in turn by ``turn``; or simply in turn. None when there is no candidate."""
    if not candidates:
        return None
    ordered = sorted(candidates)
    start = turn % len(ordered)
    rotated = ordered[start:] + ordered[:start]
    if strategy == "round_robin":
        return rotated[0]
    return min(rotated, key=lambda s: outstanding.get(s, 0))  # min keeps the first of equals


@dataclass(eq=False)
class _Request:
    request: PredictRequest
    future: Future[PredictResponse]
    submitted: float
    deadline: float
    callback: Callable[[PredictionResult], None] | None
    tag: Any
    attempts: int = 0
    tried: set[str] = field(default_factory=set)
    last_error: OccdiffError | None = None
    transport: str | None = None
    server: str | None = None
    waits: int = 0


_STOP = object()


class PredictionClient(ClosesOnExit):
    """A robot's way to ask for predictions: see the module docstring for routing and retries.

    Args:
        config: routing, deadlines and retries.
        zenoh: a Zenoh predictor to use instead of opening one from ``config.zenoh``.
        http: HTTP predictors to use instead of building them from ``config.http``.

    The client owns the predictors it builds and closes them on :meth:`close`; it closes given
    ones too (it is their only user).
    """

    def __init__(self, config: ClientConfig, *, zenoh: Any | None = None,
                 http: Sequence[Predictor] | None = None) -> None:
        self.config = config
        if zenoh is None and config.zenoh:
            from .zenoh import ZenohPredictor, zenoh_config  # only robots that use Zenoh load it

            zenoh = ZenohPredictor(list(config.zenoh), timeout_s=config.deadline_s,
                                   config=zenoh_config(list(config.zenoh), config_file=config.zenoh_config))
        self._zenoh = zenoh
        if http is None:
            from .http import HttpPredictor

            http = [HttpPredictor(u, token=config.token, timeout_s=config.deadline_s,
                                  max_in_flight=config.http_max_in_flight) for u in config.http]
        self._http: dict[str, Predictor] = {getattr(p, "url", f"http{i}"): p for i, p in enumerate(http)}
        self._lock = threading.Lock()
        self._ids = itertools.count()
        self._turn = itertools.count()
        self._outstanding: Counter[str] = Counter()  # "zenoh:<id>" / "http:<url>" -> in flight
        self._suspended: dict[str, float] = {}  # same keys -> monotonic time it ends
        self._active: dict[int, _Request] = {}
        self._results: deque[PredictionResult] = deque()
        self._timers: list[tuple[float, int, _Request]] = []
        self._events: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._closed = False
        self._model: ModelInfo | None = None
        self._stats: Counter[str] = Counter()
        if self._zenoh is not None and hasattr(self._zenoh, "add_listener"):
            self._zenoh.add_listener(self._on_liveliness)
        self._worker = threading.Thread(target=self._work_loop, name="occdiff-client", daemon=True)
        self._worker.start()

    # ------------------------------------------------------------------------------------ model

    def model_info(self, *, timeout_s: float = 5.0, refresh: bool = False) -> ModelInfo:
        """The server's model description (cached after the first success): over HTTP when an
        HTTP server answers, else by a Zenoh query. Blocks up to about ``timeout_s``."""
        if self._model is not None and not refresh:
            return self._model
        errors: list[str] = []
        end = time.monotonic() + timeout_s
        for url, p in self._http.items():
            try:
                self._model = p.model_info(timeout_s=max(0.1, min(2.0, end - time.monotonic())))
                return self._model
            except OccdiffError as exc:
                errors.append(f"{url}: {exc.message}")
        if self._zenoh is not None:
            try:
                self._model = self._zenoh.model_info(timeout_s=max(0.1, end - time.monotonic()))
                return self._model
            except OccdiffError as exc:
                errors.append(f"zenoh: {exc.message}")
        raise NoServerAvailable("no server described its model: " + "; ".join(errors))

    @property
    def geometry(self) -> CubeGeometry:
        """The cube the server's model wants (from :meth:`model_info`)."""
        return self.model_info().geometry

    @property
    def stats(self) -> Counter[str]:
        """What happened so far (a copy): routing, fallbacks, retries, ``results_dropped``, and the Zenoh
        predictor's hand-off drops as ``zenoh_dropped_replies`` / ``zenoh_dropped_liveliness`` once any."""
        with self._lock:
            out = Counter(self._stats)
        dropped = getattr(self._zenoh, "dropped", None)
        if callable(dropped):
            out.update({f"zenoh_dropped_{k}": v for k, v in dropped().items() if v})
        return out

    def live_servers(self) -> set[str]:
        """Zenoh servers currently live."""
        return self._zenoh.live_servers() if self._zenoh is not None else set()

    # ------------------------------------------------------------------------------------ submit

    def new_request_id(self) -> str:
        return f"{self.config.robot_id}-{next(self._ids)}"

    def submit_cube(self, cube: npt.ArrayLike, origin: tuple[int, int, int], *,
                    geometry: CubeGeometry | None = None, n_samples: int = 1, steps: int | None = None,
                    sampler: Sampler | None = None, seed: int | None = None,
                    deadline_s: float | None = None, callback: Callable[[PredictionResult], None] | None = None,
                    tag: Any = None, probability: bool = False) -> Future[PredictResponse]:
        """Ask for a prediction of the ternary ``cube`` (``[z, x, y]`` uint8 of the server's
        geometry) whose min corner is the lattice index ``origin`` ``(ix, iy, iz)``.

        ``geometry`` defaults to the server's (fetched once, blocking, on the first call).
        ``probability``: also ask for the per-voxel probability cube (ask only a server whose
        :meth:`model_info` says ``probability``; one that cannot answers ``bad_value``).
        Bad input raises a :class:`~occdiff.shared.errors.GeometryError` or
        :class:`~occdiff.shared.errors.ProtocolError` here; everything after is in the future."""
        geo = geometry if geometry is not None else self.geometry
        req = PredictRequest.from_cube(cube, request_id=self.new_request_id(), robot_id=self.config.robot_id,
                                       geometry=geo, origin=(int(origin[0]), int(origin[1]), int(origin[2])),
                                       n_samples=n_samples,
                                       steps=steps, sampler=sampler, seed=seed, probability=probability)
        return self.submit(req, deadline_s=deadline_s, callback=callback, tag=tag)

    def submit(self, request: PredictRequest, *, deadline_s: float | None = None,
               callback: Callable[[PredictionResult], None] | None = None,
               tag: Any = None) -> Future[PredictResponse]:
        """Send ``request`` without blocking. The future ends with the response or an error of
        the tree; the same outcome goes to ``callback`` (called from the client's thread: keep
        it short) and to :meth:`poll`. ``deadline_s``: budget from now, seconds (default
        ``config.deadline_s``)."""
        budget = self.config.deadline_s if deadline_s is None else float(deadline_s)
        now = time.monotonic()
        fut: Future[PredictResponse] = Future()
        fut.set_running_or_notify_cancel()
        st = _Request(request, fut, now, now + budget, callback, tag)
        with self._lock:
            if self._closed:
                closed = True
            else:
                closed = False
                self._active[id(st)] = st
        self._count("submitted")
        if closed:
            self._end(st, error=TransportError("prediction client is closed"), track=False)
            return fut
        self._attempt(st)
        return fut

    def poll(self, max_results: int | None = None) -> list[PredictionResult]:
        """Finished requests since the last poll, oldest first (never blocks)."""
        out: list[PredictionResult] = []
        with self._lock:
            while self._results and (max_results is None or len(out) < max_results):
                out.append(self._results.popleft())
        return out

    def in_flight(self) -> int:
        """Requests submitted and not finished yet."""
        with self._lock:
            return len(self._active)

    # ------------------------------------------------------------------------------------ routing

    def _route(self, st: _Request) -> tuple[str, str, Any] | None:
        """(transport, server, predictor) for the next attempt, or None when nothing is available."""
        now = time.monotonic()
        last_shed = isinstance(st.last_error, Overloaded)
        with self._lock:
            for k, until in list(self._suspended.items()):
                if until <= now:
                    del self._suspended[k]
            suspended = set(self._suspended)
            outstanding = dict(self._outstanding)
        turn = next(self._turn)
        if self._zenoh is not None and not (last_shed and st.transport == "http"):
            live_all = self._zenoh.live_servers()
            live = [s for s in live_all if f"zenoh:{s}" not in suspended]
            if not live and not self._http:
                live = sorted(live_all)  # passing a slow server over only helps with somewhere else to go
            fresh = [s for s in live if f"zenoh:{s}" not in st.tried]
            zo = {s: outstanding.get(f"zenoh:{s}", 0) for s in live}
            pick = choose_server(fresh, zo, turn, self.config.strategy)
            if pick is None and not last_shed:
                pick = choose_server(live, zo, turn, self.config.strategy) if not self._http else None
            if pick is not None:
                return "zenoh", pick, self._zenoh
            if last_shed and st.transport == "zenoh":
                return None  # shed by every Zenoh server: do not push the same work through HTTP
        urls = [u for u in self._http if f"http:{u}" not in suspended]
        fresh = [u for u in urls if f"http:{u}" not in st.tried]
        ho = {u: outstanding.get(f"http:{u}", 0) for u in urls}
        pick = choose_server(fresh, ho, turn, self.config.strategy)
        if pick is None and not last_shed:
            pick = choose_server(urls, ho, turn, self.config.strategy)
        if pick is not None:
            return "http", pick, self._http[pick]
        return None

    def _attempt(self, st: _Request) -> None:
        now = time.monotonic()
        remaining = st.deadline - now
        if remaining <= 0:
            self._end(st, error=DeadlineExceeded(
                f"request {st.request.request_id} ran out of its deadline after {st.attempts} attempt(s)"
                + (f"; last error: {st.last_error.message}" if st.last_error else "")))
            return
        if st.attempts >= self.config.max_attempts:
            assert st.last_error is not None
            self._end(st, error=st.last_error)
            return
        route = self._route(st)
        if route is None:
            if isinstance(st.last_error, Overloaded):
                self._end(st, error=st.last_error)
                return
            # nothing live right now: look again shortly (a restarting server), until the deadline
            first, most = self.config.backoff_s
            wait = min(most, first * (2 ** min(st.waits, 16)), remaining)
            st.waits += 1
            if st.waits == 1:
                self._count("waited_for_server")
            if remaining - wait <= 0:
                self._end(st, error=NoServerAvailable(
                    f"no prediction server was available for request {st.request.request_id} within its "
                    f"deadline" + (f"; last error: {st.last_error.message}" if st.last_error else "")))
                return
            self._schedule(now + wait, st)
            return
        transport, server, predictor = route
        if transport == "zenoh":
            alternatives = bool(self._http) or len(predictor.live_servers()) > 1
        else:
            alternatives = len(self._http) > 1
        last = st.attempts + 1 >= self.config.max_attempts
        if self.config.attempt_timeout_s is not None:
            budget = min(remaining, self.config.attempt_timeout_s)
        else:
            budget = remaining / 2 if (alternatives and not last) else remaining
        key = f"{transport}:{server}"
        st.attempts += 1
        st.tried.add(key)
        st.transport, st.server = transport, server
        if st.attempts > 1:
            self._count("retries")
        if transport == "http" and self._zenoh is not None:
            self._count("http_fallbacks")
        self._count(f"sent_{transport}")
        with self._lock:
            self._outstanding[key] += 1
        try:
            if transport == "zenoh":
                fut = predictor.submit(st.request, timeout_s=budget, server_id=server)
            else:
                fut = predictor.submit(st.request, timeout_s=budget)
        except Exception as exc:  # a predictor must not raise, but the robot must never see it
            fut = Future()
            fail_future(fut, to_tree(exc))
        fut.add_done_callback(lambda f, st=st, key=key: self._events.put(("done", st, key, f)))

    def _on_attempt_done(self, st: _Request, key: str, fut: Future[PredictResponse]) -> None:
        with self._lock:
            self._outstanding[key] -= 1
            if self._outstanding[key] <= 0:
                del self._outstanding[key]
        exc = fut.exception()
        if exc is None:
            self._end(st, response=fut.result())
            return
        err = to_tree(exc)
        st.last_error = err
        self._count(f"attempt_error_{err.code}")
        if self._closed or not is_retryable(err):
            self._end(st, error=err)
            return
        if self.config.suspend_s > 0:
            timed_out = isinstance(err, DeadlineExceeded) and key.startswith("zenoh:")
            unreachable = isinstance(err, TransportError) and key.startswith("http:")
            if timed_out or unreachable:
                with self._lock:
                    self._suspended[key] = time.monotonic() + self.config.suspend_s
                log.info("passing over %s for %.1f s: %s", key, self.config.suspend_s, err.message)
        self._attempt(st)

    def _count(self, key: str) -> None:
        with self._lock:  # several threads count: caller, worker
            self._stats[key] += 1

    def _on_liveliness(self, server_id: str, alive: bool) -> None:
        # a server that (re)announces itself is worth trying again at once
        if alive:
            with self._lock:
                self._suspended.pop(f"zenoh:{server_id}", None)

    def _schedule(self, when: float, st: _Request) -> None:
        with self._lock:
            heapq.heappush(self._timers, (when, id(st), st))
        self._events.put(None)

    def _end(self, st: _Request, *, response: PredictResponse | None = None,
             error: OccdiffError | None = None, track: bool = True) -> None:
        with self._lock:
            if track and self._active.pop(id(st), None) is None:
                return  # ended already
        res = PredictionResult(st.request, response, error, st.transport, st.server, st.attempts,
                               time.monotonic() - st.submitted, st.tag)
        if response is not None:
            self._count("ok")
            resolve_future(st.future, response)
        else:
            assert error is not None
            self._count(f"failed_{error.code}")
            fail_future(st.future, error)
        if self.config.max_results:
            with self._lock:
                if len(self._results) >= self.config.max_results:
                    self._results.popleft()
                    self._stats["results_dropped"] += 1  # under the lock already
                self._results.append(res)
        if st.callback is not None:
            try:
                st.callback(res)
            except Exception:  # a user's callback must not stop the client
                log.exception("prediction callback failed for %s", st.request.request_id)

    def _work_loop(self) -> None:
        while True:
            with self._lock:
                wait = (self._timers[0][0] - time.monotonic()) if self._timers else None
            try:
                ev = self._events.get(timeout=None if wait is None else max(0.0, wait))
            except queue.Empty:
                ev = None
            if ev is _STOP:
                return
            try:
                if ev is not None:
                    self._on_attempt_done(ev[1], ev[2], ev[3])
                due: list[_Request] = []
                now = time.monotonic()
                with self._lock:
                    while self._timers and self._timers[0][0] <= now:
                        due.append(heapq.heappop(self._timers)[2])
                for st in due:
                    self._attempt(st)
            except Exception:  # never let the client's thread die
                log.exception("prediction client error")

    # ------------------------------------------------------------------------------------ close

    def close(self) -> None:
        """End every unfinished request with a :class:`~occdiff.shared.errors.TransportError`,
        then close the predictors. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            active = list(self._active.values())
            self._timers.clear()
        for st in active:
            self._end(st, error=TransportError(f"prediction client closed with request "
                                               f"{st.request.request_id} unfinished"))
        self._events.put(_STOP)
        if self._worker is not threading.current_thread():
            self._worker.join(timeout=5.0)
        if self._zenoh is not None:
            self._zenoh.close()
        for p in self._http.values():
            p.close()

