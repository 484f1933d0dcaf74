"""The HTTP front-end: httpx against the ASGI app (fake engine), and a real uvicorn on loopback."""

from __future__ import annotations

import asyncio
import base64
import threading
import time

import httpx
import msgpack
import numpy as np
import pytest
from server_fakes import SMALL_GEOMETRY, FakeEngine, make_request, make_stack

from occdiff.server.http_app import create_app
from occdiff.shared.cube import CubeGeometry
from occdiff.shared.protocol import (
    CONTENT_TYPE,
    ErrorReply,
    PredictResponse,
    decode,
    decode_batch,
    encode,
    encode_batch,
)

MSGPACK = {"content-type": CONTENT_TYPE}


@pytest.fixture
def stack():
    engine, batcher, service = make_stack()
    yield engine, batcher, service
    engine.release()
    batcher.close(timeout_s=5)


def call(app, method: str, path: str, **kw) -> httpx.Response:
    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as c:
            return await c.request(method, path, **kw)
    return asyncio.run(go())


def call_many(app, requests: list[tuple[str, str, dict]]) -> list[httpx.Response]:
    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as c:
            return await asyncio.gather(*(c.request(m, p, **kw) for m, p, kw in requests))
    return asyncio.run(go())


def error_of(resp: httpx.Response) -> ErrorReply:
    assert resp.headers["content-type"].startswith(CONTENT_TYPE)
    msg = decode(resp.content)
    assert isinstance(msg, ErrorReply)
    return msg


def test_predict_returns_the_samples_of_this_request(stack):
    _, _, service = stack
    app = create_app(service)
    req = make_request("abc", "r7", n_samples=3, steps=5)
    resp = call(app, "POST", "/v1/predict", content=encode(req), headers=MSGPACK)
    assert resp.status_code == 200, resp.content
    out = decode(resp.content)
    assert isinstance(out, PredictResponse)
    assert (out.request_id, out.robot_id, out.model_id, out.origin) == ("abc", "r7", "fake-model", (1, 2, 3))
    occ = out.occupied()
    assert occ.shape == (3, *SMALL_GEOMETRY.shape)
    observed = req.cube() == 2
    assert np.all(occ[:, observed])  # observed occupied voxels are kept in every sample
    assert out.timings.steps == 5 and out.timings.batch_size == 3


def test_model_health_ready_and_metrics(stack):
    _, _, service = stack
    app = create_app(service)
    info = call(app, "GET", "/v1/model").json()
    assert info["model_id"] == "fake-model"
    assert CubeGeometry.from_dict(info["geometry"]) == SMALL_GEOMETRY
    assert info["value_encoding"] == {"occupied": 1.0, "free": -1.0}
    assert info["samplers"] == ["ddpm", "ddim", "dpmsolver"]
    assert (info["default_steps"], info["max_steps"], info["max_samples"]) == (30, 100, 16)
    assert call(app, "GET", "/healthz").json() == {"status": "ok"}
    assert call(app, "GET", "/readyz").status_code == 200
    call(app, "POST", "/v1/predict", content=encode(make_request()), headers=MSGPACK)
    call(app, "POST", "/v1/predict", content=b"\xc1", headers=MSGPACK)
    text = call(app, "GET", "/metrics").text
    assert 'occdiff_requests_total{outcome="ok",transport="http"} 1.0' in text
    assert 'occdiff_requests_total{outcome="bad_request",transport="http"} 1.0' in text
    assert "occdiff_batch_samples_bucket" in text and "occdiff_queue_depth" in text
    assert "occdiff_samples_total 1.0" in text


def test_readyz_is_503_until_warm_and_while_draining():
    engine, batcher, service = make_stack(ready=False)
    try:
        app = create_app(service)
        r = call(app, "GET", "/readyz")
        assert r.status_code == 503 and r.json()["reason"] == "warming up"
        service.mark_ready()
        assert call(app, "GET", "/readyz").status_code == 200
        service.begin_drain()
        assert call(app, "GET", "/readyz").status_code == 503
        resp = call(app, "POST", "/v1/predict", content=encode(make_request()), headers=MSGPACK)
        assert resp.status_code == 503 and resp.headers["retry-after"] == "1"
        assert error_of(resp).code == "shutting_down"
    finally:
        batcher.close(timeout_s=5)


