"""Wire protocol v1: the messages both sides speak and their one msgpack codec.

The same bytes travel over Zenoh and over HTTP (``Content-Type: application/x-msgpack``). Each
message is a msgpack map with ``"type"`` and ``"v"`` (protocol version) keys and exactly the
fields of its :class:`msgspec.Struct`. Arrays travel as packed bit-planes with their shape, never pickled.

The limits of every field (ranges, lengths, id characters, samplers) are written once, as
:class:`msgspec.Meta` annotations on the types below: msgspec checks them while it decodes, and
the HTTP API's JSON Schema is generated from the same types (:func:`json_schemas`). What needs the
whole message (bit-plane lengths against the cube's shape, conflicting voxels, the cube geometry's own
rules) is checked in ``__post_init__``. A message is valid once it exists: :func:`decode` validates
what arrives, and a message built in Python is checked by the very same decoder when it is built
(its bytes are decoded once), so nothing downstream checks again. Every failure is one precise
:class:`~occdiff.shared.errors.ProtocolError` that names the field.

Optional fields (``probability`` in a request and in a reply) are written only when they are set, so
a message that does not use them is byte for byte what a reader that does not know them expects, and
such a reader never sees them unless it asked. Unset, they read as :data:`msgspec.UNSET` (falsy). A
server that can answer ``probability`` says so in its model description (``"probability": true``); a
client asks only such servers.
"""

from __future__ import annotations

import math
import operator
import re
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal, get_args

import msgspec
import msgspec.inspect as mi
import numpy as np
import numpy.typing as npt
from msgspec import UNSET, Meta, Struct, UnsetType
from msgspec.structs import force_setattr

from occdiff.shared.cube import (
    MAX_VOXELS,
    CubeGeometry,
    check_bitplanes,
    check_plane_length,
    from_masks,
    pack_mask,
    to_bitplanes,
    unpack_mask,
)
from occdiff.shared.errors import (
    FieldError,
    FieldTypeError,
    FieldValueError,
    GeometryError,
    MalformedMessage,
    MessageTooLarge,
    MissingField,
    OccdiffError,
    ProtocolError,
    ShapeMismatch,
    UnknownField,
    VersionMismatch,
)
from occdiff.shared.keys import ID_CHARS, MAX_ID_LENGTH

__all__ = [
    "CONTENT_TYPE",
    "MAX_BATCH_ITEMS",
    "MAX_DEADLINE_S",
    "MAX_MESSAGE_BYTES",
    "MAX_SAMPLES",
    "MAX_STEPS",
    "PROTOCOL_VERSION",
    "SAMPLERS",
    "ErrorReply",
    "Message",
    "PredictBatch",
    "PredictBatchReply",
    "PredictRequest",
    "PredictResponse",
    "Sampler",
    "Timings",
    "decode",
    "decode_batch",
    "encode",
    "encode_batch",
    "error_reply_from_exception",
    "json_schemas",
    "quantise_probability",
]

PROTOCOL_VERSION: Final = 1
CONTENT_TYPE: Final = "application/x-msgpack"
MAX_MESSAGE_BYTES: Final = 8 * 1024 * 1024
MAX_SAMPLES: Final = 16
MAX_STEPS: Final = 1000
MAX_DEADLINE_S: Final = 3600.0
MAX_BATCH_ITEMS: Final = 256
Sampler = Literal["ddpm", "ddim", "dpmsolver"]
SAMPLERS: Final[tuple[str, ...]] = get_args(Sampler)

# ------------------------------------------------------------------------------------------ field types

Id = Annotated[str, Meta(pattern=rf"^[{ID_CHARS}]+$", max_length=MAX_ID_LENGTH,
                         description=f"1-{MAX_ID_LENGTH} characters of [A-Za-z0-9_.-]")]  # safe in a Zenoh key
_Int32 = Annotated[int, Meta(ge=-(1 << 31), le=(1 << 31) - 1)]
Origin = Annotated[tuple[_Int32, _Int32, _Int32],
                   Meta(description="lattice index (ix, iy, iz) of the cube's min corner, map frame")]
BitPlane = Annotated[bytes, Meta(description="numpy.packbits of a bool mask over the C-order [z, x, y] cube")]
Seconds = Annotated[float, Meta(ge=0.0, le=1e6)]
Version = Literal[1]  # PROTOCOL_VERSION
_VERSION: Any = msgspec.field(default=PROTOCOL_VERSION, name="v")


