"""What every transport offers: the :class:`Predictor` protocol, the server's model description
(:class:`ModelInfo`), small future helpers and :class:`ClosesOnExit`, the ``with`` block every
predictor and the client offer.

A predictor never blocks its caller on the network: :meth:`Predictor.submit` returns a
:class:`concurrent.futures.Future` at once. The future ends with a
:class:`~occdiff.shared.protocol.PredictResponse` or with an error from
:mod:`occdiff.shared.errors` (never a foreign exception):

- :class:`~occdiff.shared.errors.ProtocolError`, :class:`~occdiff.shared.errors.Unauthorized`: the
  request itself is wrong; sending it again elsewhere will not help;
- :class:`~occdiff.shared.errors.Overloaded`, :class:`~occdiff.shared.errors.ShuttingDown`: this
  server shed it; another server may take it;
- :class:`~occdiff.shared.errors.DeadlineExceeded`: no answer in time (from the server, or the
  transport's own timer);
- :class:`~occdiff.shared.errors.TransportError`: the server could not be reached or went away.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field
from typing import Any, Protocol, Self, TypeVar, runtime_checkable

from occdiff.shared.cube import CubeGeometry
from occdiff.shared.errors import (
    DeadlineExceeded,
    GeometryError,
    ModelError,
    OccdiffError,
    Overloaded,
    ServerInternal,
    ShuttingDown,
    TransportError,
)
from occdiff.shared.protocol import (
    MAX_SAMPLES,
    MAX_STEPS,
    SAMPLERS,
    PredictRequest,
    PredictResponse,
)

__all__ = [
    "ClosesOnExit",
    "ModelInfo",
    "Predictor",
    "check_response",
    "fail_future",
    "is_retryable",
    "resolve_future",
    "to_tree",
]

log = logging.getLogger(__name__)
T = TypeVar("T")


@dataclass(frozen=True)
class ModelInfo:
    """The server's model description (``GET /v1/model``): what the client must cut and may ask for.

    Attributes:
        model_id: the server's model id (echoed in every response).
        geometry: the cube the model was trained on; the client cuts exactly this.
        samplers: sampler names the server accepts.
        default_steps: diffusion steps used when a request names none.
        max_steps: the most steps one request may ask for.
        max_samples: the most samples one request may ask for.
        value_encoding: the model's value encoding (informational).
        probability: the server returns a per-voxel probability cube when a request asks for it
            (``PredictRequest.probability``); False for servers that do not say.
        raw: the description as the server sent it, for fields this class does not name.
    """

    model_id: str
    geometry: CubeGeometry
    samplers: tuple[str, ...] = SAMPLERS
    default_steps: int = 30
    max_steps: int = MAX_STEPS
    max_samples: int = MAX_SAMPLES
    value_encoding: Mapping[str, Any] | None = None
    probability: bool = False
    raw: Mapping[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_dict(cls, d: Any) -> ModelInfo:
        """Parse a model description; raises :class:`~occdiff.shared.errors.ModelError` naming the
        first missing or malformed field."""
        if not isinstance(d, Mapping):
            raise ModelError(f"model description must be a JSON object, got {type(d).__name__}")
        model_id = d.get("model_id")
        if not isinstance(model_id, str) or not model_id:
            raise ModelError(f"model description has no usable 'model_id' (got {model_id!r})", field="model_id")
        geo = d.get("geometry")
        if not isinstance(geo, Mapping):
            raise ModelError("model description has no 'geometry' object", field="geometry")
        try:
            geometry = CubeGeometry.from_dict(dict(geo))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            # GeometryError is a ValueError: its precise message is kept
            msg = exc.message if isinstance(exc, GeometryError) else f"{type(exc).__name__}: {exc}"
            raise ModelError(f"model description has a bad 'geometry': {msg}", field="geometry") from None
        samplers = d.get("samplers", SAMPLERS)
        if not isinstance(samplers, list | tuple) or not all(isinstance(s, str) for s in samplers):
            raise ModelError(f"'samplers' must be a list of names, got {samplers!r}", field="samplers")

        def _int(name: str, default: int) -> int:
            v = d.get(name, default)
            if v is None:
                return default
            if type(v) is not int or v < 1:
                raise ModelError(f"'{name}' must be a positive int, got {v!r}", field=name)
            return v

        enc = d.get("value_encoding")
        return cls(model_id=model_id, geometry=geometry, samplers=tuple(samplers),
                   default_steps=_int("default_steps", 30), max_steps=_int("max_steps", MAX_STEPS),
                   max_samples=_int("max_samples", MAX_SAMPLES),
                   value_encoding=enc if isinstance(enc, Mapping) else None,
                   probability=d.get("probability") is True, raw=dict(d))


@runtime_checkable
class Predictor(Protocol):
    """One way of reaching prediction servers (HTTP, Zenoh)."""

    #: ``"http"`` or ``"zenoh"``: recorded with each result.
    name: str

    def submit(self, request: PredictRequest, *, timeout_s: float | None = None) -> Future[PredictResponse]:
        """Send ``request`` without blocking; the future ends with the response or an error of the
        tree. ``timeout_s`` (seconds from now) bounds the wait: past it the future fails with
        :class:`~occdiff.shared.errors.DeadlineExceeded`."""
        ...

    def model_info(self, *, timeout_s: float = 5.0) -> ModelInfo:
        """The model description of a server this predictor reaches (blocks up to ``timeout_s``)."""
        ...

    def close(self) -> None:
        """Fail what is still in flight with a :class:`~occdiff.shared.errors.TransportError` and
        release sockets, sessions and threads. Idempotent."""
        ...


class ClosesOnExit:
    """``with obj:`` hands ``obj`` to the block and calls its :meth:`close` on the way out."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _settle(setter: Callable[[Any], None], outcome: Any) -> bool:
    """``setter(outcome)``, a future's ``set_result`` or ``set_exception``, unless that future is
    already done; True when set."""
    try:
        setter(outcome)
    except InvalidStateError:
        return False
    return True