@pytest.mark.parametrize(("body", "headers", "status", "code", "words"), [
    (b"\xc1", MSGPACK, 400, "malformed", "not a msgpack message"),
    (b"", MSGPACK, 400, "malformed", "empty message"),
    (msgpack.packb({"type": "predict_request", "v": 9}), MSGPACK, 400, "bad_version", "version 9"),
    (encode(make_request(geometry=CubeGeometry())), MSGPACK, 400, "bad_geometry", "shape [3, 4, 4]"),
    (encode(make_request(steps=101)), MSGPACK, 400, "bad_value", "maximum of 100"),
    (encode(make_request()), {"content-type": "application/json"}, 400, "malformed", "Content-Type must be"),
    (encode(make_request()), {**MSGPACK, "content-length": "99999999999"}, 413, "too_large", "exceeds the limit"),
])
def test_malformed_requests_get_precise_4xx(stack, body, headers, status, code, words):
    app = create_app(stack[2])
    resp = call(app, "POST", "/v1/predict", content=body, headers=headers)
    assert resp.status_code == status
    err = error_of(resp)
    assert err.code == code and words in err.message, err


def test_a_body_over_the_limit_is_413_even_without_content_length(stack):
    app = create_app(stack[2], max_body_bytes=2048)

    async def chunks():
        for _ in range(5):
            yield b"\x00" * 1000

    resp = call(app, "POST", "/v1/predict", content=chunks(), headers=MSGPACK)
    assert resp.status_code == 413 and error_of(resp).code == "too_large"


def test_unknown_paths_and_methods_are_4xx(stack):
    app = create_app(stack[2])
    r = call(app, "GET", "/v2/nothing")
    assert r.status_code == 404 and "no such path" in r.json()["message"]
    r = call(app, "GET", "/v1/predict")
    assert r.status_code == 405 and error_of(r).code == "malformed"


def test_bearer_token_guards_v1_only(stack):
    app = create_app(stack[2], api_token="s3cret")
    body = encode(make_request())
    r = call(app, "POST", "/v1/predict", content=body, headers=MSGPACK)
    assert r.status_code == 401 and error_of(r).code == "unauthorized" and r.headers["www-authenticate"] == "Bearer"
    r = call(app, "POST", "/v1/predict", content=body, headers={**MSGPACK, "authorization": "Bearer wrong"})
    assert r.status_code == 401
    r = call(app, "POST", "/v1/predict", content=body, headers={**MSGPACK, "authorization": "Bearer s3cret"})
    assert r.status_code == 200
    assert call(app, "GET", "/v1/model").status_code == 401
    assert call(app, "GET", "/healthz").status_code == 200
    assert "bearer" in call(app, "GET", "/openapi.json").json()["components"]["securitySchemes"]


def test_overload_sheds_with_503_and_retry_after():
    engine, batcher, service = make_stack(max_batch_samples=1, max_queue_samples=2)
    try:
        app = create_app(service)
        engine.hold()
        threading.Timer(0.5, engine.release).start()

        async def go():
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as c:
                def post(i):
                    return c.post("/v1/predict", content=encode(make_request(f"q{i}", "r1")), headers=MSGPACK)
                first = asyncio.ensure_future(post(0))
                # the first one in the engine before the rest arrive (else the queue holds it and one fewer)
                assert await asyncio.get_running_loop().run_in_executor(None, engine.started.wait, 5)
                return [*await asyncio.gather(*(post(i) for i in range(1, 6))), await first]

        resps = asyncio.run(go())
        codes = sorted(r.status_code for r in resps)
        assert codes.count(200) == 3 and codes.count(503) == 3, codes  # 1 running + 2 queued, 3 shed
        for r in resps:
            if r.status_code == 503:
                err = error_of(r)
                assert err.code == "overloaded" and err.retry_after_s > 0
                assert int(r.headers["retry-after"]) >= 1
            else:
                assert isinstance(decode(r.content), PredictResponse)
        ids = {decode(r.content).request_id for r in resps if r.status_code == 200}
        assert len(ids) == 3
    finally:
        engine.release()
        batcher.close(timeout_s=5)