_Voxels = Annotated[int, Meta(ge=1, le=MAX_VOXELS)]


class WireGeometry(Struct, frozen=True, forbid_unknown_fields=True):
    """The wire form of a :class:`~occdiff.shared.cube.CubeGeometry`: every key required, no other key.
    A decoded message holds the :class:`~occdiff.shared.cube.CubeGeometry` (whose own rules apply)."""

    shape: Annotated[tuple[_Voxels, _Voxels, _Voxels], Meta(description="(nz, nx, ny) voxels, array order [z, x, y]")]
    voxel_size: Annotated[float, Meta(description="edge of one voxel, metres")]
    z_below: Annotated[float, Meta(description="metres from the cube's bottom face up to its centre height")]


def _cube_geometry(msg: Any) -> None:
    """Swap a decoded :class:`WireGeometry` for the :class:`CubeGeometry` it describes."""
    geo = msg.geometry
    if type(geo) is WireGeometry:
        force_setattr(msg, "geometry", CubeGeometry(shape=geo.shape, voxel_size=geo.voxel_size, z_below=geo.z_below))
    elif not isinstance(geo, CubeGeometry):
        raise GeometryError(f"geometry must be a CubeGeometry, got {type(geo).__name__}", field="geometry")


# A message built in Python is checked by decoding its own bytes once; while that (or any) decode
# runs, ``__post_init__`` leaves the field checks to msgspec and does only the whole-message ones.
_decoding = threading.local()


def _built() -> bool:
    """True while a message is being built in Python (not by a decoder): its fields need checking."""
    return not getattr(_decoding, "on", False)


# ------------------------------------------------------------------------------------------ messages


class PredictRequest(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="type",
                     tag="predict_request"):
    """Predict the occupancy of one cube.

    ``occupied`` and ``free`` are the observed bit-planes (:func:`~occdiff.shared.cube.pack_mask`
    over the ``[z, x, y]`` array of ``geometry.shape``). ``origin`` is the lattice index
    ``(ix, iy, iz)`` of the cube's min corner in the map frame. ``deadline_s`` is a budget in
    seconds counted from the server's receipt: past it the request is answered with
    ``deadline_exceeded`` and never computed. ``probability``: also return the per-voxel probability
    of occupancy (:attr:`PredictResponse.probability`); written to the wire only when True.
    """

    request_id: Id
    robot_id: Id
    if TYPE_CHECKING:
        geometry: CubeGeometry
    else:
        geometry: WireGeometry
    origin: Origin
    occupied: BitPlane
    free: BitPlane
    n_samples: Annotated[int, Meta(ge=1, le=MAX_SAMPLES)]
    steps: Annotated[int, Meta(ge=1, le=MAX_STEPS)] | None = None
    sampler: Sampler | None = None
    seed: Annotated[int, Meta(ge=0, le=(1 << 63) - 1)] | None = None
    deadline_s: Annotated[float, Meta(ge=0.0, le=MAX_DEADLINE_S,
                                      description="budget in seconds from the server's receipt")] | None = None
    probability: bool | None | UnsetType = UNSET
    version: Version = _VERSION

    def __post_init__(self) -> None:
        if not self.probability:
            force_setattr(self, "probability", UNSET)
        if type(self.origin) is not tuple:
            force_setattr(self, "origin", tuple(self.origin))
        _cube_geometry(self)
        if _built():
            _check_built(self)  # the bit-planes are checked by the decode
        else:
            check_bitplanes(self.occupied, self.free, self.geometry.shape)

    @classmethod
    def from_cube(cls, cube: npt.ArrayLike, *, request_id: str, robot_id: str, geometry: CubeGeometry,
                  origin: tuple[int, int, int], n_samples: int = 1, **kw: Any) -> PredictRequest:
        occ, fre = to_bitplanes(cube)
        index = (operator.index(origin[0]), operator.index(origin[1]), operator.index(origin[2]))
        return cls(request_id=request_id, robot_id=robot_id, geometry=geometry, origin=index, occupied=occ,
                   free=fre, n_samples=n_samples, **kw)

    def within(self, budget_s: float) -> PredictRequest:
        """This request with its deadline cut to ``budget_s`` seconds (clamped to the protocol's
        ``[0, MAX_DEADLINE_S]``) unless it already has a shorter one: a server then drops it unanswered
        once the sender has stopped waiting."""
        if self.deadline_s is not None and self.deadline_s <= budget_s:
            return self
        return msgspec.structs.replace(self, deadline_s=min(max(float(budget_s), 0.0), MAX_DEADLINE_S))

    def masks(self) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
        """The observed ``(occupied, free)`` bool masks ``[z, x, y]``, unpacked (once per call)."""
        shape = self.geometry.shape
        return unpack_mask(self.occupied, shape, field="occupied"), unpack_mask(self.free, shape, field="free")

    def cube(self) -> npt.NDArray[np.uint8]:
        """The ternary observed cube ``[z, x, y]``."""
        cube: npt.NDArray[np.uint8] = from_masks(*self.masks())
        return cube


