"""Write the golden wire messages of protocol v1 (``*.msgpack`` beside this file).

The files were written by this script from the codec as it stood before the protocol moved to msgspec
(dataclasses and ``msgpack.packb``); ``tests/shared/test_golden.py`` proves that today's codec decodes
every one and re-encodes it byte for byte, and that this script, run against today's codec, still writes
the same bytes. Rewriting them (``python tests/shared/golden/generate.py``) is only right for a new
protocol version.

The messages: requests for the served cube (23 x 64 x 64, what the robot loop cuts around the robot
and at a frontier) and for a small cube whose voxel count is not a multiple of 8 (padding bits in the
last byte of each plane), each without and with the optional fields; responses without and with the
probability cube and with zero samples; error replies with and without the optional fields; the HTTP
batch envelopes.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from occdiff.shared import errors as E
from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, CubeGeometry
from occdiff.shared.protocol import (
    ErrorReply,
    PredictRequest,
    PredictResponse,
    Timings,
    encode,
    encode_batch,
    error_reply_from_exception,
)

HERE = Path(__file__).resolve().parent
SMALL = CubeGeometry(shape=(3, 5, 5), voxel_size=0.2, z_below=0.3)  # 75 voxels: 5 padding bits per plane


def observed_cube(geometry: CubeGeometry, seed: int) -> np.ndarray:
    """A ternary cube like a sensor's: free below a height, occupied blobs, unknown elsewhere."""
    rng = np.random.default_rng(seed)
    cube = np.zeros(geometry.shape, np.uint8)
    seen = rng.random(geometry.shape) < 0.6
    cube[seen] = FREE
    cube[seen & (rng.random(geometry.shape) < 0.2)] = OCCUPIED
    return cube