def test_a_passed_deadline_is_504(stack):
    engine, _, service = stack
    app = create_app(service)
    engine.hold()
    threading.Timer(0.6, engine.release).start()
    resps = call_many(app, [
        ("POST", "/v1/predict", {"content": encode(make_request("slow", "a")), "headers": MSGPACK}),
        ("POST", "/v1/predict", {"content": encode(make_request("late", "b", deadline_s=0.1, steps=7)),
                                 "headers": MSGPACK}),
    ])
    assert resps[0].status_code == 200
    assert resps[1].status_code == 504 and error_of(resps[1]).code == "deadline_exceeded"


def test_batch_items_succeed_or_fail_on_their_own(stack):
    app = create_app(stack[2])
    items = [encode(make_request("ok1")), b"garbage", encode(make_request("ok2", n_samples=2)),
             encode(make_request("geo", geometry=CubeGeometry()))]
    resp = call(app, "POST", "/v1/predict/batch", content=encode_batch(items), headers=MSGPACK)
    assert resp.status_code == 200
    out = [decode(b) for b in decode_batch(resp.content, reply=True)]
    assert isinstance(out[0], PredictResponse) and out[0].request_id == "ok1"
    assert isinstance(out[1], ErrorReply) and out[1].code == "malformed"
    assert isinstance(out[2], PredictResponse) and len(out[2].samples) == 2
    assert isinstance(out[3], ErrorReply) and out[3].code == "bad_geometry" and out[3].request_id == "geo"


def test_a_bad_batch_envelope_is_400(stack):
    app = create_app(stack[2], max_batch_items=2)
    resp = call(app, "POST", "/v1/predict/batch", content=encode_batch([b"a", b"b", b"c"]), headers=MSGPACK)
    assert resp.status_code == 400 and "limit is 2" in error_of(resp).message


def test_json_debug_form(stack):
    app = create_app(stack[2])
    occ = base64.b64encode(make_request().occupied).decode()
    r = call(app, "POST", "/v1/debug/predict", json={"robot_id": "r1", "origin": [0, 0, 0], "occupied": occ,
                                                      "n_samples": 2, "steps": 3})
    assert r.status_code == 200, r.text
    body = r.json()
    assert len(body["samples"]) == 2 and body["samples"][0]["occupied_voxels"] == 3  # the 3 observed (the marker voxel is one)
    assert body["timings"]["steps"] == 3
    r = call(app, "POST", "/v1/debug/predict", json={"robot_id": "r 1", "origin": [0, 0, 0]})
    assert r.status_code == 400 and r.json()["field"] == "robot_id"
    r = call(app, "POST", "/v1/debug/predict", json={"robot_id": "r1", "origin": [0, 0, 0], "free": "%%%"})
    assert r.status_code == 400 and r.json()["code"] == "bad_value"
    r = call(app, "POST", "/v1/debug/predict", content=b"{", headers={"content-type": "application/json"})
    assert r.status_code == 400 and "not JSON" in r.json()["message"]


def test_openapi_describes_msgpack_bodies(stack):
    spec = call(create_app(stack[2]), "GET", "/openapi.json").json()
    op = spec["paths"]["/v1/predict"]["post"]
    assert op["requestBody"]["content"][CONTENT_TYPE]["schema"]["$ref"].endswith("/PredictRequest")
    assert CONTENT_TYPE in op["responses"]["200"]["content"]
    assert {"400", "413", "503", "504"} <= set(op["responses"])
    assert "PredictBatch" in spec["components"]["schemas"]
    assert "/v1/model" in spec["paths"] and "/metrics" in spec["paths"]


# --------------------------------------------------------------------------------------------- real uvicorn


