"""Wire compatibility: the golden v1 messages (written by ``golden/generate.py`` from the codec as it stood
before msgspec) decode with today's codec and re-encode byte for byte."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from occdiff.shared.protocol import (
    ErrorReply,
    PredictRequest,
    PredictResponse,
    decode,
    decode_batch,
    encode,
    encode_batch,
)

GOLDEN = Path(__file__).resolve().parent / "golden"
FILES = sorted(GOLDEN.glob("*.msgpack"))
KINDS = {"request": PredictRequest, "response": PredictResponse, "error": ErrorReply}


def _generator():
    spec = importlib.util.spec_from_file_location("occdiff_golden_generate", GOLDEN / "generate.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_kind_has_golden_files():
    names = {f.name.split("_")[0] for f in FILES}
    assert names == {"request", "response", "error", "batch"}
    assert len(FILES) == 17


@pytest.mark.parametrize("path", [f for f in FILES if not f.name.startswith("batch")], ids=lambda p: p.stem)
def test_golden_message_roundtrips_byte_for_byte(path):
    data = path.read_bytes()
    msg = decode(data)
    assert type(msg) is KINDS[path.name.split("_")[0]]
    assert encode(msg) == data
    assert decode(encode(msg)) == msg


@pytest.mark.parametrize("path", [f for f in FILES if f.name.startswith("batch")], ids=lambda p: p.stem)
def test_golden_batch_roundtrips_byte_for_byte(path):
    data = path.read_bytes()
    reply = path.stem == "batch_reply"
    items = decode_batch(data, reply=reply)
    assert len(items) == 2
    assert encode_batch(items, reply=reply) == data
    for item in items:
        assert encode(decode(item)) == item


def test_todays_api_writes_the_golden_bytes():
    made = _generator().generate()
    assert sorted(made) == [f.name for f in FILES]
    for name, data in made.items():
        assert data == (GOLDEN / name).read_bytes(), name