class Timings(Struct, frozen=True, forbid_unknown_fields=True):
    """Where the time of one request went, seconds."""

    queued_s: Seconds
    compute_s: Seconds
    batch_size: Annotated[int, Meta(ge=0, le=1 << 20)]
    steps: Annotated[int, Meta(ge=0, le=MAX_STEPS)]

    def __post_init__(self) -> None:
        if _built():
            _check_built(self)


class PredictResponse(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="type",
                      tag="predict_response"):
    """Predicted occupancy of one cube: one packed bit-plane per sample, observed voxels kept.

    ``probability`` (only when the request asked for it): the per-voxel probability of occupancy,
    one uint8 per voxel of the ``[z, x, y]`` cube in C order, ``round(255 p)``; observed voxels are
    exactly 0 (free) or 255 (occupied). Read it with :meth:`probability_cube`.
    """

    request_id: Id
    robot_id: Id
    model_id: Annotated[str, Meta(max_length=256)]
    if TYPE_CHECKING:
        geometry: CubeGeometry
    else:
        geometry: WireGeometry
    origin: Origin
    samples: Annotated[tuple[BitPlane, ...], Meta(max_length=MAX_SAMPLES,
                                                  description="one packed predicted-occupancy plane per sample")]
    timings: Timings
    sampler: Sampler
    probability: Annotated[bytes, Meta(description="uint8 round(255 p) per voxel, C order [z, x, y]")] | None \
        | UnsetType = UNSET
    version: Version = _VERSION

    def __post_init__(self) -> None:
        if self.probability is None:
            force_setattr(self, "probability", UNSET)
        if type(self.origin) is not tuple:
            force_setattr(self, "origin", tuple(self.origin))
        if type(self.samples) is not tuple:
            force_setattr(self, "samples", tuple(self.samples))
        _cube_geometry(self)
        if _built():
            _check_built(self)  # the plane lengths are checked by the decode
            return
        shape = self.geometry.shape
        for i, s in enumerate(self.samples):
            check_plane_length(s, shape, field=f"samples[{i}]")
        if isinstance(self.probability, bytes) and len(self.probability) != math.prod(shape):
            raise ShapeMismatch(f"field 'probability' has {len(self.probability)} bytes; a cube of shape "
                                f"{list(shape)} needs {math.prod(shape)}", field="probability")

    @classmethod
    def from_masks(cls, masks: npt.ArrayLike, *, probability: npt.ArrayLike | None = None, sampler: Sampler = "ddpm",
                   **kw: Any) -> PredictResponse:
        """A response from ``(n_samples, z, x, y)`` bool masks and, optionally, a ``(z, x, y)``
        probability cube of floats in [0, 1] (quantised to uint8 here)."""
        arr = np.asarray(masks, dtype=bool)
        return cls(samples=tuple(pack_mask(m) for m in arr), sampler=sampler,
                   probability=UNSET if probability is None else quantise_probability(probability), **kw)

    def occupied(self) -> npt.NDArray[np.bool_]:
        """Predicted occupancy, ``(n_samples, z, x, y)`` bool (unpacked once per call)."""
        shape = self.geometry.shape
        if not self.samples:
            return np.zeros((0, *shape), dtype=bool)
        planes = np.frombuffer(b"".join(self.samples), dtype=np.uint8).reshape(len(self.samples), -1)
        bits = np.unpackbits(planes, axis=1, count=math.prod(shape))
        out: npt.NDArray[np.bool_] = bits.view(bool).reshape(len(self.samples), *shape)
        return out

    def probability_cube(self) -> npt.NDArray[np.float32] | None:
        """Per-voxel probability of occupancy ``(z, x, y)`` float32 in [0, 1], or None when the reply
        has none."""
        if not isinstance(self.probability, bytes):
            return None
        q = np.frombuffer(self.probability, dtype=np.uint8)
        out: npt.NDArray[np.float32] = (q.astype(np.float32) / np.float32(255.0)).reshape(self.geometry.shape)
        return out