@pytest.mark.slow
@pytest.mark.integration
def test_real_uvicorn_on_loopback_serves_and_drains(free_port):
    from occdiff.server.serve import serve
    from occdiff.server.settings import Settings

    engine = FakeEngine(compute_s=0.3)
    cfg = Settings(model="unused", http=("127.0.0.1", free_port), zenoh=None, server_id="t1",
                   max_batch_samples=2, max_queue_samples=8, drain_timeout_s=10)
    stop = threading.Event()
    ready = threading.Event()
    codes: list[int] = []
    th = threading.Thread(target=lambda: codes.append(serve(engine, cfg, stop=stop, on_ready=lambda _: ready.set())))
    th.start()
    try:
        assert ready.wait(20)
        assert engine.warmed
        url = f"http://127.0.0.1:{free_port}"
        with httpx.Client(base_url=url, timeout=10) as c:
            assert c.get("/readyz").status_code == 200
            r = c.post("/v1/predict", content=encode(make_request("u1")), headers=MSGPACK)
            assert r.status_code == 200 and decode(r.content).request_id == "u1"
        # in flight when SIGTERM-equivalent arrives: answered, not dropped
        results: dict[str, int] = {}

        def send(i: int) -> None:
            with httpx.Client(base_url=url, timeout=20) as c:
                results[f"d{i}"] = c.post("/v1/predict", content=encode(make_request(f"d{i}", f"r{i}")),
                                          headers=MSGPACK).status_code

        engine.hold()
        senders = [threading.Thread(target=send, args=(i,)) for i in range(4)]
        for s in senders:
            s.start()
        # wait until all 4 are in: some running (held in the engine), the rest queued; then stop as SIGTERM would
        deadline = time.monotonic() + 10
        inside = 0
        while time.monotonic() < deadline and inside < 4:
            text = httpx.get(url + "/metrics", timeout=5).text
            inside = sum(int(float(line.split()[1])) for line in text.splitlines()
                         if line.startswith(("occdiff_queue_depth ", "occdiff_running_requests ")))
            time.sleep(0.02)
        assert inside == 4
        stop.set()
        time.sleep(0.3)
        with httpx.Client(base_url=url, timeout=5) as c:  # draining: new work is refused, 503 shutting_down
            r = c.post("/v1/predict", content=encode(make_request("new")), headers=MSGPACK)
            assert r.status_code == 503 and error_of(r).code == "shutting_down"
        engine.release()
        for s in senders:
            s.join(20)
        assert sorted(results.values()) == [200, 200, 200, 200], results
        th.join(20)
        assert not th.is_alive() and codes == [0]
        with pytest.raises(httpx.TransportError):
            httpx.get(url + "/healthz", timeout=2)
    finally:
        stop.set()
        th.join(20)


@pytest.fixture
def free_port() -> int:
    from occdiff.testing import free_port as pick

    return pick()


def test_a_body_that_stalls_is_408_not_a_hung_request(stack):
    app = create_app(stack[2], body_timeout_s=0.3)
    body = encode(make_request())

    async def stalls():
        yield body[:100]
        await asyncio.sleep(30)  # the rest never comes
        yield body[100:]

    t = time.monotonic()
    resp = call(app, "POST", "/v1/predict", content=stalls(), headers=MSGPACK)
    assert resp.status_code == 408 and time.monotonic() - t < 5
    err = error_of(resp)
    assert err.code == "body_timeout" and "did not arrive within 0.3 s (100 bytes read)" in err.message
    # a body that arrives in time is served as before
    assert call(app, "POST", "/v1/predict", content=body, headers=MSGPACK).status_code == 200


