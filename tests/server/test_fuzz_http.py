"""Fuzz the HTTP API: schemathesis against the OpenAPI spec, hypothesis on raw and mutated bodies.

The property everywhere: a 4xx with an error of the tree, or a 200 — never a 5xx (but the designed 503 shed
and 504 spent deadline of a well-formed request), a crash or a hang.
"""

from __future__ import annotations

import asyncio
from typing import Any

import httpx
import msgpack
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from server_fakes import make_request, make_stack

from occdiff.server.http_app import create_app
from occdiff.shared.protocol import CONTENT_TYPE, ErrorReply, PredictResponse, decode, encode

pytestmark = pytest.mark.slow


def _to_msgpack_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _to_msgpack_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_msgpack_safe(v) for v in value]
    if isinstance(value, bytearray | memoryview):
        return bytes(value)
    if hasattr(value, "data") and isinstance(getattr(value, "data", None), bytes):  # schemathesis' Binary
        return value.data
    return value


@schemathesis.serializer(CONTENT_TYPE)
def _msgpack_body(ctx: Any, value: Any) -> bytes:
    return msgpack.packb(_to_msgpack_safe(value), use_bin_type=True)


@pytest.fixture(scope="module")
def stack():
    engine, batcher, service = make_stack(max_batch_samples=16, max_queue_samples=64)
    yield engine, batcher, service
    batcher.close(timeout_s=5)


@pytest.fixture(scope="module")
def app(stack):
    return create_app(stack[2], max_body_bytes=256 * 1024, max_batch_items=8)


@pytest.mark.parametrize("path", ["/v1/predict", "/v1/predict/batch", "/v1/debug/predict", "/v1/model",
                                  "/healthz", "/readyz", "/metrics"])
def test_openapi_operations_never_answer_5xx(app, path):
    # operations drawn from the served spec (schemathesis' pytest plugin does not run under pytest 9 here,
    # so each operation's hypothesis strategy is driven directly)
    spec = schemathesis.openapi.from_asgi("/openapi.json", app)
    ops = [r.ok() for r in spec.get_all_operations() if r.ok().path == path]
    assert len(ops) == 1, f"{path} is not in the OpenAPI spec"

    @given(ops[0].as_strategy())
    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
    def run(case):
        response = case.call()
        code = None
        if response.status_code >= 400 and path in ("/v1/predict", "/v1/predict/batch"):
            err = decode(response.content)
            assert isinstance(err, ErrorReply) and err.message
            code = err.code
        elif response.status_code >= 400 and path == "/v1/debug/predict":
            code = response.json()["code"]
        # a well-formed request may still be shed (503) or have a spent budget (504: the spec allows any
        # deadline_s > 0, and a tiny one has passed before the engine runs); nothing else may be a 5xx
        assert response.status_code < 500 or (response.status_code, code) in (
            (503, "overloaded"), (504, "deadline_exceeded")), (case.path, response.status_code, response.content[:300])

    run()


def post(app, path: str, body: bytes, headers: dict[str, str] | None = None) -> httpx.Response:
    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as c:
            return await c.post(path, content=body, headers=headers or {"content-type": CONTENT_TYPE})
    return asyncio.run(go())


def check_answer(resp: httpx.Response) -> None:
    if resp.status_code == 200:
        assert isinstance(decode(resp.content), PredictResponse)
        return
    err = decode(resp.content)
    assert isinstance(err, ErrorReply) and err.code and err.message
    # a well-formed request may still be shed (503) or have a spent budget (504, e.g. deadline_s = 0)
    assert resp.status_code < 500 or err.code in ("overloaded", "deadline_exceeded"), err


@given(st.binary(max_size=2048))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_random_bytes_are_4xx(app, body):
    check_answer(post(app, "/v1/predict", body))


_VALID = msgpack.unpackb(encode(make_request("fz", "robot-f")), raw=False)
_leaf = (st.none() | st.booleans() | st.integers(-(2 ** 63), 2 ** 64 - 1) | st.floats(allow_nan=True)
         | st.text(max_size=20) | st.binary(max_size=64))
_value = st.recursive(_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
                      max_leaves=8)


@given(st.dictionaries(st.sampled_from(sorted(_VALID) + ["extra", "geometry.shape"]), _value, min_size=1,
                       max_size=3), st.sets(st.sampled_from(sorted(_VALID)), max_size=2))
@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_mutated_requests_are_answered_precisely(app, changes, removed):
    body = {k: v for k, v in _VALID.items() if k not in removed}
    for key, value in changes.items():
        if key == "geometry.shape":
            body["geometry"] = {**_VALID["geometry"], "shape": value}
        else:
            body[key] = value
    data = msgpack.packb(body, use_bin_type=True)
    check_answer(post(app, "/v1/predict", data))


@given(st.lists(st.binary(max_size=64) | st.just(encode(make_request("ok", "robot-f"))), max_size=10))
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_random_batches_never_5xx(app, items):
    body = msgpack.packb({"type": "predict_batch", "v": 1, "items": items}, use_bin_type=True)
    resp = post(app, "/v1/predict/batch", body)
    assert resp.status_code in (200, 400), resp.content[:300]


@given(st.binary(max_size=512) | st.text(max_size=200).map(str.encode))
@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_random_json_debug_bodies_are_4xx(app, body):
    resp = post(app, "/v1/debug/predict", body, headers={"content-type": "application/json"})
    assert resp.status_code < 500 and resp.status_code != 422, resp.content[:300]
