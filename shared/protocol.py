"""Wire protocol v1: the messages both sides speak and their one msgpack codec.

The same bytes travel over Zenoh and over HTTP (``Content-Type: application/x-msgpack``). Each
message is a msgpack map with ``"type"`` and ``"v"`` (protocol version) keys and exactly the
fields of its dataclass. Arrays travel as packed bit-planes with their shape, never pickled.

:func:`decode` validates everything (size, version, fields, types, ranges, finiteness, bit-plane
lengths, conflicting voxels) and raises one precise :class:`~occdiff.shared.errors.ProtocolError`.

Optional fields (``probability`` in a request and in a reply) are written only when they are set, so
a message that does not use them is byte for byte what a reader that does not know them expects, and
such a reader never sees them unless it asked. A server that can answer ``probability`` says so in its
model description (``"probability": true``); a client asks only such servers.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, Final, Literal

import msgpack
import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import CubeGeometry, from_bitplanes, pack_mask, to_bitplanes, unpack_mask
from occdiff.shared.errors import (
    FieldTypeError,
    FieldValueError,
    GeometryError,
    MalformedMessage,
    MessageTooLarge,
    MissingField,
    OccdiffError,
    ShapeMismatch,
    UnknownField,
    VersionMismatch,
)

__all__ = [
    "CONTENT_TYPE",
    "MAX_BATCH_ITEMS",
    "MAX_MESSAGE_BYTES",
    "MAX_SAMPLES",
    "MAX_STEPS",
    "PROTOCOL_VERSION",
    "SAMPLERS",
    "ErrorReply",
    "Message",
    "PredictRequest",
    "PredictResponse",
    "Sampler",
    "Timings",
    "decode",
    "decode_batch",
    "encode",
    "encode_batch",
    "error_reply_from_exception",
    "quantise_probability",
]

PROTOCOL_VERSION: Final = 1
CONTENT_TYPE: Final = "application/x-msgpack"
MAX_MESSAGE_BYTES: Final = 8 * 1024 * 1024
MAX_SAMPLES: Final = 16
MAX_STEPS: Final = 1000
MAX_ID_LENGTH: Final = 128
MAX_DEADLINE_S: Final = 3600.0
MAX_BATCH_ITEMS: Final = 256
SAMPLERS: Final = ("ddpm", "ddim", "dpmsolver")
Sampler = Literal["ddpm", "ddim", "dpmsolver"]
_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")  # also safe inside a Zenoh key expression


@dataclass(frozen=True)
class PredictRequest:
    """Predict the occupancy of one cube.

    ``occupied`` and ``free`` are the observed bit-planes (:func:`~occdiff.shared.cube.pack_mask`
    over the ``[z, x, y]`` array of ``geometry.shape``). ``origin`` is the lattice index
    ``(ix, iy, iz)`` of the cube's min corner in the map frame. ``deadline_s`` is a budget in
    seconds counted from the server's receipt: past it the request is answered with
    ``deadline_exceeded`` and never computed. ``probability``: also return the per-voxel probability
    of occupancy (:attr:`PredictResponse.probability`); written to the wire only when True.
    """

    request_id: str
    robot_id: str
    geometry: CubeGeometry
    origin: tuple[int, int, int]
    occupied: bytes
    free: bytes
    n_samples: int = 1
    steps: int | None = None
    sampler: Sampler | None = None
    seed: int | None = None
    deadline_s: float | None = None
    probability: bool = False
    version: int = PROTOCOL_VERSION

    @classmethod
    def from_cube(cls, cube: npt.ArrayLike, *, request_id: str, robot_id: str, geometry: CubeGeometry,
                  origin: tuple[int, int, int], **kw: Any) -> PredictRequest:
        occ, fre = to_bitplanes(cube)
        req = cls(request_id=request_id, robot_id=robot_id, geometry=geometry, origin=tuple(origin),  # type: ignore[arg-type]
                  occupied=occ, free=fre, **kw)
        req.cube()  # validates lengths and conflicts now, not at decode time on the far side
        return req

    def cube(self) -> npt.NDArray[np.uint8]:
        """The ternary observed cube ``[z, x, y]``."""
        cube: npt.NDArray[np.uint8] = from_bitplanes(self.occupied, self.free, self.geometry.shape)
        return cube


@dataclass(frozen=True)
class Timings:
    """Where the time of one request went, seconds."""

    queued_s: float
    compute_s: float
    batch_size: int
    steps: int


@dataclass(frozen=True)
class PredictResponse:
    """Predicted occupancy of one cube: one packed bit-plane per sample, observed voxels kept.

    ``probability`` (only when the request asked for it): the per-voxel probability of occupancy,
    one uint8 per voxel of the ``[z, x, y]`` cube in C order, ``round(255 p)``; observed voxels are
    exactly 0 (free) or 255 (occupied). Read it with :meth:`probability_cube`.
    """

    request_id: str
    robot_id: str
    model_id: str
    geometry: CubeGeometry
    origin: tuple[int, int, int]
    samples: tuple[bytes, ...]
    timings: Timings
    sampler: Sampler = "ddpm"
    probability: bytes | None = None
    version: int = PROTOCOL_VERSION

    @classmethod
    def from_masks(cls, masks: npt.ArrayLike, *, probability: npt.ArrayLike | None = None,
                   **kw: Any) -> PredictResponse:
        """A response from ``(n_samples, z, x, y)`` bool masks and, optionally, a ``(z, x, y)``
        probability cube of floats in [0, 1] (quantised to uint8 here)."""
        arr = np.asarray(masks, dtype=bool)
        return cls(samples=tuple(pack_mask(m) for m in arr),
                   probability=None if probability is None else quantise_probability(probability), **kw)

    def occupied(self) -> npt.NDArray[np.bool_]:
        """Predicted occupancy, ``(n_samples, z, x, y)`` bool."""
        shape = self.geometry.shape
        if not self.samples:
            return np.zeros((0, *shape), dtype=bool)
        return np.stack([unpack_mask(s, shape, field=f"samples[{i}]") for i, s in enumerate(self.samples)])

    def probability_cube(self) -> npt.NDArray[np.float32] | None:
        """Per-voxel probability of occupancy ``(z, x, y)`` float32 in [0, 1], or None when the reply
        has none."""
        if self.probability is None:
            return None
        q = np.frombuffer(self.probability, dtype=np.uint8)
        if q.size != math.prod(self.geometry.shape):
            raise ShapeMismatch(f"field 'probability' has {q.size} bytes; a cube of shape "
                                f"{list(self.geometry.shape)} needs {math.prod(self.geometry.shape)}",
                                field="probability")
        out: npt.NDArray[np.float32] = (q.astype(np.float32) / np.float32(255.0)).reshape(self.geometry.shape)
        return out


def quantise_probability(probability: npt.ArrayLike) -> bytes:
    """The wire form of a probability cube: ``round(255 p)`` as uint8, C order. Raises
    :class:`~occdiff.shared.errors.FieldValueError` unless every value is finite and in [0, 1]."""
    p = np.asarray(probability, dtype=np.float64)
    if not np.all(np.isfinite(p)) or (p.size and (p.min() < 0.0 or p.max() > 1.0)):
        raise FieldValueError("a probability cube must hold finite values in [0, 1]", field="probability")
    return np.rint(p * 255.0).astype(np.uint8).tobytes(order="C")


@dataclass(frozen=True)
class ErrorReply:
    """A request that failed: a stable ``code`` (see :mod:`occdiff.shared.errors`), a message a user
    can act on and, where it applies, the offending ``field``."""

    code: str
    message: str
    request_id: str | None = None
    robot_id: str | None = None
    field: str | None = None
    retry_after_s: float | None = None
    version: int = PROTOCOL_VERSION

    def to_exception(self) -> OccdiffError:
        from occdiff.shared.errors import Overloaded, error_for_code

        cls = error_for_code(self.code)
        if cls is Overloaded:
            return Overloaded(self.message, retry_after_s=self.retry_after_s or 1.0, field=self.field)
        return cls(self.message, field=self.field)


Message = PredictRequest | PredictResponse | ErrorReply

_TYPES: dict[str, type[Any]] = {
    "predict_request": PredictRequest,
    "predict_response": PredictResponse,
    "error": ErrorReply,
}
_TYPE_NAMES = {v: k for k, v in _TYPES.items()}


def error_reply_from_exception(exc: OccdiffError, *, request_id: str | None = None,
                               robot_id: str | None = None) -> ErrorReply:
    retry = getattr(exc, "retry_after_s", None)
    return ErrorReply(code=exc.code, message=exc.message, request_id=request_id, robot_id=robot_id,
                      field=exc.field, retry_after_s=float(retry) if retry is not None else None)


# --------------------------------------------------------------------------------------------- encode


# fields written only when they differ from their default (see the module docstring)
_OPTIONAL: dict[type[Any], tuple[str, ...]] = {PredictRequest: ("probability",), PredictResponse: ("probability",)}


def _to_wire(value: Any) -> Any:
    if isinstance(value, CubeGeometry):
        return value.to_dict()
    if isinstance(value, Timings):
        return {f.name: getattr(value, f.name) for f in fields(value)}
    if isinstance(value, tuple):
        return [_to_wire(v) for v in value]
    return value


def encode(msg: Message) -> bytes:
    """Encode a message to msgpack bytes."""
    name = _TYPE_NAMES.get(type(msg))
    if name is None:
        raise TypeError(f"not a protocol message: {type(msg).__name__}")
    body: dict[str, Any] = {"type": name}
    for f in fields(msg):
        value = getattr(msg, f.name)
        if f.name in _OPTIONAL.get(type(msg), ()) and value == f.default:
            continue  # left out unless set: v1 readers see the bytes they always saw
        key = "v" if f.name == "version" else f.name
        body[key] = _to_wire(value)
    out: bytes = msgpack.packb(body, use_bin_type=True)
    return out


# --------------------------------------------------------------------------------------------- decode


def decode(data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES, expect: type[Any] | None = None) -> Message:
    """Decode and validate one message; raises a :class:`~occdiff.shared.errors.ProtocolError`."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MalformedMessage(f"message must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise MessageTooLarge(f"message of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    if len(data) == 0:
        raise MalformedMessage("empty message")
    try:
        raw = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many unrelated types for bad bytes
        raise MalformedMessage(f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    if not isinstance(raw, dict):
        raise MalformedMessage(f"message must be a msgpack map, got {type(raw).__name__}")
    kind = raw.get("type")
    if not isinstance(kind, str) or kind not in _TYPES:
        raise MalformedMessage(f"unknown message type {kind!r}; expected one of {sorted(_TYPES)}")
    v = raw.get("v")
    if v is None:
        raise MissingField("missing field 'v' (protocol version)", field="v")
    if type(v) is not int:
        raise FieldTypeError(f"field 'v' must be an int, got {type(v).__name__}", field="v")
    if v != PROTOCOL_VERSION:
        raise VersionMismatch(f"protocol version {v} is not supported; this side speaks {PROTOCOL_VERSION}",
                              field="v")
    cls = _TYPES[kind]
    if expect is not None and cls is not expect:
        raise MalformedMessage(f"expected a {_TYPE_NAMES[expect]} message, got {kind}")
    body = {k: val for k, val in raw.items() if k not in ("type", "v")}
    msg: Message = _build(cls, body)
    _validate(msg)
    return msg


class _Reader:
    def __init__(self, body: dict[Any, Any], cls: type[Any]) -> None:
        allowed = {f.name for f in fields(cls)} - {"version"}
        extra = sorted(str(k) for k in body if k not in allowed)
        if extra:
            raise UnknownField(f"unknown field {extra[0]!r} in {_TYPE_NAMES[cls]}", field=extra[0])
        self.body = body

    def get(self, name: str, *, required: bool = True) -> Any:
        if name not in self.body or (self.body[name] is None and required):
            if required:
                raise MissingField(f"missing field {name!r}", field=name)
            return None
        return self.body[name]

    def str_(self, name: str, *, required: bool = True, max_len: int = MAX_ID_LENGTH,
             ident: bool = False) -> str | None:
        val = self.get(name, required=required)
        if val is None:
            return None
        if not isinstance(val, str):
            raise FieldTypeError(f"field {name!r} must be a string, got {type(val).__name__}", field=name)
        if len(val) > max_len:
            raise FieldValueError(f"field {name!r} is {len(val)} characters long, the limit is {max_len}",
                                  field=name)
        if ident and not _ID_RE.match(val):
            raise FieldValueError(f"field {name!r} must be 1-{max_len} characters of [A-Za-z0-9_.-], got {val!r}",
                                  field=name)
        return val

    def int_(self, name: str, lo: int, hi: int, *, required: bool = True) -> int | None:
        val = self.get(name, required=required)
        if val is None:
            return None
        if type(val) is not int:
            raise FieldTypeError(f"field {name!r} must be an int, got {type(val).__name__}", field=name)
        if not lo <= val <= hi:
            raise FieldValueError(f"field {name!r} = {val} is out of range [{lo}, {hi}]", field=name)
        return val

    def float_(self, name: str, lo: float, hi: float, *, required: bool = True) -> float | None:
        val = self.get(name, required=required)
        if val is None:
            return None
        if type(val) not in (int, float):
            raise FieldTypeError(f"field {name!r} must be a number, got {type(val).__name__}", field=name)
        fval = float(val)
        if not math.isfinite(fval):
            raise FieldValueError(f"field {name!r} must be finite, got {fval}", field=name)
        if not lo <= fval <= hi:
            raise FieldValueError(f"field {name!r} = {fval:g} is out of range [{lo:g}, {hi:g}]", field=name)
        return fval

    def bool_(self, name: str) -> bool:
        """An optional bool field: absent is False."""
        val = self.get(name, required=False)
        if val is None:
            return False
        if type(val) is not bool:
            raise FieldTypeError(f"field {name!r} must be a bool, got {type(val).__name__}", field=name)
        return val

    def bytes_(self, name: str) -> bytes:
        val = self.get(name)
        if not isinstance(val, bytes):
            raise FieldTypeError(f"field {name!r} must be binary, got {type(val).__name__}", field=name)
        return val

    def geometry(self, name: str = "geometry") -> CubeGeometry:
        val = self.get(name)
        if not isinstance(val, dict):
            raise FieldTypeError(f"field {name!r} must be a map, got {type(val).__name__}", field=name)
        sub = _Reader.__new__(_Reader)
        extra = sorted(str(k) for k in val if k not in ("shape", "voxel_size", "z_below"))
        if extra:
            raise UnknownField(f"unknown field {name}.{extra[0]!r}", field=f"{name}.{extra[0]}")
        sub.body = val
        shape = sub.get("shape")
        if not isinstance(shape, list) or len(shape) != 3 or not all(type(s) is int for s in shape):
            raise FieldTypeError(f"field '{name}.shape' must be three ints, got {shape!r}", field=f"{name}.shape")
        for key in ("voxel_size", "z_below"):
            x = sub.get(key)
            if type(x) not in (int, float):
                raise FieldTypeError(f"field '{name}.{key}' must be a number, got {type(x).__name__}",
                                     field=f"{name}.{key}")
            if not math.isfinite(float(x)):
                raise FieldValueError(f"field '{name}.{key}' must be finite, got {x}", field=f"{name}.{key}")
        try:
            return CubeGeometry(shape=(shape[0], shape[1], shape[2]), voxel_size=float(val["voxel_size"]),
                                z_below=float(val["z_below"]))
        except GeometryError as exc:
            raise FieldValueError(f"field '{name}': {exc.message}", field=f"{name}.{exc.field}") from None

    def origin(self, name: str = "origin") -> tuple[int, int, int]:
        val = self.get(name)
        if not isinstance(val, list) or len(val) != 3 or not all(type(s) is int for s in val):
            raise FieldTypeError(f"field {name!r} must be three ints (lattice index ix, iy, iz), got {val!r}",
                                 field=name)
        if not all(-(1 << 31) <= s < (1 << 31) for s in val):
            raise FieldValueError(f"field {name!r} = {val} is out of the int32 lattice range", field=name)
        return (val[0], val[1], val[2])


def _build(cls: type[Any], body: dict[Any, Any]) -> Message:
    r = _Reader(body, cls)
    if cls is PredictRequest:
        sampler = r.str_("sampler", required=False)
        if sampler is not None and sampler not in SAMPLERS:
            raise FieldValueError(f"field 'sampler' = {sampler!r} is not one of {list(SAMPLERS)}", field="sampler")
        return PredictRequest(
            request_id=r.str_("request_id", ident=True),  # type: ignore[arg-type]
            robot_id=r.str_("robot_id", ident=True),  # type: ignore[arg-type]
            geometry=r.geometry(),
            origin=r.origin(),
            occupied=r.bytes_("occupied"),
            free=r.bytes_("free"),
            n_samples=r.int_("n_samples", 1, MAX_SAMPLES),  # type: ignore[arg-type]
            steps=r.int_("steps", 1, MAX_STEPS, required=False),
            sampler=sampler,  # type: ignore[arg-type]
            seed=r.int_("seed", 0, (1 << 63) - 1, required=False),
            deadline_s=r.float_("deadline_s", 0.0, MAX_DEADLINE_S, required=False),
            probability=r.bool_("probability"),
        )
    if cls is PredictResponse:
        samples = r.get("samples")
        if not isinstance(samples, list) or not all(isinstance(s, bytes) for s in samples):
            raise FieldTypeError("field 'samples' must be a list of binary bit-planes", field="samples")
        if len(samples) > MAX_SAMPLES:
            raise FieldValueError(f"field 'samples' has {len(samples)} entries, the limit is {MAX_SAMPLES}",
                                  field="samples")
        t = r.get("timings")
        if not isinstance(t, dict):
            raise FieldTypeError(f"field 'timings' must be a map, got {type(t).__name__}", field="timings")
        tr = _Reader(t, Timings)
        timings = Timings(
            queued_s=tr.float_("queued_s", 0.0, 1e6),  # type: ignore[arg-type]
            compute_s=tr.float_("compute_s", 0.0, 1e6),  # type: ignore[arg-type]
            batch_size=tr.int_("batch_size", 0, 1 << 20),  # type: ignore[arg-type]
            steps=tr.int_("steps", 0, MAX_STEPS),  # type: ignore[arg-type]
        )
        sampler = r.str_("sampler")
        if sampler not in SAMPLERS:
            raise FieldValueError(f"field 'sampler' = {sampler!r} is not one of {list(SAMPLERS)}", field="sampler")
        probability = r.get("probability", required=False)
        if probability is not None and not isinstance(probability, bytes):
            raise FieldTypeError(f"field 'probability' must be binary (uint8 per voxel), got "
                                 f"{type(probability).__name__}", field="probability")
        return PredictResponse(
            request_id=r.str_("request_id", ident=True),  # type: ignore[arg-type]
            robot_id=r.str_("robot_id", ident=True),  # type: ignore[arg-type]
            model_id=r.str_("model_id", max_len=256),  # type: ignore[arg-type]
            geometry=r.geometry(),
            origin=r.origin(),
            samples=tuple(samples),
            timings=timings,
            sampler=sampler,  # type: ignore[arg-type]
            probability=probability,
        )
    return ErrorReply(
        code=r.str_("code", max_len=64),  # type: ignore[arg-type]
        message=r.str_("message", max_len=4096),  # type: ignore[arg-type]
        request_id=r.str_("request_id", required=False),
        robot_id=r.str_("robot_id", required=False),
        field=r.str_("field", required=False, max_len=256),
        retry_after_s=r.float_("retry_after_s", 0.0, 86400.0, required=False),
    )


def _validate(msg: Message) -> None:
    """Checks that need the whole message: bit-plane lengths and conflicting voxels."""
    if isinstance(msg, PredictRequest):
        msg.cube()  # raises ShapeMismatch / ConflictingVoxels
    elif isinstance(msg, PredictResponse):
        msg.occupied()
        msg.probability_cube()  # raises ShapeMismatch unless one byte per voxel


# --------------------------------------------------------------------------------------------- batches
# An HTTP batch (``POST /v1/predict/batch``) wraps already-encoded messages as binaries, so that every item
# is exactly the bytes a single request or reply would be and decodes (and fails) on its own.

_BATCH_TYPES = {False: "predict_batch", True: "predict_batch_reply"}


def encode_batch(items: list[bytes] | tuple[bytes, ...], *, reply: bool = False) -> bytes:
    """Wrap encoded messages (requests, or with ``reply`` responses/errors) into one batch envelope."""
    if not all(isinstance(i, bytes | bytearray) for i in items):
        raise TypeError("batch items must be encoded messages (bytes)")
    body = {"type": _BATCH_TYPES[reply], "v": PROTOCOL_VERSION, "items": [bytes(i) for i in items]}
    out: bytes = msgpack.packb(body, use_bin_type=True)
    return out


def decode_batch(data: bytes, *, reply: bool = False, max_bytes: int = MAX_MESSAGE_BYTES,
                 max_items: int = MAX_BATCH_ITEMS) -> list[bytes]:
    """Unwrap a batch envelope into its encoded items (each still to be :func:`decode`-d on its own)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MalformedMessage(f"batch must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise MessageTooLarge(f"batch of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        raw = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many unrelated types for bad bytes
        raise MalformedMessage(f"not a msgpack batch: {type(exc).__name__}: {exc}") from None
    if not isinstance(raw, dict):
        raise MalformedMessage(f"batch must be a msgpack map, got {type(raw).__name__}")
    if raw.get("type") != _BATCH_TYPES[reply]:
        raise MalformedMessage(f"batch type must be {_BATCH_TYPES[reply]!r}, got {raw.get('type')!r}")
    extra = sorted(str(k) for k in raw if k not in ("type", "v", "items"))
    if extra:
        raise UnknownField(f"unknown field {extra[0]!r} in {_BATCH_TYPES[reply]}", field=extra[0])
    v = raw.get("v")
    if type(v) is not int:
        raise (MissingField if v is None else FieldTypeError)("field 'v' (protocol version) must be an int",
                                                              field="v")
    if v != PROTOCOL_VERSION:
        raise VersionMismatch(f"protocol version {v} is not supported; this side speaks {PROTOCOL_VERSION}",
                              field="v")
    items = raw.get("items")
    if items is None:
        raise MissingField("missing field 'items'", field="items")
    if not isinstance(items, list) or not all(isinstance(i, bytes) for i in items):
        raise FieldTypeError("field 'items' must be a list of binaries (encoded messages)", field="items")
    if len(items) > max_items:
        raise FieldValueError(f"batch has {len(items)} items, the limit is {max_items}", field="items")
    return list(items)


# keep dataclass ``field`` importable for typing tools without shadowing warnings
_ = field