@pytest.mark.integration
def test_real_uvicorn_answers_a_stalled_body_with_408(free_port):
    import socket

    from occdiff.server.serve import serve
    from occdiff.server.settings import Settings

    cfg = Settings(model="unused", http=("127.0.0.1", free_port), zenoh=None, server_id="t2", body_timeout_s=0.5)
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=lambda: serve(FakeEngine(), cfg, stop=stop, on_ready=lambda _: ready.set()))
    th.start()
    try:
        assert ready.wait(20)
        body = encode(make_request("slow"))
        with socket.create_connection(("127.0.0.1", free_port), timeout=10) as s:
            s.sendall(b"POST /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Type: " + CONTENT_TYPE.encode()
                      + f"\r\nContent-Length: {len(body)}\r\n\r\n".encode() + body[:50])
            t = time.monotonic()
            got = s.recv(65536)  # nothing more is sent: the server must answer by itself
            waited = time.monotonic() - t
            head, _, rest = got.partition(b"\r\n\r\n")
            length = int(next(line.split(b":")[1] for line in head.split(b"\r\n")
                              if line.lower().startswith(b"content-length")))
            while len(rest) < length:  # the reply's body may come in a later segment
                chunk = s.recv(65536)
                assert chunk, "connection closed before the reply's body"
                rest += chunk
        assert head.startswith(b"HTTP/1.1 408"), head[:200]
        assert 0.3 < waited < 5
        err = decode(rest)
        assert isinstance(err, ErrorReply) and err.code == "body_timeout" and "within 0.5 s" in err.message
        with httpx.Client(base_url=f"http://127.0.0.1:{free_port}", timeout=10) as c:  # still serving
            assert c.post("/v1/predict", content=body, headers=MSGPACK).status_code == 200
    finally:
        stop.set()
        th.join(20)


def test_probability_only_when_asked_and_served():
    from server_fakes import ProbabilityFakeEngine

    engine, batcher, service = make_stack(ProbabilityFakeEngine())
    try:
        app = create_app(service)
        assert call(app, "GET", "/v1/model").json()["probability"] is True
        plain = call(app, "POST", "/v1/predict", content=encode(make_request("p0", n_samples=2)), headers=MSGPACK)
        assert "probability" not in msgpack.unpackb(plain.content)  # a v1 reader sees what it always saw
        req = make_request("p1", n_samples=2, probability=True)
        resp = call(app, "POST", "/v1/predict", content=encode(req), headers=MSGPACK)
        out = decode(resp.content)
        assert isinstance(out, PredictResponse)
        assert np.allclose(out.probability_cube(), out.occupied().mean(axis=0), atol=0.5 / 255)
    finally:
        batcher.close(timeout_s=5)


def test_a_server_without_probability_says_so_and_refuses_to_fake_it(stack):
    _, _, service = stack
    app = create_app(service)
    assert call(app, "GET", "/v1/model").json()["probability"] is False
    resp = call(app, "POST", "/v1/predict", content=encode(make_request(probability=True)), headers=MSGPACK)
    assert resp.status_code == 400
    err = error_of(resp)
    assert err.field == "probability" and "no probability" in err.message


def test_openapi_schemas_are_the_protocols_own(stack):
    # generated from the codec's types: a limit changed in shared/protocol.py shows here with no second edit
    from occdiff.shared import protocol

    spec = call(create_app(stack[2]), "GET", "/openapi.json").json()
    schemas = spec["components"]["schemas"]
    req = schemas["PredictRequest"]
    assert req["additionalProperties"] is False and {"request_id", "robot_id", "n_samples"} <= set(req["required"])
    assert req["properties"]["n_samples"]["maximum"] == protocol.MAX_SAMPLES
    steps = next(s for s in req["properties"]["steps"]["anyOf"] if s.get("type") == "integer")
    assert steps["maximum"] == protocol.MAX_STEPS
    assert req["properties"]["occupied"]["format"] == "binary" and "contentEncoding" not in req["properties"]["occupied"]
    assert schemas["PredictBatch"]["properties"]["items"]["maxItems"] == protocol.MAX_BATCH_ITEMS
    geometry = schemas[req["properties"]["geometry"]["$ref"].rsplit("/", 1)[1]]
    assert geometry["additionalProperties"] is False and set(geometry["required"]) == {"shape", "voxel_size", "z_below"}
    debug = spec["paths"]["/v1/debug/predict"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert debug["properties"]["free"]["contentEncoding"] == "base64"  # JSON: the planes as base64 strings
    assert "probability" not in debug["properties"] and "type" not in debug["properties"]


def test_a_batch_limit_past_the_protocols_is_a_config_error(stack):
    from occdiff.shared.errors import ConfigError
    from occdiff.shared.protocol import MAX_BATCH_ITEMS

    with pytest.raises(ConfigError, match="max_batch_items") as info:
        create_app(stack[2], max_batch_items=MAX_BATCH_ITEMS + 1)
    assert info.value.field == "max_batch_items"
