"""Prometheus metrics of one server, in their own registry (so tests can build many servers in one process).

- ``occdiff_requests_total{transport, outcome}``: every answered request; outcome ``ok``, ``bad_request``
  (any 4xx of the protocol), or the service error's code (``overloaded``, ``deadline_exceeded``, ...).
- ``occdiff_request_seconds{transport}``: receipt to answer.
- ``occdiff_queue_depth`` / ``occdiff_queue_samples``: requests / samples waiting.
- ``occdiff_running_requests``: requests in the batch being computed.
- ``occdiff_batch_samples`` / ``occdiff_batch_requests``: per engine batch.
- ``occdiff_queue_seconds`` (per computed request) and ``occdiff_compute_seconds`` (per batch).
- ``occdiff_samples_total`` (rate() gives samples/s) and ``occdiff_samples_per_second`` (moving average).
- ``occdiff_dropped_total{reason}``: requests answered without computing (deadline, eviction, shutdown).
- ``occdiff_zenoh_handoff_dropped_total{queue}``: what a Zenoh callback handed off and a full hand-off queue
  dropped, oldest first (``requests``, ``model_queries``): never answered, the sender's deadline ends it.
"""

from __future__ import annotations

import threading
import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from occdiff.server.batcher import BatchObserver, BatchReport
from occdiff.shared.errors import OccdiffError, ProtocolError, ServiceError

__all__ = ["ServerMetrics", "outcome_of"]

_SECONDS = (0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
_SIZES = (1, 2, 4, 8, 12, 16, 24, 32, 64)


def outcome_of(exc: BaseException | None) -> str:
    """The ``outcome`` label of an answer: ``ok``, ``bad_request`` or a service error's code."""
    if exc is None:
        return "ok"
    if isinstance(exc, ServiceError):
        return str(exc.code)
    if isinstance(exc, ProtocolError | OccdiffError):
        return "bad_request"
    return "internal"


class ServerMetrics(BatchObserver):
    """The server's metrics; also the batcher's observer."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        self.requests = Counter("occdiff_requests", "Answered requests by transport and outcome",
                                ["transport", "outcome"], registry=r)
        self.request_seconds = Histogram("occdiff_request_seconds", "Receipt to answer, seconds",
                                         ["transport"], buckets=_SECONDS, registry=r)
        self.queue_depth = Gauge("occdiff_queue_depth", "Requests waiting in the batcher", registry=r)
        self.queue_samples = Gauge("occdiff_queue_samples", "Samples waiting in the batcher", registry=r)
        self.batch_samples = Histogram("occdiff_batch_samples", "Samples per engine batch", buckets=_SIZES,
                                       registry=r)
        self.batch_requests = Histogram("occdiff_batch_requests", "Requests per engine batch", buckets=_SIZES,
                                        registry=r)
        self.queue_seconds = Histogram("occdiff_queue_seconds", "Receipt to batch start per computed request",
                                       buckets=_SECONDS, registry=r)
        self.compute_seconds = Histogram("occdiff_compute_seconds", "Engine time per batch", buckets=_SECONDS,
                                         registry=r)
        self.running = Gauge("occdiff_running_requests", "Requests in the engine batch being computed", registry=r)
        self.samples = Counter("occdiff_samples", "Samples computed", registry=r)
        self.samples_per_second = Gauge("occdiff_samples_per_second",
                                        "Samples per second over recent batches (moving average)", registry=r)
        self.dropped = Counter("occdiff_dropped", "Requests answered without computing", ["reason"], registry=r)
        self.handoff_dropped = Counter("occdiff_zenoh_handoff_dropped",
                                       "Zenoh callback hand-offs dropped (oldest first) from a full queue", ["queue"],
                                       registry=r)
        self._lock = threading.Lock()
        self._window: list[tuple[float, float, int]] = []  # (start, end, samples) of recent batches

    # ------------------------------------------------------------------ front-ends

    def observe_request(self, transport: str, exc: BaseException | None, seconds: float) -> None:
        self.requests.labels(transport=transport, outcome=outcome_of(exc)).inc()
        self.request_seconds.labels(transport=transport).observe(max(0.0, seconds))

    def render(self) -> bytes:
        """The Prometheus text exposition."""
        return generate_latest(self.registry)

    # ------------------------------------------------------------------ batcher observer

    def on_batch_start(self, requests: int, samples: int) -> None:
        self.running.set(requests)

    def on_batch(self, report: BatchReport) -> None:
        self.running.set(0)
        self.batch_samples.observe(report.samples)
        self.batch_requests.observe(report.requests)
        self.compute_seconds.observe(report.compute_s)
        for q in report.queued_s:
            self.queue_seconds.observe(max(0.0, q))
        if report.failed:
            return
        self.samples.inc(report.samples)
        now = time.monotonic()
        with self._lock:
            # entries are (batch start, batch end, samples); keep batches that *ended* in the last 30 s so
            # the batch just finished is always in the window, however long it ran
            self._window.append((now - report.compute_s, now, report.samples))
            self._window = [w for w in self._window if now - w[1] <= 30.0][-64:]
            span = now - min(w[0] for w in self._window)
            total = sum(w[2] for w in self._window)
        if span > 0:
            self.samples_per_second.set(total / span)

    def on_queue(self, requests: int, samples: int) -> None:
        self.queue_depth.set(requests)
        self.queue_samples.set(samples)

    def on_dropped(self, reason: str, count: int) -> None:
        self.dropped.labels(reason=reason).inc(count)