def resolve_future(fut: Future[T], value: T) -> bool:
    """Set ``fut``'s result unless it is already done (a late or duplicate reply); True when set."""
    return _settle(fut.set_result, value)


def fail_future(fut: Future[Any], exc: BaseException) -> bool:
    """Set ``fut``'s exception unless it is already done; True when set."""
    return _settle(fut.set_exception, exc)


def check_response(request: PredictRequest, response: PredictResponse) -> PredictResponse:
    """Check that ``response`` answers ``request`` (id, robot, geometry, origin, sample count).

    A mismatch is a server bug: :class:`~occdiff.shared.errors.ServerInternal` names the field.
    """
    for name in ("request_id", "robot_id", "geometry", "origin"):
        got, want = getattr(response, name), getattr(request, name)
        if got != want:
            raise ServerInternal(f"response {name} {got!r} does not match the request's {want!r}", field=name)
    if len(response.samples) != request.n_samples:
        raise ServerInternal(f"response has {len(response.samples)} samples, the request asked for "
                             f"{request.n_samples}", field="samples")
    return response


def is_retryable(exc: BaseException) -> bool:
    """Whether sending the same request to another server (or transport) may succeed."""
    # a deadline error means this attempt's budget ran out; the caller checks what is left overall.
    # ServerInternal: a bug on that server (or a mismatched reply); another server may be fine.
    return isinstance(exc, TransportError | Overloaded | ShuttingDown | DeadlineExceeded | ServerInternal)


def to_tree(exc: BaseException) -> OccdiffError:
    """Wrap a foreign exception (a bug in a transport) so only the tree reaches users."""
    if isinstance(exc, OccdiffError):
        return exc
    log.exception("unexpected %s in a transport", type(exc).__name__, exc_info=exc)
    return TransportError(f"unexpected {type(exc).__name__}: {exc}")
