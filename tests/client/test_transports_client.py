"""PredictionClient routing, fallback and retries, with scripted predictors (the pure core).

The same behaviours run against real Zenoh sessions in test_transports_zenoh.py and against the
real server in tests/integration/test_client_server.py.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from concurrent.futures import Future

import numpy as np
import pytest
from transport_fakes import GEOMETRY, echo_response, make_request

from occdiff.client.transports import ClientConfig, ModelInfo, PredictionClient, choose_server
from occdiff.client.transports.base import fail_future, resolve_future
from occdiff.shared.errors import (
    DeadlineExceeded,
    FieldValueError,
    NoServerAvailable,
    OccdiffError,
    Overloaded,
    TransportError,
)


class Scripted:
    """A predictor whose answer to each attempt is ``behavior(request, server) -> response |
    exception | None`` (None: silent until the attempt's timeout), after ``delay_s``."""

    def __init__(self, name: str, behavior=None, *, url: str | None = None, delay_s: float = 0.0,
                 live: set[str] | None = None) -> None:
        self.name = name
        self.url = url
        self.behavior = behavior or (lambda req, server: echo_response(req))
        self.delay_s = delay_s
        self.delays: dict[str | None, float] = {}
        self.live = set(live or ())
        self.calls: list[tuple[str, str | None, float]] = []
        self.listeners = []
        self.closed = False
        self.model: ModelInfo | Exception = NoServerAvailable("no model here")

    def submit(self, request, *, timeout_s=None, server_id=None):
        self.calls.append((request.request_id, server_id, timeout_s))
        fut: Future = Future()

        def answer() -> None:
            out = self.behavior(request, server_id)
            if out is None:
                threading.Timer(max(0.0, timeout_s - delay), fail_future,
                                (fut, DeadlineExceeded("scripted timeout"))).start()
            elif isinstance(out, BaseException):
                fail_future(fut, out)
            else:
                resolve_future(fut, out)

        delay = self.delays.get(server_id, self.delay_s)
        if delay:
            threading.Timer(delay, answer).start()
        else:
            answer()
        return fut

    def live_servers(self):
        return set(self.live)

    def add_listener(self, fn):
        self.listeners.append(fn)

    def set_live(self, server: str, alive: bool) -> None:
        (self.live.add if alive else self.live.discard)(server)
        for fn in self.listeners:
            fn(server, alive)

    def model_info(self, *, timeout_s=5.0):
        if isinstance(self.model, Exception):
            raise self.model
        return self.model

    def close(self):
        self.closed = True


def make_client(zenoh=None, http=(), **kw) -> PredictionClient:
    cfg = ClientConfig(robot_id="rob1", zenoh=("tcp/127.0.0.1:1",) if zenoh else (),
                       http=tuple(p.url for p in http) or (() if zenoh else ("http://unused",)), **kw)
    return PredictionClient(cfg, zenoh=zenoh, http=list(http))


def test_choose_server():
    assert choose_server([], {}, 0) is None
    assert choose_server(["b", "a"], {"a": 2, "b": 1}, 0) == "b"
    # ties go in turn
    assert [choose_server(["a", "b", "c"], {}, t) for t in range(4)] == ["a", "b", "c", "a"]
    assert [choose_server(["a", "b"], {"a": 5}, t, "round_robin") for t in range(3)] == ["a", "b", "a"]


def test_zenoh_first_http_when_no_server_is_live():
    z = Scripted("zenoh", live={"s1"})
    h = Scripted("http", url="http://h1")
    with make_client(z, [h]) as c:
        r = c.submit(make_request(0)).result(2)
        assert r.request_id == "rob1-r0" and [x[1] for x in z.calls] == ["s1"] and not h.calls
        z.set_live("s1", False)
        c.submit(make_request(1)).result(2)
        assert len(h.calls) == 1 and len(z.calls) == 1
        res = c.poll()
        assert [(x.transport, x.server, x.attempts, x.ok) for x in res] == [
            ("zenoh", "s1", 1, True), ("http", "http://h1", 1, True)]
        assert c.poll() == []


def test_requests_spread_over_live_servers():
    z = Scripted("zenoh", live={"a", "b", "c"}, delay_s=0.2)
    with make_client(z) as c:
        futs = [c.submit(make_request(i)) for i in range(9)]
        [f.result(3) for f in futs]
    assert Counter(x[1] for x in z.calls) == {"a": 3, "b": 3, "c": 3}


@pytest.mark.parametrize(("strategy", "most_on_slow"), [("least_outstanding", 2),
                                                    pytest.param("round_robin", 5, marks=pytest.mark.slow)])
def test_least_outstanding_avoids_a_slow_server(strategy, most_on_slow):
    z = Scripted("zenoh", live={"slow", "fast"})
    z.delays = {"slow": 1.0, "fast": 0.01}
    with make_client(z, strategy=strategy) as c:
        futs = []
        for i in range(10):
            futs.append(c.submit(make_request(i)))
            time.sleep(0.03)
        [f.result(3) for f in futs]
    on_slow = sum(1 for x in z.calls if x[1] == "slow")
    assert 1 <= on_slow <= most_on_slow
    if strategy == "round_robin":
        assert on_slow == 5


def test_deadline_miss_falls_back_to_http_and_zenoh_returns_when_server_reappears():
    z = Scripted("zenoh", lambda req, s: None, live={"s1"})  # silent
    h = Scripted("http", url="http://h1")
    with make_client(z, [h], deadline_s=1.0, suspend_s=30.0) as c:
        t0 = time.monotonic()
        r = c.submit(make_request(0)).result(3)
        took = time.monotonic() - t0
        # half the budget on Zenoh, then HTTP with what is left
        assert r.request_id == "rob1-r0" and 0.4 < took < 0.9
        assert z.calls[0][2] == pytest.approx(0.5, abs=0.05)
        # the silent server is passed over while suspended: straight to HTTP
        c.submit(make_request(1)).result(2)
        assert len(z.calls) == 1 and len(h.calls) == 2
        # its token comes back: Zenoh again
        z.behavior = lambda req, s: echo_response(req)
        z.set_live("s1", True)
        c.submit(make_request(2)).result(2)
        assert len(z.calls) == 2 and len(h.calls) == 2
        assert c.stats["http_fallbacks"] == 2 and c.stats["retries"] == 1


def test_request_lost_with_a_dying_server_is_sent_to_another():
    def behavior(req, server):
        return TransportError(f"server {server} went away") if server == "a" else echo_response(req)

    z = Scripted("zenoh", behavior, live={"a", "b"})
    with make_client(z) as c:
        futs = [c.submit(make_request(i)) for i in range(6)]
        assert sorted(f.result(2).request_id for f in futs) == sorted(f"rob1-r{i}" for i in range(6))
        results = c.poll()
    assert all(r.server == "b" and r.ok for r in results)
    assert any(r.attempts == 2 for r in results)


def test_shed_requests_go_to_another_server_of_the_same_transport_only():
    shed = Overloaded("queue full", retry_after_s=0.5)
    z = Scripted("zenoh", lambda req, s: shed if s == "a" else echo_response(req), live={"a", "b"})
    with make_client(z) as c:
        for i in range(4):
            assert c.submit(make_request(i)).result(2)
    z = Scripted("zenoh", lambda req, s: shed, live={"a"})
    h = Scripted("http", url="http://h1")
    with make_client(z, [h]) as c:
        exc = c.submit(make_request(0)).exception(2)
    assert exc is shed and not h.calls


def test_bad_requests_are_not_retried():
    bad = FieldValueError("field 'steps' = 5000 is out of range", field="steps")
    z = Scripted("zenoh", lambda req, s: bad, live={"a", "b"})
    h = Scripted("http", url="http://h1")
    with make_client(z, [h]) as c:
        assert c.submit(make_request(0)).exception(2) is bad
    assert len(z.calls) == 1 and not h.calls


def test_retries_are_bounded():
    z = Scripted("zenoh", lambda req, s: TransportError("gone"), live={"a", "b", "c", "d"})
    h = Scripted("http", lambda req, s: TransportError("refused"), url="http://h1")
    with make_client(z, [h], max_attempts=3, suspend_s=0) as c:
        exc = c.submit(make_request(0)).exception(2)
        assert isinstance(exc, TransportError)
        assert len(z.calls) + len(h.calls) == 3
        assert c.poll()[0].attempts == 3


def test_deadline_ends_a_request_nobody_answers():
    z = Scripted("zenoh", lambda req, s: None, live={"a"})
    with make_client(z, deadline_s=0.3, max_attempts=10) as c:
        t0 = time.monotonic()
        exc = c.submit(make_request(0)).exception(2)
        assert isinstance(exc, DeadlineExceeded) and time.monotonic() - t0 < 0.6


def test_waits_for_a_server_to_appear_within_the_deadline():
    z = Scripted("zenoh", live=set())
    with make_client(z, deadline_s=2.0) as c:
        fut = c.submit(make_request(0))
        time.sleep(0.3)
        assert not fut.done()
        z.set_live("late", True)
        assert fut.result(2).request_id == "rob1-r0"
        assert c.stats["waited_for_server"] == 1
    z = Scripted("zenoh", live=set())
    with make_client(z, deadline_s=0.3) as c:
        assert isinstance(c.submit(make_request(0)).exception(2), NoServerAvailable)


def test_callbacks_tags_and_a_failing_callback():
    z = Scripted("zenoh", live={"a"})
    got = []

    def bad_callback(res):
        raise RuntimeError("user bug")

    with make_client(z) as c:
        c.submit(make_request(0), callback=got.append, tag=("fc", 3)).result(2)
        c.submit(make_request(1), callback=bad_callback).result(2)
        assert c.submit(make_request(2)).result(2)  # the client carries on
    assert got[0].tag == ("fc", 3) and got[0].ok and got[0].latency_s >= 0


def test_poll_keeps_at_most_max_results():
    z = Scripted("zenoh", live={"a"})
    with make_client(z, max_results=3) as c:
        for i in range(5):
            c.submit(make_request(i)).result(2)
        assert [r.request_id for r in c.poll()] == ["rob1-r2", "rob1-r3", "rob1-r4"]
        assert c.stats["results_dropped"] == 2


def test_close_ends_everything_with_tree_errors():
    z = Scripted("zenoh", lambda req, s: None, live={"a"})
    c = make_client(z, deadline_s=30)
    futs = [c.submit(make_request(i)) for i in range(3)]
    c.close()
    assert all(isinstance(f.exception(1), TransportError) for f in futs)
    assert isinstance(c.submit(make_request(9)).exception(1), TransportError)
    assert z.closed
    c.close()


def test_a_raising_predictor_never_reaches_the_caller():
    class Raising(Scripted):
        def submit(self, request, **kw):
            raise RuntimeError("bug")

    with make_client(Raising("zenoh", live={"a"}), max_attempts=2) as c:
        exc = c.submit(make_request(0)).exception(2)
    assert isinstance(exc, OccdiffError)


def test_model_info_http_first_then_zenoh_and_submit_cube():
    info = ModelInfo(model_id="m", geometry=GEOMETRY)
    z = Scripted("zenoh", live={"a"})
    h = Scripted("http", url="http://h1")
    h.model = NoServerAvailable("down")
    z.model = info
    with make_client(z, [h]) as c:
        assert c.geometry == GEOMETRY
        cube = np.zeros(GEOMETRY.shape, dtype=np.uint8)
        cube[0, 0, 1] = 2
        resp = c.submit_cube(cube, (1, 2, 3), n_samples=2).result(2)
        assert resp.origin == (1, 2, 3) and resp.occupied().shape == (2, *GEOMETRY.shape)
        assert resp.request_id.startswith("rob1-")
    z.model = NoServerAvailable("no answer")
    with make_client(z, [h]) as c, pytest.raises(NoServerAvailable, match="down"):
        c.model_info()


def test_config_validates():
    for kw in ({"robot_id": "a/b", "http": "http://x"}, {"robot_id": "r"}, {"robot_id": "r", "http": "http://x",
               "deadline_s": 0}, {"robot_id": "r", "http": "http://x", "max_attempts": 0},
               {"robot_id": "r", "http": "http://x", "strategy": "random"}):
        with pytest.raises(ValueError):
            ClientConfig(**kw)
    assert ClientConfig(robot_id="r", http="http://x").http == ("http://x",)


def test_a_slow_only_server_is_not_passed_over():
    # no HTTP and no other server: suspending it would only delay the next requests
    z = Scripted("zenoh", lambda req, s: None, live={"only"})
    with make_client(z, deadline_s=0.2, suspend_s=30.0) as c:
        assert isinstance(c.submit(make_request(0)).exception(2), DeadlineExceeded)
        z.behavior = lambda req, s: echo_response(req)
        t0 = time.monotonic()
        assert c.submit(make_request(1), deadline_s=5).result(2)
        assert time.monotonic() - t0 < 0.2