def masks(geometry: CubeGeometry, n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((n, *geometry.shape)) < 0.3


def probability(geometry: CubeGeometry, seed: int) -> np.ndarray:
    p = np.random.default_rng(seed).random(geometry.shape)
    p.reshape(-1)[:2] = (0.0, 1.0)
    return p


def request_rc() -> PredictRequest:  # robot-centric cube, defaults: no optional field set
    return PredictRequest.from_cube(observed_cube(DEFAULT_GEOMETRY, 1), request_id="spot-1-0", robot_id="spot-1",
                                    geometry=DEFAULT_GEOMETRY, origin=(-32, -32, -13), n_samples=3)


def request_fc() -> PredictRequest:  # frontier-centric cube, every field set as the robot loop sets them
    return PredictRequest.from_cube(observed_cube(DEFAULT_GEOMETRY, 2), request_id="spot-1-1", robot_id="spot-1",
                                    geometry=DEFAULT_GEOMETRY, origin=(118, -7, 2), n_samples=3, steps=2,
                                    sampler="ddpm", seed=1000003, deadline_s=15.0, probability=True)


def request_small() -> PredictRequest:
    return PredictRequest.from_cube(observed_cube(SMALL, 3), request_id="r.small_1", robot_id="rover-2",
                                    geometry=SMALL, origin=(0, 2147483647, -2147483648))


def request_small_full() -> PredictRequest:
    return PredictRequest.from_cube(observed_cube(SMALL, 4), request_id="r.small_2", robot_id="rover-2",
                                    geometry=SMALL, origin=(5, -6, 7), n_samples=16, steps=1000, sampler="dpmsolver",
                                    seed=(1 << 63) - 1, deadline_s=0.25, probability=True)


def request_small_no_optional_but_steps() -> PredictRequest:
    return PredictRequest.from_cube(observed_cube(SMALL, 5), request_id="r.small_3", robot_id="rover-2",
                                    geometry=SMALL, origin=(1, 1, 1), n_samples=2, steps=30, sampler="ddim",
                                    seed=0, deadline_s=3600.0)


_T = Timings(queued_s=0.012, compute_s=0.84375, batch_size=2, steps=2)


def response_rc() -> PredictResponse:
    return PredictResponse.from_masks(masks(DEFAULT_GEOMETRY, 3, 6), request_id="spot-1-0", robot_id="spot-1",
                                      model_id="occdiff-cpu@1", geometry=DEFAULT_GEOMETRY, origin=(-32, -32, -13),
                                      timings=_T)


def response_fc_probability() -> PredictResponse:
    return PredictResponse.from_masks(masks(DEFAULT_GEOMETRY, 3, 7), probability=probability(DEFAULT_GEOMETRY, 8),
                                      request_id="spot-1-1", robot_id="spot-1", model_id="occdiff-cpu@1",
                                      geometry=DEFAULT_GEOMETRY, origin=(118, -7, 2), timings=_T, sampler="ddpm")


def response_small() -> PredictResponse:
    return PredictResponse.from_masks(masks(SMALL, 1, 9), request_id="r.small_1", robot_id="rover-2",
                                      model_id="tiny", geometry=SMALL, origin=(0, 2147483647, -2147483648),
                                      timings=Timings(queued_s=0.0, compute_s=0.001, batch_size=1, steps=1000),
                                      sampler="dpmsolver")


def response_small_probability() -> PredictResponse:
    return PredictResponse.from_masks(masks(SMALL, 16, 10), probability=probability(SMALL, 11),
                                      request_id="r.small_2", robot_id="rover-2", model_id="tiny", geometry=SMALL,
                                      origin=(5, -6, 7), timings=Timings(queued_s=1.5, compute_s=2.0, batch_size=16,
                                                                         steps=1000), sampler="ddim")


def response_no_samples() -> PredictResponse:
    return PredictResponse.from_masks(np.zeros((0, *SMALL.shape), bool), request_id="r0", robot_id="rover-2",
                                      model_id="tiny", geometry=SMALL, origin=(0, 0, 0),
                                      timings=Timings(queued_s=0.0, compute_s=0.0, batch_size=0, steps=0))


def error_overloaded() -> ErrorReply:
    return error_reply_from_exception(E.Overloaded("queue full: 64 samples waiting", retry_after_s=2.5),
                                      request_id="spot-1-2", robot_id="spot-1")


def error_field() -> ErrorReply:
    return error_reply_from_exception(E.FieldValueError("field 'steps' = 0 is out of range [1, 1000]", field="steps"),
                                      request_id="spot-1-3", robot_id="spot-1")


def error_bare() -> ErrorReply:  # no request could be decoded: nothing optional is known
    return error_reply_from_exception(E.MalformedMessage("not a msgpack message: ExtraData: unpack(b) received "
                                                         "extra data."))


def error_deadline() -> ErrorReply:
    return ErrorReply(code="deadline_exceeded", message="queued past its deadline of 0.25 s", request_id="r.small_2",
                      robot_id="rover-2")


def error_internal() -> ErrorReply:
    return ErrorReply(code="internal", message="server bug: RuntimeError: \u00fcnicode \u2713", field="samples[0]",
                      retry_after_s=0.0)


def batch_request() -> bytes:
    return encode_batch([encode(request_small()), encode(request_small_full())])


def batch_reply() -> bytes:
    return encode_batch([encode(response_small()), encode(error_deadline())], reply=True)


MESSAGES: dict[str, Callable[[], object]] = {
    "request_rc": request_rc,
    "request_fc": request_fc,
    "request_small": request_small,
    "request_small_full": request_small_full,
    "request_small_steps": request_small_no_optional_but_steps,
    "response_rc": response_rc,
    "response_fc_probability": response_fc_probability,
    "response_small": response_small,
    "response_small_probability": response_small_probability,
    "response_no_samples": response_no_samples,
    "error_overloaded": error_overloaded,
    "error_field": error_field,
    "error_bare": error_bare,
    "error_deadline": error_deadline,
    "error_internal": error_internal,
}
BATCHES: dict[str, Callable[[], bytes]] = {"batch_request": batch_request, "batch_reply": batch_reply}


def generate() -> dict[str, bytes]:
    """Every golden file's name and bytes, from today's codec."""
    out = {f"{name}.msgpack": encode(make()) for name, make in MESSAGES.items()}  # type: ignore[arg-type]
    out.update({f"{name}.msgpack": make() for name, make in BATCHES.items()})
    return out


def main() -> int:
    for name, data in generate().items():
        (HERE / name).write_bytes(data)
        print(f"{name}: {len(data)} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
