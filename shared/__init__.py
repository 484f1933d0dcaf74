"""occdiff.shared: the cube contract and wire protocol both sides speak (numpy and msgspec only)."""

from occdiff.shared.cube import (
    DEFAULT_GEOMETRY,
    FREE,
    OCCUPIED,
    UNKNOWN,
    CubeGeometry,
    from_bitplanes,
    pack_mask,
    to_bitplanes,
    unpack_mask,
)
from occdiff.shared.errors import OccdiffError
from occdiff.shared.protocol import (
    CONTENT_TYPE,
    PROTOCOL_VERSION,
    ErrorReply,
    PredictRequest,
    PredictResponse,
    Timings,
    decode,
    encode,
)

__all__ = [
    "CONTENT_TYPE",
    "DEFAULT_GEOMETRY",
    "FREE",
    "OCCUPIED",
    "PROTOCOL_VERSION",
    "UNKNOWN",
    "CubeGeometry",
    "ErrorReply",
    "OccdiffError",
    "PredictRequest",
    "PredictResponse",
    "Timings",
    "decode",
    "encode",
    "from_bitplanes",
    "pack_mask",
    "to_bitplanes",
    "unpack_mask",
]
