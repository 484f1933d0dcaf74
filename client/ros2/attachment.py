"""The attachment rmw_zenoh sends with every sample: the publisher's sequence number, the source
timestamp and the publisher's GID. Pure functions, no Zenoh.

Two layouts are on the wire (both read here, the current one written):

- **plain** (rmw_zenoh after its Jazzy 0.2.3 releases, and Kilted / Rolling): 33 bytes, Zenoh's
  serialization of ``(int64, int64, uint8[16])``: sequence number (little-endian), source time
  (nanoseconds since the epoch, little-endian), the length byte ``16`` and the 16 GID bytes;
- **labelled** (Jazzy up to 0.2.3): each field preceded by its name as a Zenoh-serialized string
  (LEB128 length, UTF-8): ``"sequence_number"`` int64, ``"source_timestamp"`` int64,
  ``"source_gid"`` then the GID as a length-prefixed byte string.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from occdiff.shared.errors import DataError

__all__ = ["GID_SIZE", "Attachment"]

GID_SIZE = 16
_PLAIN_SIZE = 8 + 8 + 1 + GID_SIZE
_LABELS = (b"sequence_number", b"source_timestamp", b"source_gid")


def _varint(b: bytes, i: int) -> tuple[int, int]:
    """A LEB128 unsigned int at ``b[i:]``: (value, next index)."""
    value, shift = 0, 0
    while True:
        if i >= len(b) or shift > 63:
            raise DataError("attachment ends inside a length", field="attachment")
        byte = b[i]
        value |= (byte & 0x7F) << shift
        i += 1
        if not byte & 0x80:
            return value, i
        shift += 7


def _chunk(b: bytes, i: int) -> tuple[bytes, int]:
    n, i = _varint(b, i)
    if i + n > len(b):
        raise DataError(f"attachment field of {n} bytes runs past the end ({len(b)} bytes)", field="attachment")
    return b[i:i + n], i + n


@dataclass(frozen=True)
class Attachment:
    """Attributes:
        sequence_number: the publisher's count, from 1, one per sample.
        source_timestamp_ns: when the publisher sent it, nanoseconds since the epoch.
        gid: the publisher's 16-byte GID.
    """

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def __post_init__(self) -> None:
        if len(self.gid) != GID_SIZE:
            raise DataError(f"a GID has {GID_SIZE} bytes, got {len(self.gid)}", field="gid")

    def encode(self) -> bytes:
        """The plain 33-byte layout."""
        return struct.pack("<qqB", self.sequence_number, self.source_timestamp_ns, GID_SIZE) + bytes(self.gid)

    def encode_labelled(self) -> bytes:
        """The labelled layout of Jazzy up to 0.2.3 (what older robots send; for tests)."""
        out = b""
        for label, value in zip(_LABELS, (struct.pack("<q", self.sequence_number),
                                          struct.pack("<q", self.source_timestamp_ns),
                                          bytes([GID_SIZE]) + bytes(self.gid)), strict=True):
            out += bytes([len(label)]) + label + value
        return out

    @staticmethod
    def decode(raw: bytes | bytearray | memoryview) -> Attachment:
        """Either layout; :class:`DataError` for anything else."""
        b = bytes(raw)
        if len(b) == _PLAIN_SIZE and b[16] == GID_SIZE:
            seq, ts = struct.unpack_from("<qq", b, 0)
            return Attachment(seq, ts, b[17:])
        if len(b) > 1 and b[1:1 + len(_LABELS[0])] == _LABELS[0]:
            return Attachment._decode_labelled(b)
        raise DataError(f"not an rmw_zenoh attachment ({len(b)} bytes: {b[:20].hex()}...)", field="attachment")

    @staticmethod
    def _decode_labelled(b: bytes) -> Attachment:
        i, got = 0, {}
        while i < len(b):
            label, i = _chunk(b, i)
            if label in (b"sequence_number", b"source_timestamp"):
                if i + 8 > len(b):
                    raise DataError(f"attachment field {label.decode()} is cut short", field="attachment")
                got[label], i = struct.unpack_from("<q", b, i)[0], i + 8
            elif label == b"source_gid":
                got[label], i = _chunk(b, i)
            else:
                raise DataError(f"attachment has an unknown field {label!r}", field="attachment")
        missing = [x.decode() for x in _LABELS if x not in got]
        if missing:
            raise DataError(f"attachment lacks {missing}", field="attachment")
        return Attachment(int(got[_LABELS[0]]), int(got[_LABELS[1]]), bytes(got[_LABELS[2]]))
