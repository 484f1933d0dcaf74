"""The request path shared by both front-ends: decode -> validate -> submit (batch, predict, unbatch) -> encode.

HTTP and Zenoh differ only in how bytes arrive and leave: both call :meth:`PredictionService.handle` with
the raw bytes and get a future of a :class:`Reply` (the encoded answer, success or error, and the error of
the tree when it failed). Nothing here raises for a bad request: every failure becomes an
:class:`~occdiff.shared.protocol.ErrorReply` with the precise message from the error tree.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from occdiff.server.batcher import Batcher, BatchResult
from occdiff.server.jobs import EngineProtocol, Job
from occdiff.server.metrics import ServerMetrics
from occdiff.shared.errors import (
    FieldValueError,
    GeometryError,
    OccdiffError,
    ServerInternal,
)
from occdiff.shared.protocol import (
    CONTENT_TYPE,
    MAX_MESSAGE_BYTES,
    MAX_SAMPLES,
    PROTOCOL_VERSION,
    PredictRequest,
    PredictResponse,
    Timings,
    decode,
    encode,
    error_reply_from_exception,
)

__all__ = ["DEFAULT_VALUE_ENCODING", "PredictionService", "Reply", "derive_seed"]

log = logging.getLogger(__name__)

DEFAULT_VALUE_ENCODING = {"occupied": 1.0, "free": -1.0}


@dataclass(frozen=True)
class Reply:
    """One answer ready to send: ``body`` is an encoded PredictResponse or ErrorReply."""

    body: bytes
    error: OccdiffError | None = None
    request_id: str | None = None
    robot_id: str | None = None
    response: PredictResponse | None = None

    @property
    def status(self) -> int:
        """The HTTP status of this answer."""
        return 200 if self.error is None else int(self.error.http_status)


def derive_seed(request_id: str) -> int:
    """A seed from a request id (a retry of the same id draws the same samples), in ``[0, 2**63)``."""
    return int.from_bytes(hashlib.blake2b(request_id.encode(), digest_size=8).digest(), "big") >> 1


class PredictionService:
    """Decode, validate against the engine, submit to the batcher, encode; counts every answer.

    ``ready`` turns True once the server has warmed the model up; :meth:`begin_drain` turns it False for good.
    """

    def __init__(self, engine: EngineProtocol, batcher: Batcher, *, metrics: ServerMetrics | None = None,
                 server_id: str = "occdiff", max_message_bytes: int = MAX_MESSAGE_BYTES,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.engine = engine
        self.batcher = batcher
        self.metrics = metrics if metrics is not None else ServerMetrics()
        self.server_id = server_id
        self.max_message_bytes = max_message_bytes
        # a request bigger than one engine batch is computed in several (the engine splits its rows), so
        # the limit is what the queue can hold, not the batch size
        self.max_samples = max(1, min(MAX_SAMPLES, max(int(engine.max_batch_samples),
                                                       int(batcher.policy.max_queue_samples))))
        self.default_sampler = "ddpm" if "ddpm" in engine.samplers else engine.samplers[0]
        self.probability = callable(getattr(engine, "run_with_probability", None))
        self._clock = clock
        self.ready = False
        self.not_ready_reason = "warming up"

    # ----------------------------------------------------------------------------------------- state

    def mark_ready(self) -> None:
        if not self.batcher.closing:
            self.ready = True
            self.not_ready_reason = ""

    def begin_drain(self) -> None:
        """Take no new work (answered ``shutting_down``); what is queued still completes."""
        self.ready = False
        self.not_ready_reason = "draining for shutdown"
        self.batcher.begin_drain()

    def model_info(self) -> dict[str, Any]:
        """The ``GET /v1/model`` description (JSON-safe)."""
        card = getattr(self.engine, "card", None)
        policy = self.batcher.policy
        return {
            "model_id": self.engine.model_id,
            "server_id": self.server_id,
            "geometry": self.engine.geometry.to_dict(),
            "value_encoding": dict(getattr(card, "value_encoding", None) or DEFAULT_VALUE_ENCODING),
            "threshold": float(getattr(card, "threshold", 0.0)),
            "model_type": getattr(card, "model_type", None),
            "preset": getattr(card, "preset", None),
            "prediction_type": getattr(card, "prediction_type", None),
            "training_ranges": dict(getattr(card, "training_ranges", None) or {}),
            # the card's calibration maps (occdiff.shared.calibration), without their fit record
            "calibration": {k: v for k, v in (getattr(card, "calibration", None) or {}).items() if k != "fit"},
            "samplers": list(self.engine.samplers),
            "default_sampler": self.default_sampler,
            "default_steps": int(self.engine.default_steps),
            "max_steps": int(self.engine.max_steps),
            "max_samples": self.max_samples,
            "max_batch_samples": policy.max_batch_samples,
            "max_queue_samples": policy.max_queue_samples,
            "max_wait_ms": policy.max_wait_s * 1000.0,
            "latency_budget_s": policy.latency_budget_s,
            "latency_budget_batches": policy.latency_budget_batches,
            # how the engine runs its U-Net; None for an engine that does not say (test fakes)
            "precision": getattr(getattr(self.engine, "settings", None), "precision", None),
            "max_message_bytes": self.max_message_bytes,
            "protocol_version": PROTOCOL_VERSION,
            "content_type": CONTENT_TYPE,
            # a request may ask for the per-voxel probability of occupancy (PredictRequest.probability)
            "probability": self.probability,
        }

    # ----------------------------------------------------------------------------------------- steps

    def decode_request(self, data: bytes) -> PredictRequest:
        msg = decode(data, max_bytes=self.max_message_bytes, expect=PredictRequest)
        assert isinstance(msg, PredictRequest)
        return msg

    def validate(self, req: PredictRequest) -> None:
        """What the served model can do: its geometry, steps, samplers and samples per request."""
        geo = self.engine.geometry
        if req.geometry != geo:
            raise GeometryError(
                f"this server's model takes cubes of shape {list(geo.shape)} (z, x, y), voxel {geo.voxel_size:g} m, "
                f"z_below {geo.z_below:g} m (see GET /v1/model); the request has shape {list(req.geometry.shape)}, "
                f"voxel {req.geometry.voxel_size:g} m, z_below {req.geometry.z_below:g} m", field="geometry")
        if req.steps is not None and req.steps > self.engine.max_steps:
            raise FieldValueError(f"field 'steps' = {req.steps} exceeds this model's maximum of "
                                  f"{self.engine.max_steps}", field="steps")
        if req.sampler is not None and req.sampler not in self.engine.samplers:
            raise FieldValueError(f"field 'sampler' = {req.sampler!r} is not served by this model; it serves "
                                  f"{list(self.engine.samplers)}", field="sampler")
        if req.n_samples > self.max_samples:
            raise FieldValueError(f"field 'n_samples' = {req.n_samples} exceeds this server's maximum of "
                                  f"{self.max_samples} samples per request", field="n_samples")
        if req.probability and not self.probability:
            raise FieldValueError("field 'probability': this server's engine returns no probability cube "
                                  "(GET /v1/model says \"probability\": false)", field="probability")

    def to_job(self, req: PredictRequest) -> Job:
        occupied, free = req.masks()  # the one unpacking of the request's planes on this side
        return Job(occupied=occupied, free=free, n_samples=req.n_samples,
                   steps=req.steps if req.steps is not None else int(self.engine.default_steps),
                   sampler=req.sampler if req.sampler is not None else self.default_sampler,
                   seed=req.seed if req.seed is not None else derive_seed(req.request_id),
                   probability=bool(req.probability))

    def to_response(self, req: PredictRequest, result: BatchResult) -> PredictResponse:
        return PredictResponse.from_masks(
            result.occupied, request_id=req.request_id, robot_id=req.robot_id, model_id=self.engine.model_id,
            geometry=req.geometry, origin=req.origin,
            timings=Timings(queued_s=result.queued_s, compute_s=result.compute_s,
                            batch_size=result.batch_samples, steps=result.steps),
            sampler=result.sampler, probability=result.probability if req.probability else None)

    # ----------------------------------------------------------------------------------------- the path

    def handle(self, data: bytes, *, transport: str, received_s: float | None = None,
               robot_id_hint: str | None = None,
               check: Callable[[PredictRequest], None] | None = None) -> Future[Reply]:
        """Answer one encoded request; the future always resolves to a :class:`Reply` (never raises).

        ``robot_id_hint`` names the robot when the bytes cannot be decoded (Zenoh knows it from the key);
        ``check`` adds a front-end's own validation (raise an error of the tree).
        """
        received = self._clock() if received_s is None else received_s
        out: Future[Reply] = Future()
        try:
            req = self.decode_request(data)
        except OccdiffError as exc:
            self._finish(out, transport, received, self._error(exc, None, robot_id_hint))
            return out
        try:
            self.validate(req)
            if check is not None:
                check(req)
            job = self.to_job(req)
            inner = self.batcher.submit(req.robot_id, job, received_s=received, deadline_s=req.deadline_s)
        except OccdiffError as exc:
            self._finish(out, transport, received, self._error(exc, req.request_id, req.robot_id))
            return out

        def done(f: Future[BatchResult]) -> None:
            if f.cancelled():
                out.cancel()
                return
            exc = f.exception()
            if exc is None:
                try:
                    resp = self.to_response(req, f.result())
                    reply = Reply(body=encode(resp), request_id=req.request_id, robot_id=req.robot_id, response=resp)
                except Exception as err:  # a bug in unbatching: answer it, do not lose the request
                    log.exception("could not encode the response to %s", req.request_id)
                    reply = self._error(ServerInternal(f"could not encode the response: {err}"),
                                        req.request_id, req.robot_id)
            else:
                tree = exc if isinstance(exc, OccdiffError) else ServerInternal(f"{type(exc).__name__}: {exc}")
                reply = self._error(tree, req.request_id, req.robot_id)
            self._finish(out, transport, received, reply)

        # a caller that gives up (an HTTP client gone) cancels the queued work too
        out.add_done_callback(lambda f: inner.cancel() if f.cancelled() else None)
        inner.add_done_callback(done)
        return out

    def _error(self, exc: OccdiffError, request_id: str | None, robot_id: str | None) -> Reply:
        body = encode(error_reply_from_exception(exc, request_id=request_id, robot_id=robot_id))
        return Reply(body=body, error=exc, request_id=request_id, robot_id=robot_id)

    def _finish(self, out: Future[Reply], transport: str, received: float, reply: Reply) -> None:
        self.metrics.observe_request(transport, reply.error, self._clock() - received)
        if out.set_running_or_notify_cancel():
            out.set_result(reply)
