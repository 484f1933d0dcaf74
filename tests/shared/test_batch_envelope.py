"""The HTTP batch envelope: items travel as the exact bytes of single messages."""

from __future__ import annotations

import msgpack
import pytest

from occdiff.shared.errors import (
    FieldTypeError,
    FieldValueError,
    MalformedMessage,
    UnknownField,
    VersionMismatch,
)
from occdiff.shared.protocol import decode_batch, encode_batch


def test_roundtrip_keeps_item_bytes():
    items = [b"\x81\xa1a\x01", b"", b"xyz"]
    assert decode_batch(encode_batch(items)) == items
    assert decode_batch(encode_batch(items, reply=True), reply=True) == items


@pytest.mark.parametrize(("body", "exc", "words"), [
    (b"\xc1", MalformedMessage, "not a msgpack batch"),
    (msgpack.packb([1, 2]), MalformedMessage, "must be a msgpack map"),
    (msgpack.packb({"type": "predict_batch_reply", "v": 1, "items": []}), MalformedMessage, "'predict_batch'"),
    (msgpack.packb({"type": "predict_batch", "v": 2, "items": []}), VersionMismatch, "version 2"),
    (msgpack.packb({"type": "predict_batch", "v": 1, "items": [1]}), FieldTypeError, "list of binaries"),
    (msgpack.packb({"type": "predict_batch", "v": 1, "items": [], "x": 1}), UnknownField, "'x'"),
    (msgpack.packb({"type": "predict_batch", "v": 1, "items": [b""] * 3}), FieldValueError, "limit is 2"),
])
def test_bad_envelopes_raise_precise_errors(body, exc, words):
    with pytest.raises(exc, match=words):
        decode_batch(body, max_items=2)
