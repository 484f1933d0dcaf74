"""The client transports against the real server: ``occdiff serve`` in a subprocess (real uvicorn,
real Zenoh router in the server process, a tiny real model), on loopback.

Kept short: a few seconds of load each, few steps per prediction.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
import pytest

pytest.importorskip("torch")

from occdiff.client.loadtest import LoadConfig, room_cube, run_loadtest, verify_response  # noqa: E402
from occdiff.client.transports import ClientConfig, HttpPredictor, PredictionClient  # noqa: E402
from occdiff.client.transports.zenoh import ZenohPredictor  # noqa: E402
from occdiff.shared.cube import CubeGeometry  # noqa: E402
from occdiff.shared.errors import (  # noqa: E402
    FieldValueError,
    GeometryError,
    OccdiffError,
    Unauthorized,
)
from occdiff.shared.protocol import MAX_STEPS, PredictRequest  # noqa: E402
from occdiff.testing import free_port, start_test_server  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]

TOKEN = "integration-token"
STEPS = 3


@pytest.fixture(scope="module")
def servers(tiny_model, tmp_path_factory):
    """Server A (HTTP + Zenoh router) for every test, and server B (HTTP only) for the SIGKILL test,
    started together (each start imports torch: seconds on this CPU). The SIGKILL test runs last."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"OCCDIFF_API_TOKEN": TOKEN}
    with ThreadPoolExecutor(2) as pool:
        # a queue of 16 samples (not the default's 25), so the overload test's 4 x 8 in flight cannot all fit
        fa = pool.submit(start_test_server, tiny_model, http_port=free_port(), zenoh_endpoint=endpoint,
                         server_id="it-a", env=env, log_dir=tmp_path_factory.mktemp("serve-a"),
                         extra_args=["--max-queue-samples", "16"])
        fb = pool.submit(start_test_server, tiny_model, http_port=free_port(), zenoh_endpoint=None,
                         server_id="it-b", env=env, log_dir=tmp_path_factory.mktemp("serve-b"))
        started = []
        try:
            for f in (fa, fb):
                started.append(f.result())
        except BaseException:
            for srv in started:
                srv.kill()
            raise
    box = {"a": started[0], "b": started[1]}
    yield box
    for srv in box.values():
        if srv.alive():
            srv.kill()


@pytest.fixture
def server(servers):
    return servers["a"]


def request_for(i: int, geometry: CubeGeometry, *, robot_id: str = "it-robot", **kw) -> PredictRequest:
    cube = room_cube(np.random.default_rng(i), geometry)
    return PredictRequest.from_cube(cube, request_id=f"{robot_id}-{i}", robot_id=robot_id, geometry=geometry,
                                    origin=(i, 2 * i, -3), **kw)


def test_http_predictor_against_uvicorn(server):
    with HttpPredictor(server.url, token=TOKEN, timeout_s=20) as http:
        info = http.model_info()
        assert info.model_id == "tiny-test" and info.geometry == CubeGeometry()
        req = request_for(0, info.geometry, n_samples=2, steps=STEPS)
        resp = http.submit(req).result(30)
        assert verify_response(req, resp) == [] and resp.timings.steps == STEPS
        # the server's precise errors arrive as the same classes
        bad_geo = CubeGeometry(shape=(23, 32, 32))
        exc = http.submit(request_for(1, bad_geo, steps=STEPS)).exception(30)
        assert isinstance(exc, GeometryError) and exc.field == "geometry" and "GET /v1/model" in exc.message
        # past the protocol's own limits a request cannot be built (the error the server's decoder raises)
        with pytest.raises(FieldValueError) as built:
            request_for(2, info.geometry, steps=MAX_STEPS + 1)
        assert built.value.field == "steps"
    with HttpPredictor(server.url, token="wrong") as http:
        assert isinstance(http.submit(request_for(3, CubeGeometry(), steps=STEPS)).exception(30), Unauthorized)


def test_zenoh_predictor_against_the_server(server):
    with ZenohPredictor([server.zenoh_endpoint], timeout_s=20) as zp:
        assert zp.wait_for_servers(1, timeout_s=10) == {"it-a"}
        info = zp.model_info(timeout_s=10)
        assert info.model_id == "tiny-test"
        # 6 samples: within the server's queue of 8, so none is shed
        reqs = [request_for(i, info.geometry, n_samples=1 + i % 2, steps=STEPS) for i in range(4)]
        futs = [zp.submit(r) for r in reqs]
        for r, f in zip(reqs, futs, strict=True):
            assert verify_response(r, f.result(30)) == []
        # decodes, but not this server's cube: the server's own error comes back
        exc = zp.submit(request_for(9, CubeGeometry(shape=(23, 32, 32)), steps=STEPS)).exception(30)
        assert isinstance(exc, GeometryError) and exc.field == "geometry" and "GET /v1/model" in exc.message, exc


def test_prediction_client_prefers_zenoh_and_reads_the_geometry(server):
    cfg = ClientConfig(robot_id="it-client", zenoh=(server.zenoh_endpoint,), http=(server.url,), token=TOKEN,
                       deadline_s=20)
    with PredictionClient(cfg) as client:
        client._zenoh.wait_for_servers(1, timeout_s=10)
        geo = client.geometry
        cubes = [room_cube(np.random.default_rng(i), geo) for i in range(4)]
        futs = [client.submit_cube(c, (i, 0, 0), n_samples=2, steps=STEPS) for i, c in enumerate(cubes)]
        assert all(f.result(30).origin == (i, 0, 0) for i, f in enumerate(futs))
        results = client.poll()
        assert {r.transport for r in results} == {"zenoh"} and all(r.attempts == 1 for r in results)