def quantise_probability(probability: npt.ArrayLike) -> bytes:
    """The wire form of a probability cube: ``round(255 p)`` as uint8, C order. Raises
    :class:`~occdiff.shared.errors.FieldValueError` unless every value is finite and in [0, 1]."""
    p = np.asarray(probability, dtype=np.float64)
    if not np.all(np.isfinite(p)) or (p.size and (p.min() < 0.0 or p.max() > 1.0)):
        raise FieldValueError("a probability cube must hold finite values in [0, 1]", field="probability")
    return np.rint(p * 255.0).astype(np.uint8).tobytes(order="C")


_CODE_LEN, _MESSAGE_LEN, _FIELD_LEN = 64, 4096, 256


class ErrorReply(Struct, frozen=True, forbid_unknown_fields=True, tag_field="type", tag="error"):
    """A request that failed: a stable ``code`` (see :mod:`occdiff.shared.errors`), a message a user
    can act on and, where it applies, the offending ``field``."""

    code: Annotated[str, Meta(max_length=_CODE_LEN)]
    message: Annotated[str, Meta(max_length=_MESSAGE_LEN)]
    request_id: Annotated[str, Meta(max_length=MAX_ID_LENGTH)] | None = None
    robot_id: Annotated[str, Meta(max_length=MAX_ID_LENGTH)] | None = None
    field: Annotated[str, Meta(max_length=_FIELD_LEN)] | None = None
    retry_after_s: Annotated[float, Meta(ge=0.0, le=86400.0)] | None = None
    version: Version = _VERSION

    def __post_init__(self) -> None:
        if _built():
            _check_built(self)

    def to_exception(self) -> OccdiffError:
        from occdiff.shared.errors import Overloaded, error_for_code

        cls = error_for_code(self.code)
        if cls is Overloaded:
            return Overloaded(self.message, retry_after_s=self.retry_after_s or 1.0, field=self.field)
        return cls(self.message, field=self.field)


def error_reply_from_exception(exc: OccdiffError, *, request_id: str | None = None,
                               robot_id: str | None = None) -> ErrorReply:
    """The reply for ``exc``; a message or field longer than the protocol allows is cut to fit."""
    retry = getattr(exc, "retry_after_s", None)
    return ErrorReply(code=exc.code[:_CODE_LEN], message=exc.message[:_MESSAGE_LEN], request_id=request_id,
                      robot_id=robot_id, field=None if exc.field is None else exc.field[:_FIELD_LEN],
                      retry_after_s=None if retry is None else min(max(float(retry), 0.0), 86400.0))


# An HTTP batch (``POST /v1/predict/batch``) wraps already-encoded messages as binaries, so that every item
# is exactly the bytes a single request or reply would be and decodes (and fails) on its own.


class PredictBatch(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="type",
                   tag="predict_batch"):
    """Many requests in one HTTP body: each item the bytes of one encoded :class:`PredictRequest`."""

    version: Version = _VERSION
    items: Annotated[list[bytes], Meta(max_length=MAX_BATCH_ITEMS,
                                       description="each the bytes of one encoded PredictRequest")]


class PredictBatchReply(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="type",
                        tag="predict_batch_reply"):
    """The answers to a :class:`PredictBatch`, in request order."""

    version: Version = _VERSION
    items: Annotated[list[bytes], Meta(max_length=MAX_BATCH_ITEMS,
                                       description="in request order, each an encoded PredictResponse or "
                                                   "ErrorReply")]


Message = PredictRequest | PredictResponse | ErrorReply

_TYPES: dict[str, type[Any]] = {
    "predict_request": PredictRequest,
    "predict_response": PredictResponse,
    "error": ErrorReply,
}
_TYPE_NAMES = {v: k for k, v in _TYPES.items()}
_BATCH_TYPES: dict[bool, type[Any]] = {False: PredictBatch, True: PredictBatchReply}
_ENCODER = msgspec.msgpack.Encoder()
_DECODERS: dict[type[Any], msgspec.msgpack.Decoder[Any]] = {
    cls: msgspec.msgpack.Decoder(cls) for cls in (*_TYPES.values(), *_BATCH_TYPES.values(), Timings)  # type: ignore[misc]
}


