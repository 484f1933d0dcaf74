"""The HTTP predictor: msgpack bodies over httpx (``POST /v1/predict``, ``GET /v1/model``).

Requests run on a small thread pool so :meth:`HttpPredictor.submit` returns at once; httpx's
connection pool keeps connections alive between them. Every failure becomes an error of the tree
at this edge: an :class:`~occdiff.shared.protocol.ErrorReply` body back into its own class, bare
HTTP statuses into the class of that status, httpx's errors into
:class:`~occdiff.shared.errors.TransportError` or :class:`~occdiff.shared.errors.DeadlineExceeded`.
"""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import httpx

from occdiff.shared.errors import (
    ConfigError,
    DeadlineExceeded,
    MessageTooLarge,
    OccdiffError,
    Overloaded,
    ProtocolError,
    ServerInternal,
    ServiceError,
    ShuttingDown,
    TransportError,
    Unauthorized,
)
from occdiff.shared.protocol import CONTENT_TYPE, ErrorReply, PredictRequest, PredictResponse, decode, encode

from .base import ClosesOnExit, ModelInfo, check_response, fail_future, resolve_future, to_tree

__all__ = ["HttpPredictor", "error_from_http"]

_STATUS_ERRORS: dict[int, type[OccdiffError]] = {
    400: ProtocolError,
    401: Unauthorized,
    403: Unauthorized,
    413: MessageTooLarge,
    422: ProtocolError,
    500: ServerInternal,
    503: Overloaded,
    504: DeadlineExceeded,
}


def _retry_after(headers: httpx.Headers) -> float:
    try:
        return max(0.0, float(headers.get("retry-after", "1")))
    except ValueError:  # an HTTP-date form: not worth parsing for a hint
        return 1.0


def error_from_http(status: int, headers: httpx.Headers, body: bytes) -> OccdiffError:
    """The error of the tree for a non-2xx answer: the server's ErrorReply when the body carries one
    (msgpack or JSON), else the class of the status."""
    ctype = headers.get("content-type", "")
    reply: ErrorReply | None = None
    if CONTENT_TYPE in ctype:
        try:
            msg = decode(body)
        except OccdiffError:
            msg = None
        reply = msg if isinstance(msg, ErrorReply) else None
    elif "json" in ctype:
        try:
            d = json.loads(body)
        except ValueError:
            d = None
        if isinstance(d, dict):
            d = d.get("error", d) if isinstance(d.get("error"), dict) else d
            if isinstance(d.get("code"), str) and isinstance(d.get("message"), str):
                reply = ErrorReply(code=d["code"], message=d["message"],
                                   field=d.get("field") if isinstance(d.get("field"), str) else None)
    if reply is not None:
        exc = reply.to_exception()
        if isinstance(exc, Overloaded) and reply.retry_after_s is None:
            exc.retry_after_s = _retry_after(headers)
        if type(exc) is OccdiffError:  # a code this side does not know: fall back on the status
            cls = _STATUS_ERRORS.get(status, ServiceError if status >= 500 else ProtocolError)
            exc = cls(f"{reply.code}: {reply.message}", field=reply.field)
        return exc
    text = body[:300].decode("utf-8", "replace").strip()
    detail = f"HTTP {status}" + (f": {text}" if text else "")
    if status == 503:
        # a 503 without an ErrorReply: a draining server says so in the text, a full queue otherwise
        if "shutting" in text.lower() or "drain" in text.lower():
            return ShuttingDown(detail)
        return Overloaded(detail, retry_after_s=_retry_after(headers))
    cls = _STATUS_ERRORS.get(status)
    if cls is None:
        cls = ServiceError if status >= 500 else ProtocolError
    return cls(detail)


