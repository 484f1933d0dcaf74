"""Zenoh request/reply: the pub/sub pair the transport uses against a queryable answered through
``session.get``, side by side in one run, on loopback.

Topology as deployed: the server's session is the router (``mode="router"``, listening on
``tcp/127.0.0.1:PORT``), the robot's a client session connected to it; scouting off. Both variants carry the
golden v1 request (``request_rc``) and reply (``response_rc``) bytes, and on both the server answers from a
thread of its own (the callback only hands over, as in ``server/zenoh_service.py``):

- **pubsub**: the robot puts on ``.../servers/{id}/requests/{robot}`` (reliable, congestion control BLOCK),
  the server puts the reply on ``.../predictions/{robot}``, the robot's subscriber matches it by request id;
- **query_callback** / **query_channel**: the robot calls ``session.get(key, handler, payload=request)``
  with a Python callback or a FIFO channel per query as the handler; the server's queryable answers with
  ``query.reply``.

Timed: one request at a time (the round trip, ``--rounds`` each, interleaved in blocks), and ``--burst``
requests sent at once: the time until the last reply and the time the caller's thread spent sending (a
robot's map loop must not wait on the network).

    python -m occdiff.bench.zenoh_rpc --json bench/results/zenoh-rpc-cpu.json
"""

from __future__ import annotations

import argparse
import importlib.metadata
import queue
import socket
import statistics
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from occdiff.bench import module_main, write_json
from occdiff.shared.machine import describe_machine as machine

if TYPE_CHECKING:
    import zenoh

GOLDEN = Path(__file__).resolve().parents[1] / "tests" / "shared" / "golden"
REQ_KEY = "occdiff/v1/servers/bench/requests/robot-1"
REPLY_KEY = "occdiff/v1/predictions/robot-1"
QUERY_KEY = "occdiff/v1/servers/bench/query/robot-1"
Wait = Callable[[float], bool]  # blocks up to a timeout for a request's reply; True when it came


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """Both variants' server side on the router session; one answering thread."""

    def __init__(self, session: zenoh.Session, reply: bytes) -> None:
        import zenoh

        self.reply = reply
        self.todo: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.pub = session.declare_publisher(REPLY_KEY, congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE)
        self.sub = session.declare_subscriber(REQ_KEY, lambda s: self.todo.put(("put", s.payload.to_bytes())))
        self.qbl = session.declare_queryable(QUERY_KEY, lambda q: self.todo.put(("query", q)))
        self.thread = threading.Thread(target=self.loop, daemon=True)
        self.thread.start()

    def loop(self) -> None:
        while True:
            kind, item = self.todo.get()
            if kind == "stop":
                return
            if kind == "put":
                rid = item[:8]  # the request id the robot matches on, in front of the payload
                self.pub.put(rid + self.reply)
            else:
                item.reply(QUERY_KEY, item.payload.to_bytes()[:8] + self.reply)
                item.drop()

    def close(self) -> None:
        self.todo.put(("stop", None))
        self.thread.join(5)


class Robot:
    def __init__(self, session: zenoh.Session, request: bytes) -> None:
        import zenoh

        self.session = session
        self.request = request
        self.waiting: dict[bytes, threading.Event] = {}
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(REPLY_KEY, self._on_reply)
        self.pub = session.declare_publisher(REQ_KEY, congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE)
        self.seq = 0

    def _on_reply(self, sample: zenoh.Sample) -> None:
        rid = sample.payload.to_bytes()[:8]
        with self.lock:
            ev = self.waiting.pop(rid, None)
        if ev is not None:
            ev.set()

    def _rid(self) -> bytes:
        self.seq += 1
        return self.seq.to_bytes(8, "big")

    def pubsub(self) -> Wait:
        rid, ev = self._rid(), threading.Event()
        with self.lock:
            self.waiting[rid] = ev
        self.pub.put(rid + self.request)
        return ev.wait

    def query_callback(self) -> Wait:
        """``session.get`` with a Python callback: the reply arrives on a thread of the binding's."""
        rid, ev = self._rid(), threading.Event()

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None and reply.ok.payload.to_bytes()[:8] == rid:
                ev.set()

        self.session.get(QUERY_KEY, on_reply, **self._query(rid))
        return ev.wait

    def query_channel(self) -> Wait:
        """``session.get`` into a FIFO channel per query, read by the waiter."""
        import zenoh

        rid = self._rid()
        replies = self.session.get(QUERY_KEY, zenoh.handlers.FifoChannel(2), **self._query(rid))

        def wait(timeout: float) -> bool:
            reply = replies.recv()  # ends with the query: a reply, or none by its timeout
            return reply.ok is not None and reply.ok.payload.to_bytes()[:8] == rid

        return wait

    def _query(self, rid: bytes) -> dict[str, Any]:
        import zenoh

        # no consolidation: a reply is handed over as it arrives, not held until the query is final
        return {"payload": rid + self.request, "timeout": 10.0, "consolidation": zenoh.ConsolidationMode.NONE,
                "congestion_control": zenoh.CongestionControl.BLOCK}