class _Head(Struct):
    """The two keys every message starts with; every other key is skipped unread."""

    type: Any = None
    v: Any = None


_HEAD = msgspec.msgpack.Decoder(_Head)


# ------------------------------------------------------------------------------------------ encode / decode


def encode(msg: Message) -> bytes:
    """Encode a message to msgpack bytes."""
    if type(msg) not in _TYPE_NAMES:
        raise TypeError(f"not a protocol message: {type(msg).__name__}")
    return _ENCODER.encode(msg)


def _typed(cls: type[Any], data: bytes | bytearray | memoryview) -> Any:
    """Decode ``data`` as ``cls`` (its fields and whole-message checks); errors of the tree only."""
    _decoding.on = True
    try:
        return _DECODERS[cls].decode(data)
    except msgspec.ValidationError as exc:
        raise _field_error(str(exc), data, cls) from None
    finally:
        _decoding.on = False


def _check_built(msg: Any) -> None:
    """Check a message built in Python with the decoder the far side runs (on its own bytes)."""
    try:
        data = _ENCODER.encode(msg)
    except (TypeError, ValueError, OverflowError) as exc:
        raise FieldTypeError(f"{type(msg).__name__} cannot be encoded: {exc}") from None
    _typed(type(msg), data)


def _head(data: Any, what: str, max_bytes: int) -> _Head:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise MalformedMessage(f"{what} must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise MessageTooLarge(f"{what} of {len(data)} bytes exceeds the limit of {max_bytes} bytes")
    if len(data) == 0:
        raise MalformedMessage(f"empty {what}")
    try:
        head = _HEAD.decode(data)
    except msgspec.ValidationError as exc:  # a DecodeError too: first
        raise MalformedMessage(f"{what} must be a msgpack map with string keys: {exc}") from None
    except msgspec.DecodeError as exc:
        raise MalformedMessage(f"not a msgpack {what}: {exc}") from None
    return head


def _check_version(v: Any) -> None:
    if v is None:
        raise MissingField("missing field 'v' (protocol version)", field="v")
    if type(v) is not int:
        raise FieldTypeError(f"field 'v' must be an int, got {type(v).__name__}", field="v")
    if v != PROTOCOL_VERSION:
        raise VersionMismatch(f"protocol version {v} is not supported; this side speaks {PROTOCOL_VERSION}",
                              field="v")


def decode(data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES, expect: type[Any] | None = None) -> Message:
    """Decode and validate one message; raises a :class:`~occdiff.shared.errors.ProtocolError`."""
    head = _head(data, "message", max_bytes)
    cls = _TYPES.get(head.type) if isinstance(head.type, str) else None
    if cls is None:
        raise MalformedMessage(f"unknown message type {head.type!r}; expected one of {sorted(_TYPES)}")
    _check_version(head.v)
    if expect is not None and cls is not expect:
        raise MalformedMessage(f"expected a {_TYPE_NAMES[expect]} message, got {head.type}")
    msg: Message = _typed(cls, data)
    return msg


def encode_batch(items: list[bytes] | tuple[bytes, ...], *, reply: bool = False) -> bytes:
    """Wrap encoded messages (requests, or with ``reply`` responses/errors) into one batch envelope."""
    if not all(isinstance(i, bytes | bytearray) for i in items):
        raise TypeError("batch items must be encoded messages (bytes)")
    # no limit on the count here: the envelope is a container, its receiver says how many it takes
    return _ENCODER.encode({"type": _BATCH_TYPES[reply].__struct_config__.tag, "v": PROTOCOL_VERSION,
                            "items": [bytes(i) for i in items]})


def decode_batch(data: bytes, *, reply: bool = False, max_bytes: int = MAX_MESSAGE_BYTES,
                 max_items: int = MAX_BATCH_ITEMS) -> list[bytes]:
    """Unwrap a batch envelope into its encoded items (each still to be :func:`decode`-d on its own)."""
    cls = _BATCH_TYPES[reply]
    head = _head(data, "batch", max_bytes)
    if head.type != cls.__struct_config__.tag:
        raise MalformedMessage(f"batch type must be {cls.__struct_config__.tag!r}, got {head.type!r}")
    _check_version(head.v)
    items: list[bytes] = _typed(cls, data).items
    if len(items) > max_items:
        raise FieldValueError(f"batch has {len(items)} items, the limit is {max_items}", field="items")
    return items


# ------------------------------------------------------------------------------------------ errors
# msgspec says what failed and where ("Expected `int` >= 1 - at `$.n_samples`"); the field's type says
# its limits. Only a message that failed comes here, so the offending value is read from its raw form.

_PATH = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[(\d+)\]")
_MISSING = object()


def _path(where: str) -> list[str | int]:
    return [name if name else int(index) for name, index in _PATH.findall(where)]


def _dotted(path: list[str | int], *, keep_index: bool = False) -> str:
    out = ""
    for p in path:
        if isinstance(p, int):
            out += f"[{p}]" if keep_index else ""
        else:
            out += f".{p}" if out else p
    return out


def _raw_at(raw: Any, path: Sequence[str | int]) -> Any:
    for p in path:
        try:
            raw = raw[p]
        except (KeyError, IndexError, TypeError):
            return _MISSING
    return raw


def _type_at(cls: type[Any], path: Sequence[str | int]) -> Any:
    t: Any = mi.type_info(cls)
    for p in path:
        t = _bare(t)
        if isinstance(t, mi.StructType | mi.DataclassType) and isinstance(p, str):
            t = next((f.type for f in t.fields if f.encode_name == p), None)
        elif isinstance(t, mi.TupleType) and isinstance(p, int) and p < len(t.item_types):
            t = t.item_types[p]
        elif isinstance(t, mi.VarTupleType | mi.ListType) and isinstance(p, int):
            t = t.item_type
        else:
            return None
    return _bare(t)


def _bare(t: Any) -> Any:
    """The one type a field holds, without its ``None`` / ``UNSET`` alternatives."""
    if isinstance(t, mi.Metadata):
        t = t.type
    if isinstance(t, mi.UnionType):
        kept = [x for x in t.types if not isinstance(x, mi.NoneType)]
        if len(kept) == 1:
            return _bare(kept[0])
    return t


_NOUNS: dict[type[Any], str] = {mi.StrType: "a string", mi.IntType: "an int", mi.FloatType: "a number", mi.BoolType: "a bool",
          mi.BytesType: "binary", mi.StructType: "a map", mi.DataclassType: "a map"}


def _noun(t: Any) -> str:
    t = _bare(t)
    if isinstance(t, mi.TupleType):
        kinds = {type(_bare(x)) for x in t.item_types}
        count = {3: "three"}.get(len(t.item_types), str(len(t.item_types)))
        return f"{count} ints" if kinds == {mi.IntType} else f"an array of {len(t.item_types)}"
    if isinstance(t, mi.VarTupleType | mi.ListType):
        return "a list of binaries" if isinstance(_bare(t.item_type), mi.BytesType) else "a list"
    if isinstance(t, mi.LiteralType):
        return f"one of {list(t.values)}"
    if isinstance(t, mi.UnionType):
        return " or ".join(_noun(x) for x in t.types if not isinstance(x, mi.NoneType))
    return _NOUNS.get(type(t), "another type")


def _number(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _field_error(text: str, data: bytes | bytearray | memoryview, cls: type[Any]) -> ProtocolError:
    what, sep, where = text.rpartition(" - at `")
    if not sep:
        what, where = text, "$"
    path = _path(where.rstrip("`"))
    raw = msgspec.msgpack.decode(data)
    name = _dotted(path)
    tag = cls.__struct_config__.tag or cls.__name__
    if m := re.fullmatch(r"Object missing required field `(.+)`", what):
        key = _dotted([*path, m[1]])
        return MissingField(f"missing field {key!r}", field=key)
    if m := re.fullmatch(r"Object contains unknown field `(.+)`", what):
        where_ = f"{name}.{m[1]!r}" if name else f"{m[1]!r} in {tag}"
        return UnknownField(f"unknown field {where_}", field=_dotted([*path, m[1]]))
    value = _raw_at(raw, path)
    if m := re.fullmatch(r"Expected `[^`]+`, got `(.+)`", what):
        if m[1] == "null" and not any(isinstance(p, int) for p in path):
            return MissingField(f"missing field {name!r}", field=name)
        whole = [p for p in path if isinstance(p, str)]
        shown = _raw_at(raw, whole) if len(whole) < len(path) else value
        got = repr(shown)[:80] if isinstance(shown, list | dict) else type(shown).__name__
        return FieldTypeError(f"field {name!r} must be {_noun(_type_at(cls, whole))}, got {got}", field=name)
    if re.fullmatch(r"Expected `array` of length \d+, got \d+", what):
        return FieldTypeError(f"field {name!r} must be {_noun(_type_at(cls, path))}, got {repr(value)[:80]}",
                              field=name)
    if path[:1] == ["geometry"] or not re.match(r"(Expected|Invalid|Object) ", what):
        # a value the geometry's own rules refuse (or a __post_init__ did): say it as CubeGeometry does
        if (err := _geometry_error(raw.get("geometry") if isinstance(raw, dict) else None)) is not None:
            return err
    t = _type_at(cls, path)
    if isinstance(value, float) and not math.isfinite(value):
        return FieldValueError(f"field {name!r} must be finite, got {value}", field=name)
    if isinstance(t, mi.IntType | mi.FloatType) and re.fullmatch(r"Expected `(int|float)` [<>]=? .+", what):
        return FieldValueError(f"field {name!r} = {_number(value)} is out of range [{_number(t.ge)}, "
                               f"{_number(t.le)}]", field=name)
    if m := re.fullmatch(r"Expected `(str|array)` of length <= (\d+)", what):
        unit = "characters long" if m[1] == "str" else "entries"
        size = len(value) if isinstance(value, str | list) else "?"
        verb = "is" if m[1] == "str" else "has"
        return FieldValueError(f"field {name!r} {verb} {size} {unit}, the limit is {m[2]}", field=name)
    if what.startswith("Expected `str` matching regex"):
        meta = _type_at_meta(cls, path)
        rule = meta.get("description", f"match {getattr(t, 'pattern', '?')}")
        return FieldValueError(f"field {name!r} must be {rule}, got {value!r}", field=name)
    if what.startswith("Invalid enum value") and isinstance(t, mi.LiteralType):
        return FieldValueError(f"field {name!r} = {value!r} is not one of {list(t.values)}", field=name)
    return (FieldValueError(f"field {name!r}: {what}", field=name) if name
            else FieldValueError(f"{tag}: {what}"))


def _type_at_meta(cls: type[Any], path: list[str | int]) -> dict[str, Any]:
    """The JSON-schema extras (``description``) of the field at ``path``."""
    t: Any = mi.type_info(cls)
    for p in path:
        if isinstance(t, mi.StructType) and isinstance(p, str):
            t = next((f.type for f in t.fields if f.encode_name == p), None)
        if isinstance(t, mi.UnionType):
            t = next((x for x in t.types if isinstance(x, mi.Metadata)), t)
    return dict(t.extra_json_schema or {}) if isinstance(t, mi.Metadata) else {}


def _geometry_error(geo: Any) -> FieldError | None:
    """The precise error of a geometry that msgspec typed but :class:`CubeGeometry` refused."""
    if not isinstance(geo, dict) or not {"shape", "voxel_size", "z_below"} <= set(geo):
        return None
    for key in ("voxel_size", "z_below"):
        x = geo[key]
        if isinstance(x, float) and not math.isfinite(x):
            return FieldValueError(f"field 'geometry.{key}' must be finite, got {x}", field=f"geometry.{key}")
    shape = geo["shape"]
    try:
        CubeGeometry(shape=tuple(shape) if isinstance(shape, list) else shape,
                     voxel_size=geo["voxel_size"], z_below=geo["z_below"])
    except GeometryError as exc:
        return FieldValueError(f"field 'geometry': {exc.message}", field=f"geometry.{exc.field}")
    except (TypeError, ValueError):
        return None
    return None


# ------------------------------------------------------------------------------------------ JSON Schema


def json_schemas(ref_template: str = "#/components/schemas/{name}") -> dict[str, Any]:
    """JSON Schemas of the messages and batch envelopes, from the same types the codec decodes with
    (msgpack ``bin`` fields appear as ``{"type": "string", "contentEncoding": "base64"}``, msgspec's
    JSON form of bytes). Keyed by type name; cross references use ``ref_template``."""
    types = (PredictRequest, PredictResponse, ErrorReply, PredictBatch, PredictBatchReply)
    _, components = msgspec.json.schema_components(types, ref_template=ref_template)
    return components
