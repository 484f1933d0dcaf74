import math

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from msgspec import UNSET

from occdiff.shared import errors as E
from occdiff.shared.cube import FREE, OCCUPIED, CubeGeometry, pack_mask
from occdiff.shared.protocol import (
    MAX_MESSAGE_BYTES,
    ErrorReply,
    PredictRequest,
    PredictResponse,
    Timings,
    decode,
    encode,
    error_reply_from_exception,
)

SMALL = CubeGeometry(shape=(3, 4, 4), voxel_size=0.1, z_below=0.1)


def _request(**kw):
    cube = np.zeros(SMALL.shape, np.uint8)
    cube[0] = FREE
    cube[1, 0, 0] = OCCUPIED
    base = dict(request_id="r-1", robot_id="spot.1", geometry=SMALL, origin=(1, -2, 3))
    base.update(kw)
    return PredictRequest.from_cube(cube, **base)


def _raw(msg):
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(raw):
    return msgpack.packb(raw, use_bin_type=True)


ids = st.from_regex(r"\A[A-Za-z0-9_.\-]{1,20}\Z")


@st.composite
def requests(draw):
    shape = (draw(st.integers(1, 5)), draw(st.integers(1, 6)), draw(st.integers(1, 6)))
    geom = CubeGeometry(shape=shape, voxel_size=draw(st.sampled_from([0.05, 0.1, 0.2])), z_below=0.0)
    n = math.prod(shape)
    vals = draw(st.lists(st.sampled_from([0, 1, 2]), min_size=n, max_size=n))
    cube = np.array(vals, np.uint8).reshape(shape)
    return PredictRequest.from_cube(
        cube, request_id=draw(ids), robot_id=draw(ids), geometry=geom,
        origin=tuple(draw(st.integers(-1000, 1000)) for _ in range(3)),
        n_samples=draw(st.integers(1, 16)), steps=draw(st.none() | st.integers(1, 1000)),
        sampler=draw(st.none() | st.sampled_from(["ddpm", "ddim", "dpmsolver"])),
        seed=draw(st.none() | st.integers(0, 2**63 - 1)),
        deadline_s=draw(st.none() | st.floats(0, 3600, allow_nan=False)),
        probability=draw(st.booleans()),
    )


@given(requests())
@settings(max_examples=80, deadline=None)
def test_request_roundtrip(req):
    back = decode(encode(req))
    assert back == req
    np.testing.assert_array_equal(back.cube(), req.cube())


@given(st.integers(0, 16), st.integers(1, 5))
@settings(max_examples=30, deadline=None)
def test_response_roundtrip(n_samples, nz):
    geom = CubeGeometry(shape=(nz, 4, 4), voxel_size=0.1, z_below=0.0)
    rng = np.random.default_rng(n_samples)
    masks = rng.random((n_samples, *geom.shape)) < 0.3
    resp = PredictResponse.from_masks(
        masks, request_id="a", robot_id="b", model_id="occdiff-cpu@1", geometry=geom, origin=(0, 0, 0),
        timings=Timings(queued_s=0.01, compute_s=1.5, batch_size=8, steps=30), sampler="ddim")
    back = decode(encode(resp))
    assert back == resp
    np.testing.assert_array_equal(back.occupied(), masks)


def test_error_roundtrip_and_exception():
    exc = E.Overloaded("queue full", retry_after_s=2.5)
    reply = error_reply_from_exception(exc, request_id="r", robot_id="x")
    back = decode(encode(reply))
    assert back == reply
    again = back.to_exception()
    assert isinstance(again, E.Overloaded) and again.retry_after_s == 2.5
    assert isinstance(ErrorReply(code="nonsense", message="m").to_exception(), E.OccdiffError)


def _mutate(**changes):
    raw = _raw(_request())
    for key, value in changes.items():
        if value is _DELETE:
            del raw[key]
        else:
            raw[key] = value
    return _pack(raw)


_DELETE = object()
_conflict = pack_mask(np.ones(SMALL.shape, bool))

