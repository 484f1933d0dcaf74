"""HttpPredictor against httpx.MockTransport: wire format, headers, error mapping, never blocking."""

from __future__ import annotations

import json
import threading
import time

import httpx
import pytest
from transport_fakes import GEOMETRY, echo_response, make_request

from occdiff.client.transports import HttpPredictor, ModelInfo
from occdiff.client.transports.http import error_from_http
from occdiff.shared.errors import (
    DeadlineExceeded,
    FieldValueError,
    MessageTooLarge,
    ModelError,
    OccdiffError,
    Overloaded,
    ProtocolError,
    ServerInternal,
    ShuttingDown,
    TransportError,
    Unauthorized,
)
from occdiff.shared.protocol import CONTENT_TYPE, ErrorReply, PredictRequest, decode, encode

MODEL = {"model_id": "tiny-1", "geometry": GEOMETRY.to_dict(), "samplers": ["ddpm", "ddim"],
         "default_steps": 30, "max_steps": 200, "max_samples": 8, "value_encoding": {"occupied": 1.0}}


def echo_handler(seen: list[httpx.Request]):
    def handle(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        if request.url.path == "/v1/model":
            return httpx.Response(200, json=MODEL)
        req = decode(request.content, expect=PredictRequest)
        return httpx.Response(200, content=encode(echo_response(req)), headers={"content-type": CONTENT_TYPE})
    return handle


def predictor(handler, **kw) -> HttpPredictor:
    return HttpPredictor("http://server.test:8000", transport=httpx.MockTransport(handler), **kw)


def test_predict_roundtrip_headers_and_deadline():
    seen: list[httpx.Request] = []
    with predictor(echo_handler(seen), token="s3cret") as p:
        req = make_request(1, n_samples=3)
        resp = p.submit(req, timeout_s=4.0).result(timeout=5)
        assert resp.request_id == req.request_id and len(resp.samples) == 3
        assert (resp.occupied()[:, req.cube() == 2]).all()
        r = seen[0]
        assert r.method == "POST" and r.url.path == "/v1/predict"
        assert r.headers["content-type"] == CONTENT_TYPE and r.headers["accept"] == CONTENT_TYPE
        assert r.headers["authorization"] == "Bearer s3cret"
        sent = decode(r.content, expect=PredictRequest)
        # the server is told this side's budget, so it never computes what nobody waits for
        assert sent.deadline_s is not None and 3.0 < sent.deadline_s <= 4.0
        info = p.model_info()
        assert info == ModelInfo.from_dict(MODEL) and info.geometry == GEOMETRY and info.max_samples == 8


def test_submit_returns_at_once_and_runs_in_parallel():
    release = threading.Event()
    started = []

    def slow(request: httpx.Request) -> httpx.Response:
        started.append(time.monotonic())
        release.wait(5)
        return echo_handler([])(request)

    with predictor(slow, max_in_flight=4) as p:
        t0 = time.perf_counter()
        futs = [p.submit(make_request(i)) for i in range(4)]
        assert time.perf_counter() - t0 < 0.1, "submit must not wait on the network"
        deadline = time.monotonic() + 3
        while len(started) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(started) == 4 and not any(f.done() for f in futs)
        release.set()
        assert [f.result(5).request_id for f in futs] == [f"rob1-r{i}" for i in range(4)]


def reply(status: int, err: ErrorReply | None = None, **headers: str) -> httpx.Response:
    if err is None:
        return httpx.Response(status, text="plain failure", headers=headers)
    return httpx.Response(status, content=encode(err), headers={"content-type": CONTENT_TYPE, **headers})


@pytest.mark.parametrize(("response", "cls", "field"), [
    (reply(400, ErrorReply("bad_value", "field 'steps' = 0 is out of range", field="steps")), FieldValueError, "steps"),
    (reply(401, ErrorReply("unauthorized", "missing bearer token")), Unauthorized, None),
    (reply(401), Unauthorized, None),
    (reply(413), MessageTooLarge, None),
    (reply(422), ProtocolError, None),
    (reply(404, ErrorReply("no_such_code", "from a newer server")), ProtocolError, None),
    (reply(500), ServerInternal, None),
    (reply(504, ErrorReply("deadline_exceeded", "queued past its deadline")), DeadlineExceeded, None),
    (reply(503, ErrorReply("shutting_down", "draining")), ShuttingDown, None),
    (httpx.Response(400, json={"code": "missing_field", "message": "missing field 'free'", "field": "free"}),
     ProtocolError, "free"),
])
def test_error_statuses_map_to_the_tree(response, cls, field):
    with predictor(lambda r: response) as p:
        exc = p.submit(make_request()).exception(5)
    assert type(exc) is cls or (cls is ProtocolError and isinstance(exc, ProtocolError))
    assert exc.field == field
    if isinstance(response.headers.get("content-type"), str) and CONTENT_TYPE in response.headers["content-type"]:
        assert decode(response.content).message in exc.message or exc.message.endswith(decode(response.content).message)


def test_overloaded_carries_retry_after():
    body = ErrorReply("overloaded", "queue full", retry_after_s=0.25)
    exc = error_from_http(503, httpx.Headers({"content-type": CONTENT_TYPE, "retry-after": "1"}), encode(body))
    assert isinstance(exc, Overloaded) and exc.retry_after_s == 0.25
    exc = error_from_http(503, httpx.Headers({"retry-after": "3"}), b"busy")
    assert isinstance(exc, Overloaded) and exc.retry_after_s == 3.0
    exc = error_from_http(503, httpx.Headers({"retry-after": "Wed, 21 Oct 2015 07:28:00 GMT"}), b"")
    assert isinstance(exc, Overloaded) and exc.retry_after_s == 1.0


@pytest.mark.parametrize(("raised", "cls"), [
    (httpx.ConnectError("connection refused"), TransportError),
    (httpx.RemoteProtocolError("server disconnected"), TransportError),
    (httpx.ReadTimeout("timed out"), DeadlineExceeded),
])
def test_network_failures_become_tree_errors(raised, cls):
    def boom(request: httpx.Request) -> httpx.Response:
        raise raised

    with predictor(boom) as p:
        exc = p.submit(make_request()).exception(5)
        assert isinstance(exc, cls) and "server.test" in exc.message


def test_bad_answers_are_server_errors():
    wrong_id = lambda r: httpx.Response(200, content=encode(echo_response(  # noqa: E731
        decode(r.content), request_id="someone-else")), headers={"content-type": CONTENT_TYPE})
    garbage = lambda r: httpx.Response(200, content=b"\x93not msgpack")  # noqa: E731
    fewer = lambda r: httpx.Response(200, content=encode(echo_response(  # noqa: E731
        make_request(0, n_samples=1))), headers={"content-type": CONTENT_TYPE})
    for handler, field in ((wrong_id, "request_id"), (garbage, None), (fewer, "samples")):
        with predictor(handler) as p:
            exc = p.submit(make_request(0, n_samples=2)).exception(5)
        assert isinstance(exc, ServerInternal), exc
        if field:
            assert exc.field == field


def test_deadline_already_passed_is_never_sent():
    seen: list[httpx.Request] = []
    with predictor(echo_handler(seen)) as p:
        exc = p.submit(make_request(), timeout_s=0.0).exception(5)
    assert isinstance(exc, DeadlineExceeded) and not seen


def test_close_fails_in_flight_and_later_submits():
    release = threading.Event()

    def slow(request: httpx.Request) -> httpx.Response:
        release.wait(5)
        return httpx.Response(500)

    p = predictor(slow, max_in_flight=1)
    futs = [p.submit(make_request(i)) for i in range(3)]
    p.close()
    release.set()
    for f in futs:
        assert isinstance(f.exception(5), TransportError)
    assert isinstance(p.submit(make_request()).exception(1), TransportError)
    p.close()  # idempotent


@pytest.mark.parametrize("body", [
    [1, 2], {"geometry": GEOMETRY.to_dict()}, {"model_id": "m"}, {"model_id": "m", "geometry": {"shape": [4, 8]}},
    {"model_id": "m", "geometry": {"shape": [4, 8, 8], "voxel_size": -1, "z_below": 0.2}},
    {"model_id": "m", "geometry": GEOMETRY.to_dict(), "max_steps": "many"},
])
def test_bad_model_descriptions_raise_model_error(body):
    with pytest.raises(ModelError):
        ModelInfo.from_dict(body)
    with predictor(lambda r: httpx.Response(200, json=body)) as p, pytest.raises(ModelError):
        p.model_info()
    with predictor(lambda r: httpx.Response(200, text="<html>")) as p, pytest.raises(ServerInternal):
        p.model_info()


def test_constructor_validates():
    for kw in ({"url": "ftp://x"}, {"url": "http://x", "timeout_s": 0}, {"url": "http://x", "max_in_flight": 0}):
        with pytest.raises(ValueError):
            HttpPredictor(**kw)


def test_only_tree_errors_escape():
    def bug(request: httpx.Request) -> httpx.Response:
        raise KeyError("a bug in a transport")

    with predictor(bug) as p:
        exc = p.submit(make_request()).exception(5)
    assert isinstance(exc, OccdiffError)
    assert json.dumps(exc.message)  # a readable message
