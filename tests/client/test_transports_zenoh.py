"""ZenohPredictor and PredictionClient over real Zenoh sessions on loopback (a router session and
echo servers standing in for the model)."""

from __future__ import annotations

import random
import threading
import time

import pytest
import zenoh
from transport_fakes import GEOMETRY, EchoServer, echo_response, free_port, make_request, router_config

from occdiff.client.transports import ClientConfig, PredictionClient
from occdiff.client.transports.zenoh import ZenohPredictor, zenoh_config
from occdiff.shared import keys
from occdiff.shared.errors import (
    DeadlineExceeded,
    NoServerAvailable,
    Overloaded,
    TransportError,
)
from occdiff.shared.protocol import ErrorReply
from occdiff.testing import wait_for

pytestmark = pytest.mark.integration


@pytest.fixture
def router():
    port = free_port()
    with zenoh.open(router_config(port)) as session:
        yield f"tcp/127.0.0.1:{port}", session


def wait_until(cond, timeout_s: float = 5.0) -> bool:
    return wait_for(cond, timeout_s, poll_s=0.01)


def test_config_has_no_scouting_and_explicit_endpoints():
    cfg = zenoh_config(["tcp/127.0.0.1:7447"])
    assert '"client"' in cfg.get_json("mode")
    assert cfg.get_json("scouting/multicast/enabled") is False or "false" in str(cfg.get_json("scouting/multicast/enabled"))
    assert "false" in str(cfg.get_json("scouting/gossip/enabled")).lower()
    with pytest.raises(ValueError):
        zenoh_config([])
    with pytest.raises(ValueError):
        zenoh_config(["tcp/127.0.0.1:7447"], mode="router")


def test_opens_in_the_background_once_the_router_comes_up():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with ZenohPredictor([endpoint], timeout_s=3.0, reconnect_s=(0.05, 0.2)) as zp:
        assert not zp.connected and zp.live_servers() == set()
        exc = zp.submit(make_request(0)).exception(1)
        assert isinstance(exc, NoServerAvailable)  # at once: the caller falls back
        time.sleep(0.3)
        with zenoh.open(router_config(port)), EchoServer(endpoint, "s1"):
            assert zp.wait_for_servers(1, timeout_s=5) == {"s1"}
            req = make_request(1, n_samples=2)
            resp = zp.submit(req).result(3)
            assert resp.request_id == req.request_id and (resp.occupied()[:, req.cube() == 2]).all()
        assert zp.stats["connect_failures"] >= 1


def test_concurrent_replies_are_matched_by_request_id(router):
    endpoint, _ = router
    rng = random.Random(0)
    # answers leave in a shuffled order
    server = EchoServer(endpoint, "s1", behavior=lambda r: (time.sleep(rng.random() * 0.05), echo_response(r))[1])
    with server, ZenohPredictor([endpoint], timeout_s=5.0) as zp:
        zp.wait_for_servers(1)
        reqs = [make_request(i, robot_id=f"rob{i % 3}", n_samples=1 + i % 3) for i in range(40)]
        futs = [zp.submit(r) for r in reqs]
        for r, f in zip(reqs, futs, strict=True):
            resp = f.result(5)
            assert (resp.request_id, resp.robot_id, resp.origin, len(resp.samples)) == (
                r.request_id, r.robot_id, r.origin, r.n_samples)
        assert zp.stats["replies"] == 40 and zp.stats["unmatched_replies"] == 0
        assert zp.outstanding() == {}
        # the server was told the budget
        assert all(0 < q.deadline_s <= 5.0 for q in server.received)


def test_timeout_then_late_reply_is_ignored(router):
    endpoint, _ = router
    with EchoServer(endpoint, "s1", delay_s=0.4), ZenohPredictor([endpoint]) as zp:
        zp.wait_for_servers(1)
        t0 = time.monotonic()
        exc = zp.submit(make_request(0), timeout_s=0.15).exception(2)
        assert isinstance(exc, DeadlineExceeded) and 0.1 < time.monotonic() - t0 < 0.4
        assert wait_until(lambda: zp.stats["unmatched_replies"] == 1)
        assert zp.submit(make_request(1), timeout_s=2).result(3).request_id == "rob1-r1"


def test_a_server_that_goes_away_fails_its_requests_at_once(router):
    endpoint, _ = router
    server = EchoServer(endpoint, "s1", delay_s=3.0)
    with ZenohPredictor([endpoint], timeout_s=10) as zp:
        zp.wait_for_servers(1)
        futs = [zp.submit(make_request(i)) for i in range(3)]
        assert wait_until(lambda: len(server.received) == 3)
        t0 = time.monotonic()
        server.close()  # the session ends: its token goes with it
        for f in futs:
            assert isinstance(f.exception(2), TransportError)
        assert time.monotonic() - t0 < 1.0
        assert zp.live_servers() == set() and zp.stats["lost_with_server"] == 3


