"""The Zenoh front-end with real sessions on loopback (fake engine): keys, liveliness, replies, errors, modes."""

from __future__ import annotations

import json
import queue
import threading
import time

import numpy as np
import pytest
import zenoh
from server_fakes import make_request, make_stack

from occdiff import testing
from occdiff.server.zenoh_service import ZenohService, server_config
from occdiff.shared import keys
from occdiff.shared.protocol import ErrorReply, PredictResponse, decode, encode
from occdiff.shared.zenoh_config import zenoh_config
from occdiff.testing import free_port

pytestmark = pytest.mark.integration


def robot_config(endpoint: str) -> zenoh.Config:
    return zenoh_config("client", connect=[endpoint], listen=[])


class Robot:
    """A robot's session: publishes requests to one server, collects what arrives on its predictions key."""

    def __init__(self, endpoint: str, robot_id: str, server_id: str = "test-server") -> None:
        self.robot_id = robot_id
        self.server_id = server_id
        self.session = zenoh.open(robot_config(endpoint))
        self.inbox: queue.Queue = queue.Queue()
        self.sub = self.session.declare_subscriber(keys.predictions_key(robot_id),
                                                   lambda s: self.inbox.put(s.payload.to_bytes()))
        self.pub = self.session.declare_publisher(keys.requests_key(server_id, robot_id),
                                                  congestion_control=zenoh.CongestionControl.BLOCK,
                                                  reliability=zenoh.Reliability.RELIABLE)

    def send(self, data: bytes, key_robot: str | None = None) -> None:
        if key_robot is None:
            self.pub.put(data)
        else:
            self.session.put(keys.requests_key(self.server_id, key_robot), data)

    def wait_declared(self) -> None:
        """Until the server's subscriber matches this robot's publisher: the router has then also taken
        this robot's subscriber, declared before the publisher on the same link, so replies reach it."""
        assert wait_for(lambda: self.pub.matching_status.matching), "the server's subscriber never matched"

    def receive(self, timeout_s: float = 10.0):
        return decode(self.inbox.get(timeout=timeout_s))

    def live_servers(self) -> list[str]:
        return sorted(keys.server_id_from_token(str(r.ok.key_expr))
                      for r in self.session.liveliness().get(keys.SERVERS_WILDCARD, timeout=2) if r.ok)

    def close(self) -> None:
        self.session.close()


def wait_for(pred, timeout_s: float = 10.0) -> bool:
    return testing.wait_for(pred, timeout_s)


@pytest.fixture
def served(zenoh_no_delay):
    """A router-mode ZenohService over a fake-engine stack, and its endpoint."""
    engine, batcher, service = make_stack(max_batch_samples=4, max_queue_samples=4)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    svc = ZenohService(service, endpoint=endpoint, mode="router", config_file=zenoh_no_delay).start()
    svc.announce()
    robots: list[Robot] = []
    try:
        yield engine, service, svc, endpoint, robots
    finally:
        engine.release()
        for r in robots:
            r.close()
        batcher.close(timeout_s=5)
        svc.close()


def test_request_reply_and_liveliness(served):
    _, _, svc, endpoint, robots = served
    robot = Robot(endpoint, "r1")
    robots.append(robot)
    assert wait_for(lambda: robot.live_servers() == ["test-server"])
    robot.wait_declared()
    req = make_request("z1", "r1", n_samples=2)
    robot.send(encode(req))
    out = robot.receive()
    assert isinstance(out, PredictResponse)
    assert (out.request_id, out.robot_id, len(out.samples)) == ("z1", "r1", 2)
    assert out.occupied()[:, req.cube() == 2].all()
    svc.withdraw()
    assert wait_for(lambda: robot.live_servers() == [])