BAD = [
    ("version", _mutate(v=2), E.VersionMismatch, "v", "version 2 is not supported"),
    ("version type", _mutate(v="1"), E.FieldTypeError, "v", "must be an int"),
    ("no version", _mutate(v=_DELETE), E.MissingField, "v", "missing field 'v'"),
    ("missing robot", _mutate(robot_id=_DELETE), E.MissingField, "robot_id", "missing field 'robot_id'"),
    ("extra field", _mutate(colour="red"), E.UnknownField, "colour", "unknown field 'colour'"),
    ("robot id type", _mutate(robot_id=7), E.FieldTypeError, "robot_id", "must be a string"),
    ("robot id chars", _mutate(robot_id="a/b"), E.FieldValueError, "robot_id", "must be 1-128 characters"),
    ("bitplane short", _mutate(occupied=b"\x00"), E.ShapeMismatch, "occupied", "has 1 bytes"),
    ("bitplane type", _mutate(free="abc"), E.FieldTypeError, "free", "must be binary"),
    ("both bits", _mutate(occupied=_conflict, free=_conflict), E.ConflictingVoxels, "occupied",
     "marked both occupied and free"),
    ("nan deadline", _mutate(deadline_s=float("nan")), E.FieldValueError, "deadline_s", "must be finite"),
    ("inf voxel", _mutate(geometry={"shape": [3, 4, 4], "voxel_size": float("inf"), "z_below": 0.1}),
     E.FieldValueError, "geometry.voxel_size", "must be finite"),
    ("samples 0", _mutate(n_samples=0), E.FieldValueError, "n_samples", "out of range [1, 16]"),
    ("samples 17", _mutate(n_samples=17), E.FieldValueError, "n_samples", "out of range [1, 16]"),
    ("samples bool", _mutate(n_samples=True), E.FieldTypeError, "n_samples", "must be an int"),
    ("steps 0", _mutate(steps=0), E.FieldValueError, "steps", "out of range [1, 1000]"),
    ("steps 5000", _mutate(steps=5000), E.FieldValueError, "steps", "out of range [1, 1000]"),
    ("sampler", _mutate(sampler="euler"), E.FieldValueError, "sampler", "is not one of"),
    ("negative seed", _mutate(seed=-1), E.FieldValueError, "seed", "out of range"),
    ("origin floats", _mutate(origin=[0.5, 0, 0]), E.FieldTypeError, "origin", "three ints"),
    ("shape", _mutate(geometry={"shape": [0, 4, 4], "voxel_size": 0.1, "z_below": 0.0}), E.FieldValueError,
     "geometry.shape", "entries must be >= 1"),
    ("geometry extra", _mutate(geometry={"shape": [3, 4, 4], "voxel_size": 0.1, "z_below": 0.1, "x": 1}),
     E.UnknownField, "geometry.x", "unknown field geometry.'x'"),
    ("not a map", _pack([1, 2, 3]), E.MalformedMessage, None, "must be a msgpack map"),
    ("unknown type", _pack({"type": "hello", "v": 1}), E.MalformedMessage, None, "unknown message type"),
    ("garbage", b"\xc1\xc1\xc1", E.MalformedMessage, None, "not a msgpack message"),
    ("empty", b"", E.MalformedMessage, None, "empty message"),
]


@pytest.mark.parametrize(("name", "data", "exc", "field", "text"), BAD, ids=[b[0] for b in BAD])
def test_bad_messages_get_precise_errors(name, data, exc, field, text):
    with pytest.raises(exc) as info:
        decode(data)
    assert type(info.value) is exc
    assert text in info.value.message
    if field is not None:
        assert info.value.field == field


def test_size_limit():
    big = _pack({"type": "predict_request", "v": 1, "pad": b"x" * 2000})
    with pytest.raises(E.MessageTooLarge, match="exceeds the limit of 1000 bytes"):
        decode(big, max_bytes=1000)
    with pytest.raises(E.MessageTooLarge):
        decode(b"\x00" * (MAX_MESSAGE_BYTES + 1))


def test_expect_type():
    with pytest.raises(E.MalformedMessage, match="expected a predict_response"):
        decode(encode(_request()), expect=PredictResponse)


@given(st.binary(max_size=300))
@settings(max_examples=400, deadline=None)
def test_random_bytes_only_raise_from_the_tree(data):
    try:
        decode(data)
    except E.ProtocolError:
        pass


@given(st.dictionaries(st.sampled_from(["type", "v", "request_id", "robot_id", "geometry", "origin", "occupied",
                                        "free", "n_samples", "steps", "seed", "deadline_s", "sampler", "x"]),
                       st.none() | st.integers(-2**63, 2**63 - 1) | st.floats() | st.text(max_size=5) | st.binary(max_size=5)
                       | st.lists(st.integers(-2**40, 2**40), max_size=4)))
@settings(max_examples=300, deadline=None)
def test_random_maps_only_raise_from_the_tree(raw):
    raw.setdefault("type", "predict_request")
    try:
        decode(_pack(raw))
    except E.ProtocolError:
        pass