def test_error_replies_become_tree_errors(router):
    endpoint, _ = router

    def shed(req):
        return ErrorReply("overloaded", "queue full", request_id=req.request_id, robot_id=req.robot_id,
                          retry_after_s=0.5)

    with EchoServer(endpoint, "s1", behavior=shed), ZenohPredictor([endpoint]) as zp:
        zp.wait_for_servers(1)
        exc = zp.submit(make_request(0)).exception(3)
        assert isinstance(exc, Overloaded) and exc.retry_after_s == 0.5 and exc.message == "queue full"


def test_model_description_over_zenoh(router):
    endpoint, _ = router
    model = {"model_id": "echo-model", "geometry": GEOMETRY.to_dict(), "default_steps": 30}
    with EchoServer(endpoint, "s1", model=model), ZenohPredictor([endpoint]) as zp:
        info = zp.model_info(timeout_s=3)
        assert info.model_id == "echo-model" and info.geometry == GEOMETRY
    with EchoServer(endpoint, "s2"), ZenohPredictor([endpoint]) as zp, pytest.raises(NoServerAvailable):
        zp.model_info(timeout_s=0.5)


def test_client_spreads_and_survives_a_server_dying(router):
    endpoint, _ = router
    a = EchoServer(endpoint, "a", delay_s=0.3)
    b = EchoServer(endpoint, "b", delay_s=0.05)
    cfg = ClientConfig(robot_id="rob1", zenoh=(endpoint,), deadline_s=5.0)
    with b, PredictionClient(cfg) as client:
        assert client._zenoh.wait_for_servers(2) == {"a", "b"}
        futs = [client.submit(make_request(i)) for i in range(8)]
        assert wait_until(lambda: len(a.received) >= 1)
        a.close()
        assert sorted(f.result(5).request_id for f in futs) == sorted(f"rob1-r{i}" for i in range(8))
        results = client.poll()
        assert len(results) == 8 and all(r.ok for r in results)
        assert any(r.attempts == 2 for r in results) and {r.server for r in results} == {"b"}


def test_reconnects_after_a_router_restart():
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = zenoh.open(router_config(port))
    try:
        with ZenohPredictor([endpoint]) as zp:
            with EchoServer(endpoint, "s1"):
                assert zp.wait_for_servers(1) == {"s1"}
            router.close()
            assert wait_until(lambda: zp.live_servers() == set())
            router = zenoh.open(router_config(port))
            with EchoServer(endpoint, "s2"):
                assert "s2" in zp.wait_for_servers(1, timeout_s=10)
                assert zp.submit(make_request(0), timeout_s=3).result(4).request_id == "rob1-r0"
    finally:
        router.close()


def test_a_reply_flood_is_handed_off_at_once_and_drops_the_oldest_counted_in_stats(router):
    endpoint, session = router
    zp = ZenohPredictor([endpoint], timeout_s=5.0, queue_capacity=4)
    silent = EchoServer(endpoint, "s1", behavior=lambda r: None)
    with silent, PredictionClient(ClientConfig(robot_id="rob1", zenoh=(endpoint,)), zenoh=zp) as client:
        zp.wait_for_servers(1)
        zp.submit(make_request(0))  # subscribes this robot's predictions key
        assert wait_until(lambda: zp.stats["sent"] == 1)
        pub = session.declare_publisher(keys.predictions_key("rob1"))
        assert wait_until(lambda: pub.matching_status.matching)  # the robot's subscription reached the router
        pub.undeclare()
        gate, busy = threading.Event(), threading.Event()
        handle = zp._handle_reply

        def stuck_handle(payload, origin):  # the dispatcher stuck on its first reply
            busy.set()
            gate.wait(10)
            handle(payload, origin)

        zp._handle_reply = stuck_handle
        session.put(keys.predictions_key("rob1"), b"not msgpack 0")
        assert busy.wait(5)  # the dispatcher holds the first reply before the flood starts
        for i in range(1, 40):
            session.put(keys.predictions_key("rob1"), f"not msgpack {i}".encode())
        # the callback took every sample though the dispatcher took only one: it never waited
        assert wait_until(lambda: zp._replies.received == 40) and busy.is_set()
        assert zp.dropped() == {"replies": 40 - 1 - 4, "liveliness": 0}
        assert zp.stats["dropped_replies"] == 35 and client.stats["zenoh_dropped_replies"] == 35
        # nor did the session: a new server's token reaches the (bounded) liveliness queue meanwhile
        with EchoServer(endpoint, "s2"):
            assert wait_until(lambda: zp._liveliness.received >= 2)
            gate.set()
            # the one in hand and the four newest are handled; the dispatcher then sees s2
            assert wait_until(lambda: zp.stats["undecodable_replies"] == 5)
            assert zp.wait_for_servers(2, timeout_s=5) == {"s1", "s2"}