def test_many_requests_none_lost_none_mismatched(served):
    _, _, _, endpoint, robots = served
    a, b = Robot(endpoint, "ra"), Robot(endpoint, "rb")
    robots += [a, b]
    a.wait_declared()
    b.wait_declared()
    n = 40
    got: dict[str, set[str]] = {"ra": set(), "rb": set()}
    # closed loop per robot (the queue holds 4 samples): never shed, every answer to the right robot
    for i in range(n // 2):
        for r in (a, b):
            r.send(encode(make_request(f"{r.robot_id}-{i}", r.robot_id)))
        for r in (a, b):
            msg = r.receive()
            assert isinstance(msg, PredictResponse), msg
            assert msg.robot_id == r.robot_id
            got[r.robot_id].add(msg.request_id)
    assert got["ra"] == {f"ra-{i}" for i in range(n // 2)}
    assert got["rb"] == {f"rb-{i}" for i in range(n // 2)}


def test_bad_payloads_get_error_replies_on_the_robots_key(served):
    _, service, svc, endpoint, robots = served
    robot = Robot(endpoint, "r2")
    robots.append(robot)
    robot.wait_declared()
    robot.send(b"\xc1 not msgpack")
    err = robot.receive()
    assert isinstance(err, ErrorReply) and err.code == "malformed" and err.robot_id == "r2"
    robot.send(encode(make_request("x1", "someone-else")))  # message robot != key robot
    err = robot.receive()
    assert isinstance(err, ErrorReply) and err.code == "bad_value" and err.field == "robot_id"
    robot.send(encode(make_request("x2", "r2", steps=1000)))
    err = robot.receive()
    assert isinstance(err, ErrorReply) and err.field == "steps" and err.request_id == "x2"
    assert 'outcome="bad_request",transport="zenoh"} 3.0' in service.metrics.render().decode()


def test_overload_is_an_error_reply_with_retry_after(served):
    engine, _, _, endpoint, robots = served
    robot = Robot(endpoint, "r3")
    robots.append(robot)
    robot.wait_declared()
    engine.hold()
    for i in range(8):  # 2 samples each: a batch of 4 samples runs, 4 more wait, the rest are shed
        robot.send(encode(make_request(f"o{i}", "r3", n_samples=2)))
    threading.Timer(0.5, engine.release).start()
    msgs = [robot.receive() for _ in range(8)]
    shed = [m for m in msgs if isinstance(m, ErrorReply)]
    ok = [m for m in msgs if isinstance(m, PredictResponse)]
    assert shed and ok and len(shed) + len(ok) == 8
    assert all(m.code == "overloaded" and m.retry_after_s > 0 for m in shed)
    assert {m.request_id for m in msgs} == {f"o{i}" for i in range(8)}


def test_model_description_query(served):
    _, _, _, endpoint, robots = served
    robot = Robot(endpoint, "r4")
    robots.append(robot)
    time.sleep(0.2)
    replies = list(robot.session.get(f"{keys.server_token_key('test-server')}/model", timeout=5))
    info = json.loads(replies[0].ok.payload.to_bytes())
    assert info["model_id"] == "fake-model" and info["geometry"]["shape"] == [3, 4, 4]


def test_client_mode_joins_an_existing_router(zenoh_no_delay):
    engine, batcher, service = make_stack()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router_cfg = server_config(endpoint, "router", zenoh_no_delay)
    with zenoh.open(router_cfg):
        svc = ZenohService(service, endpoint=endpoint, mode="client").start()
        robot = Robot(endpoint, "r5")
        try:
            svc.announce()
            assert wait_for(lambda: robot.live_servers() == ["test-server"])
            robot.wait_declared()
            robot.send(encode(make_request("c1", "r5")))
            out = robot.receive()
            assert isinstance(out, PredictResponse) and out.request_id == "c1"
        finally:
            robot.close()
            batcher.close(timeout_s=5)
            svc.close()


def test_a_busy_endpoint_is_a_config_error(zenoh_no_delay):
    from occdiff.shared.errors import ConfigError

    _, batcher, service = make_stack()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        with ZenohService(service, endpoint=endpoint, mode="router", config_file=zenoh_no_delay):
            with pytest.raises(ConfigError, match="cannot open a Zenoh router session"):
                ZenohService(service, endpoint=endpoint, mode="router", config_file=zenoh_no_delay).start()
    finally:
        batcher.close(timeout_s=5)


def test_a_flood_is_handed_off_at_once_and_drops_the_oldest_counted_in_metrics(zenoh_no_delay):
    engine, batcher, service = make_stack(max_batch_samples=4, max_queue_samples=64)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    gate, busy = threading.Event(), threading.Event()
    handle = service.handle

    def stuck_handle(*args, **kwargs):  # the intake thread stuck on its first request
        busy.set()
        gate.wait(10)
        return handle(*args, **kwargs)

    service.handle = stuck_handle
    svc = ZenohService(service, endpoint=endpoint, mode="router", queue_capacity=4, config_file=zenoh_no_delay).start()
    svc.announce()
    robot = Robot(endpoint, "flood")
    try:
        robot.wait_declared()
        robot.send(encode(make_request("f-0", "flood")))
        assert busy.wait(5)
        for i in range(1, 41):
            robot.send(encode(make_request(f"f-{i}", "flood")))
        # the callback took every sample though nothing was taken off its queue: it never waited
        assert wait_for(lambda: svc._intake.received == 41)
        assert svc._intake.dropped == 40 - 4
        # nor did the session: the model query is answered while the intake is stuck
        replies = [r for r in robot.session.get(f"{keys.server_token_key('test-server')}/model", timeout=5) if r.ok]
        assert json.loads(replies[0].ok.payload.to_bytes())["model_id"] == "fake-model"
        text = service.metrics.render().decode()
        assert 'occdiff_zenoh_handoff_dropped_total{queue="requests"} 36.0' in text
        assert 'occdiff_zenoh_handoff_dropped_total{queue="model_queries"} 0.0' in text
        gate.set()
        # the oldest were dropped: what is answered is the one in hand and the four newest
        got = {robot.receive().request_id for _ in range(5)}
        assert got == {"f-0", "f-37", "f-38", "f-39", "f-40"}
        with pytest.raises(queue.Empty):
            robot.inbox.get(timeout=0.5)
    finally:
        gate.set()
        robot.close()
        batcher.close(timeout_s=5)
        svc.close()


def test_probability_over_zenoh(zenoh_no_delay):
    from server_fakes import ProbabilityFakeEngine

    engine, batcher, service = make_stack(ProbabilityFakeEngine(), max_batch_samples=4, max_queue_samples=4)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    svc = ZenohService(service, endpoint=endpoint, mode="router", config_file=zenoh_no_delay).start()
    svc.announce()
    robot = Robot(endpoint, "rp")
    try:
        time.sleep(0.2)
        replies = list(robot.session.get(f"{keys.server_token_key('test-server')}/model", timeout=5))
        assert json.loads(replies[0].ok.payload.to_bytes())["probability"] is True
        robot.send(encode(make_request("zp", "rp", n_samples=2, probability=True)))
        out = robot.receive()
        assert isinstance(out, PredictResponse) and out.request_id == "zp"
        assert np.allclose(out.probability_cube(), out.occupied().mean(axis=0), atol=0.5 / 255)
    finally:
        robot.close()
        batcher.close(timeout_s=5)
        svc.close()