# ------------------------------------------------------------------------------------------ probability

# encode() of these messages before the optional fields existed: a message that does not use them must
# stay byte for byte the same, so that readers of protocol v1 without them are unaffected
_GOLDEN_REQUEST_DEFAULTS = (
    "8da474797065af707265646963745f72657175657374aa726571756573745f6964a3722d31a8726f626f745f6964a673706f742e31"
    "a867656f6d6574727983a5736861706593030404aa766f78656c5f73697a65cb3fb999999999999aa77a5f62656c6f77cb3fb99999"
    "9999999aa66f726967696e9301fe03a86f63637570696564c406000080000000a466726565c406ffff00000000a96e5f73616d706c"
    "657301a57374657073c0a773616d706c6572c0a473656564c0aa646561646c696e655f73c0a17601")
_GOLDEN_REQUEST = (
    "8da474797065af707265646963745f72657175657374aa726571756573745f6964a3722d31a8726f626f745f6964a673706f742e31"
    "a867656f6d6574727983a5736861706593030404aa766f78656c5f73697a65cb3fb999999999999aa77a5f62656c6f77cb3fb99999"
    "9999999aa66f726967696e9301fe03a86f63637570696564c406000080000000a466726565c406ffff00000000a96e5f73616d706c"
    "657303a5737465707302a773616d706c6572a46464696da47365656407aa646561646c696e655f73cb3ff8000000000000a17601")
_GOLDEN_RESPONSE = (
    "8aa474797065b0707265646963745f726573706f6e7365aa726571756573745f6964a3722d31a8726f626f745f6964a673706f742e"
    "31a86d6f64656c5f6964ab6f6363646966662d637075a867656f6d6574727983a5736861706593030404aa766f78656c5f73697a65"
    "cb3fb999999999999aa77a5f62656c6f77cb3fb999999999999aa66f726967696e9301fe03a773616d706c657392c4060000ffff00"
    "00c40600000000000fa774696d696e677384a87175657565645f73cb3fd0000000000000a9636f6d707574655f73cb3fe000000000"
    "0000aa62617463685f73697a6502a5737465707302a773616d706c6572a46464696da17601")


def _golden_response(**kw):
    masks = np.zeros((2, *SMALL.shape), bool)
    masks[0, 1] = True
    masks[1, 2, 3] = True
    return PredictResponse.from_masks(
        masks, request_id="r-1", robot_id="spot.1", model_id="occdiff-cpu", geometry=SMALL, origin=(1, -2, 3),
        timings=Timings(queued_s=0.25, compute_s=0.5, batch_size=2, steps=2), sampler="ddim", **kw)


def test_messages_without_probability_encode_as_before():
    assert encode(_request()).hex() == _GOLDEN_REQUEST_DEFAULTS
    req = _request(n_samples=3, steps=2, sampler="ddim", seed=7, deadline_s=1.5)
    assert encode(req).hex() == _GOLDEN_REQUEST
    assert encode(_golden_response()).hex() == _GOLDEN_RESPONSE
    assert decode(bytes.fromhex(_GOLDEN_REQUEST)) == req  # and old bytes decode to probability off
    assert decode(bytes.fromhex(_GOLDEN_RESPONSE)).probability is UNSET  # unset: never written


def test_probability_roundtrip():
    req = _request(probability=True)
    assert _raw(req)["probability"] is True
    assert decode(encode(req)) == req
    p = np.linspace(0.0, 1.0, math.prod(SMALL.shape)).reshape(SMALL.shape)
    resp = _golden_response(probability=p)
    assert len(resp.probability) == p.size
    back = decode(encode(resp))
    assert back == resp
    got = back.probability_cube()
    assert got.shape == SMALL.shape and got.dtype == np.float32
    assert np.abs(got - p).max() <= 0.5 / 255 + 1e-7  # round to the nearest of 256 levels
    assert got[0, 0, 0] == 0.0 and got[-1, -1, -1] == 1.0  # the ends are exact
    assert _golden_response().probability_cube() is None


def _mutate_response(**changes):
    raw = _raw(_golden_response())
    raw.update(changes)
    return _pack(raw)


