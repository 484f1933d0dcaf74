"""``occdiff serve`` with the real engine (tiny U-Net saved to a tmp dir): both transports, drain, SIGKILL + restart."""

from __future__ import annotations

import os
import queue
import threading
import time

import httpx
import numpy as np
import pytest
import zenoh

from occdiff.shared import keys
from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED
from occdiff.shared.protocol import CONTENT_TYPE, ErrorReply, PredictRequest, PredictResponse, decode, encode
from occdiff.shared.zenoh_config import zenoh_config
from occdiff.testing import free_port, start_test_server

pytestmark = [pytest.mark.integration, pytest.mark.slow]

MSGPACK = {"content-type": CONTENT_TYPE}


def observed_cube(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cube = np.zeros(DEFAULT_GEOMETRY.shape, dtype=np.uint8)
    cube[:3] = FREE
    cube[rng.random(cube.shape) < 0.02] = OCCUPIED
    return cube


def request(request_id: str, robot_id: str, *, steps: int = 2, n_samples: int = 1, seed: int = 7) -> PredictRequest:
    return PredictRequest.from_cube(observed_cube(), request_id=request_id, robot_id=robot_id,
                                    geometry=DEFAULT_GEOMETRY, origin=(10, -4, 0), n_samples=n_samples, steps=steps,
                                    seed=seed)


def robot_session(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh_config("client", connect=[endpoint], listen=[]))


def zenoh_roundtrip(session: zenoh.Session, inbox: queue.Queue, req: PredictRequest, server_id: str,
                    timeout_s: float = 30.0) -> object:
    session.put(keys.requests_key(server_id, req.robot_id), encode(req),
                congestion_control=zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            msg = decode(inbox.get(timeout=max(0.01, deadline - time.monotonic())))
        except queue.Empty:
            break
        if getattr(msg, "request_id", None) == req.request_id:
            return msg
    raise AssertionError(f"no Zenoh answer to {req.request_id} within {timeout_s} s")


def metric(url: str, name: str) -> int:
    text = httpx.get(url + "/metrics", timeout=5).text
    return int(next(float(line.split()[1]) for line in text.splitlines() if line.startswith(name + " ")))


def test_real_engine_same_answer_over_http_and_zenoh_in_process(tiny_model):
    from occdiff.server.engine import Engine
    from occdiff.server.serve import serve
    from occdiff.server.settings import Settings

    engine = Engine.from_dir(tiny_model, device="cpu", threads=1, max_batch_samples=4)
    port, zport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    cfg = Settings(model=tiny_model, http=("127.0.0.1", port), zenoh=endpoint, server_id="real-1",
                   max_batch_samples=4, max_queue_samples=16, latency_budget_s=120.0)
    stop, ready = threading.Event(), threading.Event()
    th = threading.Thread(target=serve, args=(engine, cfg), kwargs={"stop": stop, "on_ready": lambda _: ready.set()})
    th.start()
    session = None
    try:
        assert ready.wait(60)
        url = f"http://127.0.0.1:{port}"
        info = httpx.get(url + "/v1/model", timeout=10).json()
        assert info["model_id"] == "tiny-test" and info["geometry"] == DEFAULT_GEOMETRY.to_dict()
        assert info["latency_budget_s"] == 120.0 and info["precision"] == "fp32"  # auto on CPU
        req = request("same-1", "rz", n_samples=2, steps=3)
        r = httpx.post(url + "/v1/predict", content=encode(req), headers=MSGPACK, timeout=60)
        assert r.status_code == 200, r.content[:300]
        via_http = decode(r.content)
        assert isinstance(via_http, PredictResponse) and via_http.model_id == "tiny-test"
        occ = via_http.occupied()
        cube = req.cube()
        assert occ.shape == (2, *DEFAULT_GEOMETRY.shape)
        assert occ[:, cube == OCCUPIED].all() and not occ[:, cube == FREE].any()  # inpainting keeps observations

        session = robot_session(endpoint)
        inbox: queue.Queue = queue.Queue()
        session.declare_subscriber(keys.predictions_key("rz"), lambda s: inbox.put(s.payload.to_bytes()))
        time.sleep(0.3)
        via_zenoh = zenoh_roundtrip(session, inbox, req, "real-1")
        assert isinstance(via_zenoh, PredictResponse)
        assert via_zenoh.samples == via_http.samples  # same seed, same engine: same bytes whichever transport
        text = httpx.get(url + "/metrics", timeout=10).text
        assert 'outcome="ok",transport="http"} 1.0' in text and 'outcome="ok",transport="zenoh"} 1.0' in text
    finally:
        if session is not None:
            session.close()
        stop.set()
        th.join(60)
    assert not th.is_alive()


def _cpu_precision() -> str:
    import torch

    from occdiff.model.devices import bf16_support

    return "bf16" if bf16_support(torch.device("cpu"))[0] else "fp32"


def test_serve_refuses_a_precision_the_cpu_cannot_run(tiny_model, tmp_path):
    import subprocess
    import sys

    env = {**os.environ, "OCCDIFF_CPU_BF16": "0"}  # the no-bf16 path on any CPU
    proc = subprocess.run([sys.executable, "-m", "occdiff", "serve", "--model", str(tiny_model), "--precision", "bf16",
                           "--http", f"127.0.0.1:{free_port()}", "--zenoh", "off"],
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert "--precision bf16 cannot run on cpu" in last and "Traceback" not in proc.stderr


def test_subprocess_survives_sigkill_restart_and_drains_on_sigterm(tiny_model, tmp_path):
    port, zport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    precision = _cpu_precision()  # bf16 where this CPU runs it, else fp32
    srv = start_test_server(tiny_model, http_port=port, zenoh_endpoint=endpoint, server_id="sub-1",
                            extra_args=["--max-batch-samples", "2", "--max-queue-samples", "8", "--precision",
                                        precision],
                            log_dir=tmp_path)
    try:
        assert httpx.get(srv.url + "/v1/model", timeout=10).json()["precision"] == precision
        # 1. SIGKILL while a client keeps sending; after the restart it is served again, never mismatched
        session = robot_session(endpoint)
        inbox: queue.Queue = queue.Queue()
        session.declare_subscriber(keys.predictions_key("zk"), lambda s: inbox.put(s.payload.to_bytes()))
        try:
            time.sleep(0.3)
            assert isinstance(zenoh_roundtrip(session, inbox, request("z-before", "zk"), "sub-1"), PredictResponse)
            outcomes: list[tuple[str, str]] = []
            stop = threading.Event()

            def keep_sending() -> None:
                i = 0
                with httpx.Client(base_url=srv.url, timeout=20) as c:
                    while not stop.is_set() and i < 500:
                        rid = f"k{i}"
                        i += 1
                        try:
                            r = c.post("/v1/predict", content=encode(request(rid, "rk")), headers=MSGPACK)
                        except httpx.TransportError:
                            outcomes.append((rid, "transport"))
                            time.sleep(0.05)
                            continue
                        msg = decode(r.content)
                        if isinstance(msg, PredictResponse):
                            assert msg.request_id == rid, (rid, msg.request_id)
                            outcomes.append((rid, "ok"))
                        else:
                            assert isinstance(msg, ErrorReply) and msg.request_id in (rid, None)
                            outcomes.append((rid, msg.code))

            client = threading.Thread(target=keep_sending)
            client.start()
            time.sleep(1.0)
            srv.kill()
            time.sleep(0.5)
            srv = srv.restart()
            time.sleep(1.0)
            stop.set()
            client.join(60)
            kinds = [k for _, k in outcomes]
            assert "transport" in kinds, kinds  # the kill was seen
            first_fail = kinds.index("transport")
            assert "ok" in kinds[:first_fail] and "ok" in kinds[first_fail:], kinds
            assert set(kinds) <= {"ok", "transport", "shutting_down"}, kinds
            # the robot's Zenoh session reconnects to the restarted router by itself
            deadline = time.monotonic() + 20
            got = None
            while got is None and time.monotonic() < deadline:
                try:
                    got = zenoh_roundtrip(session, inbox, request(f"z-after-{time.monotonic():.3f}", "zk"),
                                          "sub-1", timeout_s=3)
                except AssertionError:
                    continue
            assert isinstance(got, PredictResponse)
        finally:
            session.close()
        # 2. SIGTERM with requests in flight: every accepted one is answered, then exit 0
        results: dict[str, object] = {}

        def send(i: int) -> None:
            with httpx.Client(base_url=srv.url, timeout=60) as c:
                # 40 tiny-model steps take ~0.6 s: long enough for the metrics poll below to see all three inside
                r = c.post("/v1/predict", content=encode(request(f"t{i}", f"r{i}", steps=40)), headers=MSGPACK)
                results[f"t{i}"] = (r.status_code, decode(r.content))

        senders = [threading.Thread(target=send, args=(i,)) for i in range(3)]
        for s in senders:
            s.start()
        deadline = time.monotonic() + 30
        inside = 0
        while time.monotonic() < deadline and inside < 3:  # all 3 received: some running, the rest queued
            inside = sum(metric(srv.url, name) for name in ("occdiff_queue_depth", "occdiff_running_requests"))
            time.sleep(0.02)
        assert inside == 3
        assert srv.terminate(60) == 0, srv.log()[-2000:]
        for s in senders:
            s.join(60)
        for rid, (status, msg) in results.items():
            assert status == 200 and isinstance(msg, PredictResponse) and msg.request_id == rid
        assert len(results) == 3

    finally:
        if srv.alive():
            srv.terminate(60)