def round_trip(send: Callable[[], Wait]) -> float:
    t = time.perf_counter()
    if not send()(10.0):
        raise RuntimeError("no reply within 10 s")
    return time.perf_counter() - t


def burst(send: Callable[[], Wait], n: int) -> tuple[float, float]:
    """Seconds the caller spent sending ``n`` requests, and until the last reply."""
    t = time.perf_counter()
    waits = [send() for _ in range(n)]
    sent = time.perf_counter() - t
    for wait in waits:
        if not wait(30.0):
            raise RuntimeError("a burst reply did not come within 30 s")
    return sent, time.perf_counter() - t


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rounds", type=int, default=400, help="round trips per variant")
    parser.add_argument("--block", type=int, default=20, help="round trips per variant before switching")
    parser.add_argument("--burst", type=int, default=64, help="requests in flight at once")
    parser.add_argument("--bursts", type=int, default=15, help="bursts per variant")
    parser.add_argument("--json", type=Path)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from occdiff.client.transports.zenoh import zenoh_config
    from occdiff.server.zenoh_service import server_config

    host = {**machine(), "eclipse-zenoh": importlib.metadata.version("eclipse-zenoh")}
    request = (GOLDEN / "request_rc.msgpack").read_bytes()
    reply = (GOLDEN / "response_rc.msgpack").read_bytes()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(server_config(endpoint, "router"))
    robot_session = zenoh.open(zenoh_config([endpoint]))
    server = Server(router, reply)
    robot = Robot(robot_session, request)
    time.sleep(0.5)  # declarations propagate
    variants = {"pubsub": robot.pubsub, "query_callback": robot.query_callback, "query_channel": robot.query_channel}
    try:
        for send in variants.values():
            for _ in range(20):
                round_trip(send)  # warm
        rtt: dict[str, list[float]] = {k: [] for k in variants}
        for _ in range(max(1, args.rounds // args.block)):
            for name, send in variants.items():
                rtt[name] += [round_trip(send) for _ in range(args.block)]
        bursts: dict[str, list[tuple[float, float]]] = {k: [] for k in variants}
        for _ in range(args.bursts):
            for name, send in variants.items():
                bursts[name].append(burst(send, args.burst))
    finally:
        server.close()
        robot_session.close()
        router.close()

    def ms(ts: list[float], q: float) -> float:
        return round(statistics.quantiles(ts, n=100)[int(q) - 1] * 1e3, 3) if q != 50 else round(
            statistics.median(ts) * 1e3, 3)

    results = {name: {"round_trip_median_ms": ms(rtt[name], 50), "round_trip_p90_ms": ms(rtt[name], 90),
                      "round_trip_p99_ms": ms(rtt[name], 99), "round_trips": len(rtt[name]),
                      f"burst_{args.burst}_median_ms": round(statistics.median(b[1] for b in bursts[name]) * 1e3, 3),
                      "caller_us_per_request": round(statistics.median(b[0] for b in bursts[name]) / args.burst * 1e6, 1),
                      "bursts": len(bursts[name])} for name in variants}
    for name in variants:
        print(name, results[name])
    if args.json is not None:
        report = {"bench": "zenoh_rpc", "machine": host, "args": {k: v for k, v in vars(args).items() if k != "json"},
                  "payload_bytes": {"request": len(request) + 8, "reply": len(reply) + 8}, "results": results}
        write_json(args.json, report, end="\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__.splitlines()[0]))