def test_overload_sheds_and_loses_nothing(server):
    # 4 robots x 8 in flight against a running batch of 8 plus a queue of 16 samples: at least 8 always over,
    # shed at once (4 x 4 in flight fit, so on a fast machine nothing was shed)
    report = run_loadtest(LoadConfig(zenoh=server.zenoh_endpoint, robots=4, duration_s=2.0, rate=0, in_flight=8,
                                     steps=STEPS, deadline_s=20, progress=False, robot_prefix="ovl"))
    assert report["lost"] == 0 and report["mismatched"] == 0
    assert report["ok"] > 0 and report["shed"] > 0
    assert set(report["errors"]) <= {"overloaded"}


def test_loadtest_over_http_with_token(server):
    report = run_loadtest(LoadConfig(url=server.url, token=TOKEN, robots=2, duration_s=1.5, rate=4, steps=STEPS,
                                     deadline_s=20, progress=False, robot_prefix="lth"))
    assert report["lost"] == 0 and report["mismatched"] == 0 and report["ok"] >= 4
    assert report["transports_used"] == {"http": report["ok"]}


def test_sigkill_and_restart_while_clients_keep_sending(servers):
    """Server A (Zenoh router + HTTP) is killed with SIGKILL mid-run and restarted; server B (HTTP only)
    stays up. The client keeps submitting from a loop that must never block or see an exception:
    it falls back to B over HTTP, then returns to A over Zenoh once A's token is back."""
    a, b = servers["a"], servers["b"]
    cfg = ClientConfig(robot_id="it-kill-robot", zenoh=(a.zenoh_endpoint,), http=(b.url,), token=TOKEN,
                       deadline_s=15, suspend_s=1.0)
    client = PredictionClient(cfg)
    futures: list[Future] = []
    stop = threading.Event()
    loop_errors: list[BaseException] = []
    slow_submits: list[float] = []

    def map_loop() -> None:  # what a robot's loop does: submit and carry on
        i = 0
        geo = CubeGeometry()
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                futures.append(client.submit(request_for(i, geo, robot_id="it-kill-robot", steps=STEPS)))
            except BaseException as exc:  # noqa: BLE001 - the assertion below reports it
                loop_errors.append(exc)
            slow_submits.append(time.perf_counter() - t0)
            i += 1
            stop.wait(0.1)

    try:
        assert client._zenoh.wait_for_servers(1, timeout_s=10) == {"it-a"}
        loop = threading.Thread(target=map_loop, daemon=True)
        loop.start()
        seen: list = []

        def wait_for(transport: str, timeout_s: float) -> bool:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                seen.extend(client.poll())
                if any(r.ok and r.transport == transport for r in seen[-5:]):
                    return True
                time.sleep(0.05)
            return False

        assert wait_for("zenoh", 20)
        a.kill()
        seen.clear()
        assert wait_for("http", 20), "no fallback to HTTP after SIGKILL"
        a = servers["a"] = a.restart()
        seen.clear()
        assert wait_for("zenoh", 30), "did not return to Zenoh after the restart"
        stop.set()
        loop.join(5)
        for f in futures:
            f.exception(30)  # every request ends
        outcomes = [f.exception() for f in futures]
        assert not loop_errors and max(slow_submits) < 0.5
        assert all(e is None or isinstance(e, OccdiffError) for e in outcomes)
        # B was up all along: every request ended with a prediction, none lost
        assert [e for e in outcomes if e is not None] == []
        assert client.stats["http_fallbacks"] > 0
    finally:
        stop.set()
        client.close()


def test_probability_cube_over_http_and_zenoh(server):
    """The real server advertises the probability cube, answers it only when asked, on both transports."""
    from occdiff.shared.cube import FREE, OCCUPIED

    cfg = ClientConfig(robot_id="it-prob", zenoh=(server.zenoh_endpoint,), http=(server.url,), token=TOKEN,
                       deadline_s=20)
    with PredictionClient(cfg) as client, HttpPredictor(server.url, token=TOKEN, timeout_s=20) as hp, \
            ZenohPredictor([server.zenoh_endpoint], timeout_s=20) as zp:
        info = client.model_info(timeout_s=10)
        assert info.probability and info.raw["probability"] is True
        zp.wait_for_servers(1, timeout_s=10)
        for i, predictor in enumerate((hp, zp)):
            req = request_for(40 + i, info.geometry, n_samples=2, steps=STEPS, probability=True)
            resp = predictor.submit(req).result(30)
            assert verify_response(req, resp) == []
            p = resp.probability_cube()
            assert p is not None and p.shape == info.geometry.shape
            cube = req.cube()
            assert np.all(p[cube == OCCUPIED] == 1.0) and np.all(p[cube == FREE] == 0.0)
            plain = predictor.submit(request_for(50 + i, info.geometry, steps=STEPS)).result(30)
            assert plain.probability_cube() is None and not plain.probability
        fut = client.submit_cube(room_cube(np.random.default_rng(7), info.geometry), (0, 0, 0), steps=STEPS,
                                 probability=True)
        assert fut.result(30).probability_cube() is not None
