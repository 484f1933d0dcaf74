"""The HTTP front-end: FastAPI routes over :class:`~occdiff.server.service.PredictionService`.

Bodies are read raw (with a size limit) and decoded by the protocol codec, so every malformed request
gets a 4xx with the precise message of the error tree (never FastAPI's 422, never a 5xx). Errors are
msgpack :class:`~occdiff.shared.protocol.ErrorReply` bodies on the msgpack routes and JSON
``{"code", "message", "field", ...}`` elsewhere. See ``docs/server.md`` for the API.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hmac
import json
import math
import time
import uuid
from typing import Any

import msgpack
from fastapi import FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from occdiff.server.service import PredictionService, Reply
from occdiff.shared.cube import packed_length
from occdiff.shared.errors import (
    BodyTimeout,
    ConfigError,
    FieldTypeError,
    FieldValueError,
    MalformedMessage,
    MessageTooLarge,
    OccdiffError,
    Overloaded,
    ServerInternal,
    ShuttingDown,
    Unauthorized,
    UnknownField,
)
from occdiff.shared.protocol import (
    CONTENT_TYPE,
    MAX_BATCH_ITEMS,
    MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    decode_batch,
    encode,
    encode_batch,
    error_reply_from_exception,
)

__all__ = ["create_app", "retry_after_header"]

_MSGPACK_PATHS = ("/v1/predict", "/v1/predict/batch")


def retry_after_header(exc: OccdiffError) -> dict[str, str]:
    """``Retry-After`` (whole seconds, at least 1) for a shed or draining answer, else nothing."""
    if isinstance(exc, Overloaded):
        return {"Retry-After": str(max(1, math.ceil(exc.retry_after_s)))}
    if isinstance(exc, ShuttingDown):
        return {"Retry-After": "1"}
    return {}


def _error_headers(exc: OccdiffError) -> dict[str, str]:
    headers = retry_after_header(exc)
    if isinstance(exc, Unauthorized):
        headers["WWW-Authenticate"] = "Bearer"
    return headers


def _json_error(exc: OccdiffError) -> dict[str, Any]:
    reply = error_reply_from_exception(exc)
    return {"code": reply.code, "message": reply.message, "field": reply.field, "retry_after_s": reply.retry_after_s}


def _error_response(path: str, exc: OccdiffError) -> Response:
    status = int(exc.http_status)
    headers = _error_headers(exc)
    if path in _MSGPACK_PATHS:
        return Response(encode(error_reply_from_exception(exc)), status_code=status, media_type=CONTENT_TYPE,
                        headers=headers)
    return JSONResponse(_json_error(exc), status_code=status, headers=headers)


def create_app(service: PredictionService, *, max_body_bytes: int = MAX_MESSAGE_BYTES,
               max_batch_items: int = 64, api_token: str | None = None, body_timeout_s: float = 30.0) -> FastAPI:
    """The FastAPI app of one server. ``api_token``: bearer token required on ``/v1/*`` (None: open);
    ``body_timeout_s``: a request body that has not fully arrived after this long is answered 408
    (a slow or stalled client does not hold a request open for ever)."""
    if max_batch_items > MAX_BATCH_ITEMS:
        raise ConfigError(f"max_batch_items must be at most {MAX_BATCH_ITEMS}, got {max_batch_items}",
                          field="max_batch_items")
    app = FastAPI(title="occdiff prediction server", version=str(PROTOCOL_VERSION),
                  description=_DESCRIPTION, docs_url="/docs", redoc_url=None)
    token = api_token.encode() if api_token else None

    def authorize(request: Request) -> None:
        if token is None:
            return
        got = request.headers.get("authorization", "")
        scheme, _, cred = got.partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(cred.strip().encode(), token):
            raise Unauthorized("missing or wrong bearer token: send 'Authorization: Bearer <OCCDIFF_API_TOKEN>'")

    async def read_body(request: Request, *, msgpack_body: bool) -> bytes:
        length = request.headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                raise MalformedMessage(f"Content-Length {length!r} is not a byte count")
            if int(length) > max_body_bytes:
                raise MessageTooLarge(f"body of {int(length)} bytes exceeds the limit of {max_body_bytes} bytes")
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        want = CONTENT_TYPE if msgpack_body else "application/json"
        if ctype and ctype != want:
            raise MalformedMessage(f"Content-Type must be {want}, got {ctype!r}")
        chunks: list[bytes] = []
        total = 0
        try:
            async with asyncio.timeout(body_timeout_s):
                async for chunk in request.stream():
                    total += len(chunk)
                    if total > max_body_bytes:  # chunked or lying Content-Length: stop reading at the limit
                        raise MessageTooLarge(f"body exceeds the limit of {max_body_bytes} bytes")
                    chunks.append(chunk)
        except TimeoutError:
            raise BodyTimeout(f"the request body did not arrive within {body_timeout_s:g} s ({total} bytes "
                              f"read{f' of {length}' if length is not None else ''})") from None
        return b"".join(chunks)

    async def answer(fut: Any) -> Reply:
        reply: Reply = await asyncio.wrap_future(fut)
        return reply

    async def receive(request: Request, transport: str, *, msgpack_body: bool) -> tuple[float, bytes]:
        """Authorize and read the body; a failure here is counted, then answered by the error handler."""
        started = time.monotonic()
        try:
            authorize(request)
            return started, await read_body(request, msgpack_body=msgpack_body)
        except OccdiffError as exc:
            service.metrics.observe_request(transport, exc, time.monotonic() - started)
            raise

    def counted(transport: str, started: float, exc: OccdiffError) -> OccdiffError:
        service.metrics.observe_request(transport, exc, time.monotonic() - started)
        return exc

    # ----------------------------------------------------------------------------------------- errors

    @app.exception_handler(OccdiffError)
    async def _occdiff_error(request: Request, exc: OccdiffError) -> Response:
        return _error_response(request.url.path, exc)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        what = {404: "no such path", 405: "method not allowed on this path"}.get(exc.status_code, str(exc.detail))
        err = MalformedMessage(f"{request.method} {request.url.path}: {what}")
        err.http_status = exc.status_code  # keep 404/405, the code stays 'malformed'
        resp = _error_response(request.url.path, err)
        if exc.headers:
            resp.headers.update(exc.headers)
        return resp

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> Response:
        return _error_response(request.url.path, ServerInternal(f"server bug: {type(exc).__name__}: {exc}"))

    # ----------------------------------------------------------------------------------------- predict

    @app.post("/v1/predict", summary="Predict one cube (msgpack PredictRequest -> PredictResponse)",
              response_class=Response, openapi_extra=_msgpack_route("PredictRequest", "PredictResponse"),
              responses=_msgpack_responses("PredictResponse"))
    async def predict(request: Request) -> Response:
        started, body = await receive(request, "http", msgpack_body=True)
        reply = await answer(service.handle(body, transport="http", received_s=started))
        headers = _error_headers(reply.error) if reply.error is not None else {}
        return Response(reply.body, status_code=reply.status, media_type=CONTENT_TYPE, headers=headers)

    @app.post("/v1/predict/batch", summary="Predict many cubes; each item succeeds or fails on its own",
              response_class=Response, openapi_extra=_msgpack_route("PredictBatch", "PredictBatchReply"),
              responses=_msgpack_responses("PredictBatchReply"))
    async def predict_batch(request: Request) -> Response:
        started, body = await receive(request, "http_batch", msgpack_body=True)
        try:
            items = decode_batch(body, max_bytes=max_body_bytes, max_items=max_batch_items)
        except OccdiffError as exc:
            raise counted("http_batch", started, exc) from None
        futs = [service.handle(item, transport="http_batch", received_s=started) for item in items]
        replies = await asyncio.gather(*(answer(f) for f in futs))
        return Response(encode_batch([r.body for r in replies], reply=True), media_type=CONTENT_TYPE)

    @app.post("/v1/debug/predict", summary="Predict one cube, JSON in and out (for curl)",
              openapi_extra=_json_route(), responses=_json_error_responses())
    async def predict_json(request: Request) -> JSONResponse:
        started, body = await receive(request, "http_debug", msgpack_body=False)
        try:
            data = _json_to_request_bytes(body, service)
        except OccdiffError as exc:
            raise counted("http_debug", started, exc) from None
        reply = await answer(service.handle(data, transport="http_debug", received_s=started))
        if reply.error is not None:
            return JSONResponse(_json_error(reply.error), status_code=reply.status, headers=_error_headers(reply.error))
        resp = reply.response
        assert resp is not None
        masks = resp.occupied()
        return JSONResponse({
            "request_id": resp.request_id, "robot_id": resp.robot_id, "model_id": resp.model_id,
            "sampler": resp.sampler, "geometry": resp.geometry.to_dict(), "origin": list(resp.origin),
            "timings": {"queued_s": resp.timings.queued_s, "compute_s": resp.timings.compute_s,
                        "batch_size": resp.timings.batch_size, "steps": resp.timings.steps},
            "samples": [{"occupied_voxels": int(m.sum()), "occupied": base64.b64encode(s).decode()}
                        for m, s in zip(masks, resp.samples, strict=True)],
        })

    # ----------------------------------------------------------------------------------------- info

    @app.get("/v1/model", summary="The served model: id, cube geometry, value encoding, samplers, limits",
             responses=_json_error_responses())
    async def model(request: Request) -> JSONResponse:
        authorize(request)
        info = service.model_info()
        info["max_body_bytes"] = max_body_bytes
        info["max_batch_items"] = max_batch_items
        return JSONResponse(info)

    @app.get("/healthz", summary="Liveness: the process answers")
    async def healthz() -> JSONResponse:
        return JSONResponse({"status": "ok"})

    @app.get("/readyz", summary="Readiness: warmed up and not draining (503 otherwise)",
             responses={503: {"description": "not ready"}})
    async def readyz() -> JSONResponse:
        if service.ready:
            return JSONResponse({"ready": True})
        return JSONResponse({"ready": False, "reason": service.not_ready_reason}, status_code=503)

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response,
             responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}})
    async def metrics() -> Response:
        return Response(service.metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description,
                                 routes=app.routes)
            schema.setdefault("components", {}).setdefault("schemas", {}).update(_SCHEMAS)
            if token is not None:
                schema["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
                for path, ops in schema["paths"].items():
                    if path.startswith("/v1/"):
                        for op in ops.values():
                            op["security"] = [{"bearer": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


# --------------------------------------------------------------------------------------------- JSON form

_JSON_FIELDS = ("request_id", "robot_id", "geometry", "origin", "occupied", "free", "n_samples", "steps",
                "sampler", "seed", "deadline_s")


def _json_to_request_bytes(body: bytes, service: PredictionService) -> bytes:
    """The JSON debug form to the msgpack request bytes (the protocol decoder then validates it all)."""
    try:
        d = json.loads(body) if body else None
    except (ValueError, UnicodeDecodeError) as exc:
        raise MalformedMessage(f"body is not JSON: {exc}") from None
    if not isinstance(d, dict):
        raise MalformedMessage(f"body must be a JSON object, got {type(d).__name__}")
    extra = sorted(k for k in d if k not in _JSON_FIELDS)
    if extra:
        raise UnknownField(f"unknown field {extra[0]!r} in the JSON request", field=extra[0])
    msg = {k: v for k, v in d.items() if v is not None}
    msg.setdefault("request_id", uuid.uuid4().hex[:16])
    msg.setdefault("geometry", service.engine.geometry.to_dict())
    msg.setdefault("n_samples", 1)
    geo = msg["geometry"]
    shape = geo.get("shape") if isinstance(geo, dict) else None
    n = packed_length(tuple(shape)) if isinstance(shape, list) and all(type(s) is int and 0 < s < 4096
                                                                       for s in shape) else 0
    for plane in ("occupied", "free"):
        if plane not in msg:
            msg[plane] = bytes(n)
            continue
        if not isinstance(msg[plane], str):
            raise FieldTypeError(f"field {plane!r} must be a base64 string, got {type(msg[plane]).__name__}",
                                 field=plane)
        try:
            msg[plane] = base64.b64decode(msg[plane], validate=True)
        except (binascii.Error, ValueError):
            raise FieldValueError(f"field {plane!r} is not valid base64", field=plane) from None
    out: bytes = msgpack.packb({"type": "predict_request", "v": PROTOCOL_VERSION, **msg}, use_bin_type=True)
    return out


# --------------------------------------------------------------------------------------------- OpenAPI

_DESCRIPTION = """\
Diffusion-based 3D occupancy prediction. Prediction bodies are **msgpack** (`application/x-msgpack`), the
wire protocol v1 of `occdiff.shared.protocol`: the same bytes travel over Zenoh. Schemas below describe the
msgpack maps (`format: binary` fields are msgpack bin). Errors: 400 malformed request (precise message from
the error tree), 401 bearer token, 408 body too slow to arrive, 413 body too large, 503 shed (`Retry-After`) or draining, 504 deadline.
"""

_BIN = {"type": "string", "format": "binary"}
_GEOMETRY = {
    "type": "object", "additionalProperties": False, "required": ["shape", "voxel_size", "z_below"],
    "properties": {"shape": {"type": "array", "items": {"type": "integer", "minimum": 1, "maximum": 4096},
                             "minItems": 3,
                             "maxItems": 3, "description": "(nz, nx, ny) voxels, array order [z, x, y]"},
                   "voxel_size": {"type": "number", "description": "metres"},
                   "z_below": {"type": "number", "description": "metres from the bottom face to the centre height"}},
}
_ID = {"type": "string", "pattern": "^[A-Za-z0-9_.\\-]{1,128}$"}
_SCHEMAS: dict[str, Any] = {
    "CubeGeometry": _GEOMETRY,
    "PredictRequest": {
        "type": "object", "additionalProperties": False,
        "required": ["type", "v", "request_id", "robot_id", "geometry", "origin", "occupied", "free", "n_samples"],
        "properties": {
            "type": {"const": "predict_request"}, "v": {"const": PROTOCOL_VERSION},
            "request_id": _ID, "robot_id": _ID, "geometry": {"$ref": "#/components/schemas/CubeGeometry"},
            "origin": {"type": "array", "items": {"type": "integer", "minimum": -(2 ** 31), "maximum": 2 ** 31 - 1},
                       "minItems": 3, "maxItems": 3,
                       "description": "lattice index (ix, iy, iz) of the cube's min corner, map frame"},
            "occupied": {**_BIN, "description": "numpy.packbits of the observed-occupied mask, C order [z, x, y]"},
            "free": {**_BIN, "description": "numpy.packbits of the observed-free mask"},
            "n_samples": {"type": "integer", "minimum": 1, "maximum": 16},
            "steps": {"type": ["integer", "null"], "minimum": 1, "maximum": 1000},
            "sampler": {"enum": ["ddpm", "ddim", "dpmsolver", None]},
            "seed": {"type": ["integer", "null"], "minimum": 0, "maximum": 2 ** 63 - 1},
            "deadline_s": {"type": ["number", "null"], "minimum": 0, "maximum": 3600,
                           "description": "budget in seconds from the server's receipt"},
        },
    },
    "PredictResponse": {
        "type": "object",
        "properties": {
            "type": {"const": "predict_response"}, "v": {"const": PROTOCOL_VERSION},
            "request_id": _ID, "robot_id": _ID, "model_id": {"type": "string"},
            "geometry": {"$ref": "#/components/schemas/CubeGeometry"},
            "origin": {"type": "array", "items": {"type": "integer"}},
            "samples": {"type": "array", "items": _BIN, "description": "one packed predicted-occupancy plane per sample"},
            "timings": {"type": "object", "properties": {"queued_s": {"type": "number"},
                                                         "compute_s": {"type": "number"},
                                                         "batch_size": {"type": "integer"},
                                                         "steps": {"type": "integer"}}},
            "sampler": {"type": "string"},
        },
    },
    "ErrorReply": {
        "type": "object",
        "properties": {"type": {"const": "error"}, "v": {"const": PROTOCOL_VERSION},
                       "code": {"type": "string"}, "message": {"type": "string"},
                       "request_id": {"type": ["string", "null"]}, "robot_id": {"type": ["string", "null"]},
                       "field": {"type": ["string", "null"]}, "retry_after_s": {"type": ["number", "null"]}},
    },
    "PredictBatch": {
        "type": "object", "additionalProperties": False, "required": ["type", "v", "items"],
        "properties": {"type": {"const": "predict_batch"}, "v": {"const": PROTOCOL_VERSION},
                       "items": {"type": "array", "items": _BIN, "maxItems": MAX_BATCH_ITEMS,
                                 "description": "each the bytes of one encoded PredictRequest"}},
    },
    "PredictBatchReply": {
        "type": "object",
        "properties": {"type": {"const": "predict_batch_reply"}, "v": {"const": PROTOCOL_VERSION},
                       "items": {"type": "array", "items": _BIN,
                                 "description": "in request order, each an encoded PredictResponse or ErrorReply"}},
    },
    "JsonError": {
        "type": "object",
        "properties": {"code": {"type": "string"}, "message": {"type": "string"},
                       "field": {"type": ["string", "null"]}, "retry_after_s": {"type": ["number", "null"]}},
    },
}


def _ref(name: str) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{name}"}


def _msgpack_route(request_schema: str, _response_schema: str) -> dict[str, Any]:
    return {"requestBody": {"required": True, "content": {CONTENT_TYPE: {"schema": _ref(request_schema)}}}}


def _msgpack_responses(ok_schema: str) -> dict[int | str, dict[str, Any]]:
    err = {"content": {CONTENT_TYPE: {"schema": _ref("ErrorReply")}}}
    return {
        200: {"description": "the answer", "content": {CONTENT_TYPE: {"schema": _ref(ok_schema)}}},
        400: {"description": "malformed request (precise message, field)", **err},
        401: {"description": "missing or wrong bearer token", **err},
        408: {"description": "the body did not arrive within the server's body timeout", **err},
        413: {"description": "body too large", **err},
        503: {"description": "overloaded (Retry-After) or shutting down", **err},
        504: {"description": "deadline passed before the request was computed", **err},
    }


def _json_route() -> dict[str, Any]:
    props = {k: v for k, v in _SCHEMAS["PredictRequest"]["properties"].items() if k not in ("type", "v")}
    props["occupied"] = {"type": "string", "description": "base64 bit-plane (omitted: all unknown)"}
    props["free"] = {"type": "string", "description": "base64 bit-plane (omitted: all unknown)"}
    schema = {"type": "object", "additionalProperties": False, "required": ["robot_id", "origin"],
              "properties": props}
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": schema}}}}


def _json_error_responses() -> dict[int | str, dict[str, Any]]:
    err = {"content": {"application/json": {"schema": _ref("JsonError")}}}
    return {400: {"description": "malformed request", **err}, 401: {"description": "bearer token", **err},
            408: {"description": "body too slow", **err}, 413: {"description": "body too large", **err},
            503: {"description": "overloaded or draining", **err},
            504: {"description": "deadline passed", **err}}
