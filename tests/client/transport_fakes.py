"""Test doubles for the transport tests: a small geometry, request builders, an echo answer, and a
Zenoh echo server (a real Zenoh session that answers like an occdiff server, without a model).

The echo server stands in for the real one only in the transport unit tests; the real server is
exercised in ``tests/integration/test_client_server.py``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from occdiff.shared import keys
from occdiff.shared.cube import FREE, OCCUPIED, CubeGeometry
from occdiff.shared.protocol import ErrorReply, PredictRequest, PredictResponse, Timings, decode, encode
from occdiff.shared.zenoh_config import zenoh_config
from occdiff.testing import free_port, no_start_delay

__all__ = ["GEOMETRY", "EchoServer", "echo_response", "free_port", "make_request", "router_config"]

GEOMETRY = CubeGeometry(shape=(4, 8, 8), voxel_size=0.1, z_below=0.2)


def make_request(i: int = 0, *, robot_id: str = "rob1", n_samples: int = 1, seed: int = 0,
                 geometry: CubeGeometry = GEOMETRY, **kw: Any) -> PredictRequest:
    rng = np.random.default_rng(seed + i)
    cube = rng.choice(np.array([0, FREE, OCCUPIED], dtype=np.uint8), size=geometry.shape, p=[0.6, 0.3, 0.1])
    return PredictRequest.from_cube(cube, request_id=f"{robot_id}-r{i}", robot_id=robot_id, geometry=geometry,
                                    origin=(i, -i, 3), n_samples=n_samples, **kw)


def echo_response(req: PredictRequest, *, model_id: str = "echo", **over: Any) -> PredictResponse:
    """What a perfect server would answer: every sample keeps the observed occupied voxels, plus the
    voxel at [0, 0, 0] (so the answer differs from the input)."""
    occ = req.cube() == OCCUPIED
    occ.reshape(-1)[0] = occ.reshape(-1)[0] or req.cube().reshape(-1)[0] != FREE
    kw: dict[str, Any] = dict(request_id=req.request_id, robot_id=req.robot_id, model_id=model_id,
                              geometry=req.geometry, origin=req.origin, timings=Timings(0.0, 0.001, 1, 1))
    kw.update(over)
    return PredictResponse.from_masks(np.stack([occ] * req.n_samples), **kw)


def router_config(port: int) -> zenoh.Config:
    return no_start_delay(zenoh_config("router", listen=[f"tcp/127.0.0.1:{port}"]))


class EchoServer:
    """A Zenoh session that behaves like an occdiff server without a model.

    ``behavior(req) -> PredictResponse | ErrorReply | None`` decides each answer (None: stay
    silent); the default echoes. Answers leave from a worker thread after ``delay_s``, never from
    the Zenoh callback (as in the real server). ``model`` is served on the model-description key.
    """

    def __init__(self, endpoint: str, server_id: str = "echo1", *, delay_s: float = 0.0,
                 behavior: Callable[[PredictRequest], Any] | None = None,
                 model: dict[str, Any] | None = None) -> None:
        from occdiff.client.transports.zenoh import zenoh_config

        self.server_id = server_id
        self.delay_s = delay_s
        self.behavior = behavior or echo_response
        self.received: list[PredictRequest] = []
        self._lock = threading.Lock()
        self._session = zenoh.open(zenoh_config([endpoint]))
        self._sub = self._session.declare_subscriber(keys.requests_wildcard(server_id), self._on_request)
        self._model = model
        self._queryable = (self._session.declare_queryable(keys.model_key(server_id), self._on_query)
                           if model is not None else None)
        self._token: Any = None
        self.announce()

    def announce(self) -> None:
        if self._token is None:
            self._token = self._session.liveliness().declare_token(keys.server_token_key(self.server_id))

    def withdraw(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(query.key_expr, json.dumps(self._model).encode())

    def _on_request(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        threading.Thread(target=self._answer, args=(data,), daemon=True).start()

    def _answer(self, data: bytes) -> None:
        req = decode(data)
        assert isinstance(req, PredictRequest)
        with self._lock:
            self.received.append(req)
        if self.delay_s:
            time.sleep(self.delay_s)
        out = self.behavior(req)
        if out is None or self._session.is_closed():
            return
        if isinstance(out, PredictResponse | ErrorReply):
            out = encode(out)
        try:
            self._session.put(keys.predictions_key(req.robot_id), out, attachment=keys.origin_attachment(self.server_id),
                              congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError:
            pass  # closed while answering

    def close(self) -> None:
        self._session.close()

    def __enter__(self) -> EchoServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