BAD_PROBABILITY = [
    ("request int", _mutate(probability=1), E.FieldTypeError, "must be a bool"),
    ("request str", _mutate(probability="yes"), E.FieldTypeError, "must be a bool"),
    ("reply short", _mutate_response(probability=bytes(47)), E.ShapeMismatch, "has 47 bytes"),
    ("reply long", _mutate_response(probability=bytes(49)), E.ShapeMismatch, "needs 48"),
    ("reply list", _mutate_response(probability=[0] * 48), E.FieldTypeError, "must be binary"),
    ("reply str", _mutate_response(probability="x" * 48), E.FieldTypeError, "must be binary"),
]


@pytest.mark.parametrize(("name", "data", "exc", "text"), BAD_PROBABILITY, ids=[b[0] for b in BAD_PROBABILITY])
def test_bad_probability_fields_get_precise_errors(name, data, exc, text):
    with pytest.raises(exc) as info:
        decode(data)
    assert type(info.value) is exc and info.value.field == "probability"
    assert text in info.value.message


def test_probability_values_must_be_probabilities():
    for bad in (np.full(SMALL.shape, 1.5), np.full(SMALL.shape, -0.1), np.full(SMALL.shape, np.nan)):
        with pytest.raises(E.FieldValueError, match=r"\[0, 1\]"):
            _golden_response(probability=bad)


# ------------------------------------------------------------------------------------------ built messages


BAD_BUILT = [
    (dict(steps=5000), E.FieldValueError, "steps", "out of range [1, 1000]"),
    (dict(n_samples=0), E.FieldValueError, "n_samples", "out of range [1, 16]"),
    (dict(sampler="euler"), E.FieldValueError, "sampler", "is not one of"),
    (dict(robot_id="a/b"), E.FieldValueError, "robot_id", "must be 1-128 characters"),
    (dict(deadline_s=float("inf")), E.FieldValueError, "deadline_s", "must be finite"),
    (dict(occupied=b"\x00"), E.ShapeMismatch, "occupied", "has 1 bytes"),
    (dict(occupied=_conflict, free=_conflict), E.ConflictingVoxels, "occupied", "marked both"),
    (dict(seed=1.5), E.FieldTypeError, "seed", "must be an int"),
]


@pytest.mark.parametrize(("changes", "exc", "field", "text"), BAD_BUILT, ids=[str(b[0])[:30] for b in BAD_BUILT])
def test_a_message_cannot_be_built_invalid(changes, exc, field, text):
    # the same error the far side's decoder would raise: a built message needs no further check
    with pytest.raises(exc) as info:
        msgspec.structs.replace(_request(), **changes)
    assert type(info.value) is exc and info.value.field == field and text in info.value.message
    with pytest.raises(exc):
        decode(_mutate(**{k: v for k, v in changes.items()}))


def test_built_responses_and_errors_are_checked_too():
    with pytest.raises(E.ShapeMismatch, match=r"samples\[1\]"):
        msgspec.structs.replace(_golden_response(), samples=(bytes(6), bytes(5)))
    with pytest.raises(E.FieldValueError, match="limit is 16"):
        msgspec.structs.replace(_golden_response(), samples=(bytes(6),) * 17)
    with pytest.raises(E.FieldValueError, match="queued_s"):
        Timings(queued_s=-1.0, compute_s=0.0, batch_size=1, steps=1)
    with pytest.raises(E.FieldValueError, match="retry_after_s"):
        ErrorReply(code="overloaded", message="m", retry_after_s=-2.0)
    long = error_reply_from_exception(E.ServerInternal("x" * 5000, field="f" * 300))  # cut to fit, never refused
    assert len(long.message) == 4096 and len(long.field) == 256 and decode(encode(long)) == long


def test_within_cuts_the_deadline_to_the_budget_and_the_protocol_limit():
    req = _request()
    assert req.within(2.0).deadline_s == 2.0
    assert req.within(1e9).deadline_s == 3600.0 and req.within(-1.0).deadline_s == 0.0
    short = _request(deadline_s=0.5)
    assert short.within(2.0) is short
    assert _request(deadline_s=3.0).within(2.0).deadline_s == 2.0


def test_decoding_unpacks_no_plane(monkeypatch):
    # the planes are checked packed; only masks()/cube()/occupied() unpack them, once per call
    import numpy

    calls = []
    real = numpy.unpackbits
    monkeypatch.setattr(numpy, "unpackbits", lambda *a, **k: calls.append(1) or real(*a, **k))
    req = decode(encode(_request()))
    resp = decode(encode(_golden_response()))
    assert calls == []
    req.masks()
    assert len(calls) == 2  # occupied and free
    resp.occupied()
    assert len(calls) == 3  # every sample in one call