class HttpPredictor(ClosesOnExit):
    """Predictions over HTTP from one server.

    Args:
        url: the server's base URL, e.g. ``http://127.0.0.1:8000``.
        token: bearer token sent as ``Authorization: Bearer ...`` (the server's ``OCCDIFF_API_TOKEN``).
        timeout_s: default wait for one request, seconds, when :meth:`submit` names none.
        connect_timeout_s: the most a TCP connect may take, seconds.
        max_in_flight: requests sent at once (thread-pool and connection-pool size); more wait
            in the pool's queue, never in the caller.
        transport: an httpx transport (``httpx.MockTransport`` in unit tests); None: real sockets.
    """

    name = "http"

    def __init__(self, url: str, *, token: str | None = None, timeout_s: float = 30.0,
                 connect_timeout_s: float = 2.0, max_in_flight: int = 8,
                 transport: httpx.BaseTransport | None = None) -> None:
        if not isinstance(url, str) or not url.startswith(("http://", "https://")):
            raise ConfigError(f"url must start with http:// or https://, got {url!r}")
        if not timeout_s > 0 or not connect_timeout_s > 0:
            raise ConfigError(f"timeouts must be > 0 s, got {timeout_s!r} and {connect_timeout_s!r}")
        if not isinstance(max_in_flight, int) or max_in_flight < 1:
            raise ConfigError(f"max_in_flight must be an int >= 1, got {max_in_flight!r}")
        self.url = url.rstrip("/")
        self.timeout_s = float(timeout_s)
        self.connect_timeout_s = float(connect_timeout_s)
        headers = {"accept": CONTENT_TYPE, "user-agent": "occdiff-client"}
        if token:
            headers["authorization"] = f"Bearer {token}"
        self._client = httpx.Client(
            base_url=self.url, headers=headers, transport=transport, trust_env=False,
            timeout=httpx.Timeout(self.timeout_s, connect=self.connect_timeout_s),
            limits=httpx.Limits(max_connections=max_in_flight, max_keepalive_connections=max_in_flight),
        )
        self._pool = ThreadPoolExecutor(max_workers=max_in_flight, thread_name_prefix="occdiff-http")
        self._lock = threading.Lock()
        self._closed = False
        self._in_flight: set[Future[PredictResponse]] = set()

    def __repr__(self) -> str:
        return f"HttpPredictor({self.url!r})"

    # ------------------------------------------------------------------------------------ predict

    def submit(self, request: PredictRequest, *, timeout_s: float | None = None) -> Future[PredictResponse]:
        """Send ``request`` in the background; see :class:`~occdiff.client.transports.base.Predictor`.

        ``timeout_s`` counts from now and includes the time the request waits for a free
        connection; past it the future fails with :class:`~occdiff.shared.errors.DeadlineExceeded`.
        """
        budget = self.timeout_s if timeout_s is None else float(timeout_s)
        deadline = time.monotonic() + budget
        out: Future[PredictResponse] = Future()
        out.set_running_or_notify_cancel()
        with self._lock:
            if self._closed:
                fail_future(out, TransportError(f"HTTP predictor for {self.url} is closed"))
                return out
            self._in_flight.add(out)
            try:
                self._pool.submit(self._run, request, deadline, out)
            except RuntimeError:  # the pool shut down between the check and here
                self._in_flight.discard(out)
                fail_future(out, TransportError(f"HTTP predictor for {self.url} is closed"))
        return out

    def _run(self, request: PredictRequest, deadline: float, out: Future[PredictResponse]) -> None:
        try:
            resp = self.predict(request, deadline=deadline)
        except BaseException as exc:  # noqa: BLE001 - every failure ends the future, never the pool
            fail_future(out, to_tree(exc))
        else:
            resolve_future(out, resp)
        finally:
            with self._lock:
                self._in_flight.discard(out)

    def predict(self, request: PredictRequest, *, deadline: float | None = None) -> PredictResponse:
        """Blocking form of :meth:`submit`: one ``POST /v1/predict``. ``deadline`` is a
        :func:`time.monotonic` instant (None: the default timeout from now)."""
        now = time.monotonic()
        remaining = (deadline - now) if deadline is not None else self.timeout_s
        if remaining <= 0:
            raise DeadlineExceeded(f"request {request.request_id} ran out of time before it was sent to {self.url}")
        request = request.within(remaining)  # the server drops it (never computed) once this side stops waiting
        body = encode(request)
        data = self._exchange("POST", "/v1/predict", remaining, content=body,
                              headers={"content-type": CONTENT_TYPE}, what=f"request {request.request_id}")
        try:
            msg = decode(data, expect=PredictResponse)
        except ProtocolError as exc:
            raise ServerInternal(f"{self.url} sent an undecodable response: {exc.message}", field=exc.field) from None
        assert isinstance(msg, PredictResponse)
        return check_response(request, msg)

    # ------------------------------------------------------------------------------------ describe

    def model_info(self, *, timeout_s: float = 5.0) -> ModelInfo:
        """``GET /v1/model``, parsed (blocks up to ``timeout_s``)."""
        data = self._exchange("GET", "/v1/model", timeout_s, headers={"accept": "application/json"},
                              what="model description")
        try:
            d = json.loads(data)
        except ValueError:
            raise ServerInternal(f"{self.url}/v1/model did not send JSON") from None
        return ModelInfo.from_dict(d)

    def ready(self, *, timeout_s: float = 2.0) -> bool:
        """Whether ``GET /readyz`` answers 200 (False on any error)."""
        try:
            self._exchange("GET", "/readyz", timeout_s, what="readiness")
        except OccdiffError:
            return False
        return True

    def _exchange(self, method: str, path: str, timeout_s: float, *, what: str, **kw: Any) -> bytes:
        timeout = httpx.Timeout(timeout_s, connect=min(self.connect_timeout_s, timeout_s))
        try:
            resp = self._client.request(method, path, timeout=timeout, **kw)
        except httpx.TimeoutException:
            raise DeadlineExceeded(f"{what}: no answer from {self.url} within {timeout_s:.3g} s") from None
        except (httpx.HTTPError, OSError) as exc:
            if self._closed:
                raise TransportError(f"HTTP predictor for {self.url} was closed") from None
            raise TransportError(f"{what}: cannot reach {self.url}: {type(exc).__name__}: {exc}") from None
        except RuntimeError as exc:  # httpx: "Cannot send a request, as the client has been closed"
            raise TransportError(f"{what}: {self.url}: {exc}") from None
        if resp.status_code != 200:
            raise error_from_http(resp.status_code, resp.headers, resp.content)
        return resp.content

    # ------------------------------------------------------------------------------------ close

    def close(self) -> None:
        """Fail what is in flight, stop the pool and close connections. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            pending = list(self._in_flight)
        for fut in pending:
            fail_future(fut, TransportError(f"HTTP predictor for {self.url} was closed"))
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._client.close()

