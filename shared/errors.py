"""The one error tree of occdiff.

Every error occdiff raises on purpose derives from :class:`OccdiffError`; transports translate
foreign errors into it at the boundary (``raise ... from None``), and turn it into an HTTP status
or a Zenoh :class:`~occdiff.shared.protocol.ErrorReply` only at the edge::

    OccdiffError
    ├── GeometryError              a cube geometry or origin that cannot be
    ├── ProtocolError              a message that cannot be decoded (HTTP 400/413)
    │   ├── MessageTooLarge        the encoded message is over the size limit (413)
    │   ├── BodyTimeout            an HTTP body that did not arrive in time (408)
    │   ├── MalformedMessage       not msgpack, not a map, or an unknown message type
    │   ├── VersionMismatch        the message speaks another protocol version
    │   └── FieldError             one field is wrong; ``.field`` names it
    │       ├── MissingField
    │       ├── UnknownField
    │       ├── FieldTypeError
    │       ├── FieldValueError    out of range or not finite
    │       ├── ShapeMismatch      a bit-plane whose length does not match the cube shape
    │       └── ConflictingVoxels  a voxel marked both occupied and free
    ├── ServiceError               the request was fine but could not be served
    │   ├── Overloaded             queue full, load shed; ``.retry_after_s`` (HTTP 503)
    │   ├── DeadlineExceeded       the request's deadline passed before it was computed (504)
    │   ├── ShuttingDown           the server is draining and takes no new work (503)
    │   ├── Unauthorized           missing or wrong bearer token (401)
    │   └── ServerInternal         a bug on the server side (500)
    ├── TransportError             no server could be reached or it stopped answering
    │   └── NoServerAvailable
    ├── ModelError                 a model directory that is missing, incomplete or mismatched
    ├── ConfigError                a configuration value out of range (sensor model, frontier settings, ...)
    └── DataError                  a world, map file, dataset shard or recording that cannot be read

Each error carries a stable machine-readable ``code`` used on the wire.
"""

from __future__ import annotations

__all__ = [
    "BodyTimeout",
    "ConfigError",
    "ConflictingVoxels",
    "DataError",
    "DeadlineExceeded",
    "FieldError",
    "FieldTypeError",
    "FieldValueError",
    "GeometryError",
    "MalformedMessage",
    "MessageTooLarge",
    "MissingField",
    "ModelError",
    "NoServerAvailable",
    "OccdiffError",
    "Overloaded",
    "ProtocolError",
    "ServerInternal",
    "ServiceError",
    "ShapeMismatch",
    "ShuttingDown",
    "TransportError",
    "Unauthorized",
    "UnknownField",
    "VersionMismatch",
    "error_for_code",
]


class OccdiffError(Exception):
    """Base of every error occdiff raises on purpose."""

    code = "error"
    http_status = 500

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class GeometryError(OccdiffError, ValueError):
    code = "bad_geometry"
    http_status = 400


class ProtocolError(OccdiffError):
    code = "bad_message"
    http_status = 400


class MessageTooLarge(ProtocolError):
    code = "too_large"
    http_status = 413


class BodyTimeout(ProtocolError):
    code = "body_timeout"
    http_status = 408


class MalformedMessage(ProtocolError):
    code = "malformed"


class VersionMismatch(ProtocolError):
    code = "bad_version"


class FieldError(ProtocolError):
    code = "bad_field"


class MissingField(FieldError):
    code = "missing_field"


class UnknownField(FieldError):
    code = "unknown_field"


class FieldTypeError(FieldError):
    code = "bad_type"


class FieldValueError(FieldError):
    code = "bad_value"


class ShapeMismatch(FieldError):
    code = "shape_mismatch"


class ConflictingVoxels(FieldError):
    code = "conflicting_voxels"


class ServiceError(OccdiffError):
    code = "service_error"
    http_status = 503


class Overloaded(ServiceError):
    code = "overloaded"
    http_status = 503

    def __init__(self, message: str, *, retry_after_s: float = 1.0, field: str | None = None) -> None:
        super().__init__(message, field=field)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(ServiceError):
    code = "deadline_exceeded"
    http_status = 504


class ShuttingDown(ServiceError):
    code = "shutting_down"
    http_status = 503


class Unauthorized(ServiceError):
    code = "unauthorized"
    http_status = 401


class ServerInternal(ServiceError):
    code = "internal"
    http_status = 500


class TransportError(OccdiffError):
    code = "transport"


class NoServerAvailable(TransportError):
    code = "no_server"


class ModelError(OccdiffError):
    code = "bad_model"


class ConfigError(OccdiffError, ValueError):
    code = "bad_config"
    http_status = 400


class DataError(OccdiffError):
    code = "bad_data"


def _all_subclasses(cls: type[OccdiffError]) -> list[type[OccdiffError]]:
    out: list[type[OccdiffError]] = [cls]
    for sub in cls.__subclasses__():
        out.extend(_all_subclasses(sub))
    return out


def error_for_code(code: str) -> type[OccdiffError]:
    """The error class whose wire ``code`` is ``code`` (:class:`OccdiffError` when unknown)."""
    for cls in _all_subclasses(OccdiffError):
        if cls.code == code:
            return cls
    return OccdiffError
