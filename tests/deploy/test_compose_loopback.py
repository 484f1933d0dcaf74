"""compose.yaml on loopback: the router and two server replicas run the exact ``command`` and
``environment`` of their compose services (hosts and ports rewritten to 127.0.0.1 and free ports, the
model directory to a tiny model saved for the test); four robots use the robots' environment.

Both servers must get work; one is SIGKILLed mid-run; the robots must carry on with the other and every
request must end with a correct prediction (none lost, none answered twice). The image's HEALTHCHECK
command is run against the live and the killed server too.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from compose_file import ROOT, free_port, load_compose, service_process

pytestmark = [pytest.mark.integration, pytest.mark.slow]

TOKEN = "loopback-test-token"
HOST_ENV = {"OCCDIFF_DEPLOY_API_TOKEN": TOKEN}  # compose's token path on, end to end
N_ROBOTS = 4
STEPS = 2  # tiny model, two diffusion steps: the test is about routing, not sampling quality


def _tiny_model(path: Path) -> Path:
    import torch

    from occdiff.server.model import build_unet, make_card, save_model

    torch.manual_seed(0)
    return save_model(path, build_unet("tiny"), make_card("tiny-deploy-test", "tiny"))


def _base_env() -> dict[str, str]:
    # the host's own OCCDIFF_* settings must not leak in: the compose file is the whole configuration
    env = {k: v for k, v in os.environ.items() if not k.startswith("OCCDIFF_")}
    env.update(PYTHONUNBUFFERED="1", HF_HUB_OFFLINE="1")
    return env


class Processes:
    """Started ``occdiff`` processes, their logs, and a cleanup that ends every one of them."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str, args: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
        log = (self.logs / f"{name}.log").open("wb")
        proc = subprocess.Popen([sys.executable, "-m", "occdiff", *args], cwd=ROOT, env={**_base_env(), **env},
                                stdout=log, stderr=subprocess.STDOUT)
        log.close()
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text(errors="replace")[-3000:]

    def stop_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
        for proc in self.procs.values():
            proc.wait(timeout=10)


def _wait_ready(procs: Processes, name: str, url: str, timeout_s: float = 90.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if procs.procs[name].poll() is not None:
            raise AssertionError(f"{name} exited {procs.procs[name].returncode}:\n{procs.log(name)}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    raise AssertionError(f"{name} not ready after {timeout_s} s:\n{procs.log(name)}")


def _healthcheck_command() -> list[str]:
    """The HEALTHCHECK CMD of the server image, as the container runtime would run it."""
    text = (ROOT / "docker" / "server.Dockerfile").read_text().replace("\\\n", " ")
    line = next(ln for ln in text.splitlines() if ln.startswith("HEALTHCHECK"))
    argv = json.loads(line.split(" CMD ", 1)[1])
    assert argv[0] == "python3"
    return [sys.executable, *argv[1:]]


def _zenoh_ok(url: str) -> float:
    """``occdiff_requests_total{transport="zenoh",outcome="ok"}`` from a server's /metrics."""
    import httpx

    total = 0.0
    for line in httpx.get(f"{url}/metrics", timeout=5).text.splitlines():
        if line.startswith("occdiff_requests_total{") and 'transport="zenoh"' in line and 'outcome="ok"' in line:
            total += float(line.rsplit(" ", 1)[1])
    return total


class Robot(threading.Thread):
    """One robot's client side: a steady stream of cube predictions through PredictionClient, built from
    the compose robot service's environment."""

    def __init__(self, env: dict[str, str], http_urls: tuple[str, ...], stop: threading.Event, seed: int) -> None:
        super().__init__(name=env["OCCDIFF_ROBOT_ID"], daemon=True)
        from occdiff.client.transports import ClientConfig

        self.config = ClientConfig(robot_id=env["OCCDIFF_ROBOT_ID"], zenoh=(env["OCCDIFF_ZENOH"],),
                                   http=http_urls, token=env["OCCDIFF_API_TOKEN"] or None,
                                   deadline_s=30.0, max_attempts=4)
        self.stop = stop
        self.rng = np.random.default_rng(seed)
        self.sent: list[tuple[float, object, np.ndarray]] = []  # (submit time, future, observed cube)
        self.results: list[object] = []
        self.lock = threading.Lock()

    def run(self) -> None:
        from occdiff.client.transports import PredictionClient
        from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN

        with PredictionClient(self.config) as client:
            while not self.stop.is_set() and len(self.sent) < 400:
                if client.in_flight() >= 4:  # a robot asks again only when its earlier cubes came back
                    time.sleep(0.01)
                    continue
                cube = self.rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], dtype=np.uint8),
                                       size=DEFAULT_GEOMETRY.shape, p=[0.8, 0.15, 0.05])
                origin = tuple(int(v) for v in self.rng.integers(-500, 500, size=3))
                fut = client.submit_cube(cube, origin, n_samples=1, steps=STEPS,
                                         callback=self._done)
                self.sent.append((time.monotonic(), fut, cube))
                time.sleep(0.02)
            deadline = time.monotonic() + 40
            while client.in_flight() and time.monotonic() < deadline:
                time.sleep(0.05)

    def _done(self, result: object) -> None:
        with self.lock:
            self.results.append(result)


def test_two_replicas_share_four_robots_and_survive_a_sigkill(tmp_path):
    compose = load_compose()
    model = _tiny_model(tmp_path / "model")
    router_port = free_port()
    http_ports = {"server-a": free_port(), "server-b": free_port()}
    urls = {name: f"http://127.0.0.1:{port}" for name, port in http_ports.items()}
    to_loopback = {"tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{router_port}",
                   "tcp/router:7447": f"tcp/127.0.0.1:{router_port}"}
    procs = Processes(tmp_path)
    stop = threading.Event()
    t0 = time.monotonic()

    def mark(what: str) -> None:
        print(f"{time.monotonic() - t0:6.2f} s  {what}", flush=True)

    robots: list[Robot] = []
    try:
        args, env = service_process(compose, "router", rewrite=to_loopback, host_env=HOST_ENV)
        router = procs.start("router", args, env)
        for name, port in http_ports.items():
            args, env = service_process(
                compose, "server-cpu", host_env=HOST_ENV,
                rewrite={**to_loopback, "0.0.0.0:8000": f"127.0.0.1:{port}", "/opt/occdiff/models/cpu": str(model)},
                # in compose each replica's id is its container host name; here two share one host.
                # One torch thread each: two servers and four robots share this machine's 2 cores.
                extra_env={"OCCDIFF_SERVER_ID": name, "OCCDIFF_THREADS": "1"})
            assert env["OCCDIFF_ZENOH_MODE"] == "client" and env["OCCDIFF_API_TOKEN"] == TOKEN
            procs.start(name, args, env)
        for name, url in urls.items():
            _wait_ready(procs, name, url)
        mark("router and both servers ready")

        # the image's health check passes on a live server
        health = _healthcheck_command()
        for name, port in http_ports.items():
            done = subprocess.run(health, env={**_base_env(), "OCCDIFF_HTTP": f"127.0.0.1:{port}"},
                                  capture_output=True, timeout=30)
            assert done.returncode == 0, (name, done.stderr)

        for i in range(N_ROBOTS):
            # compose has robot-1 and robot-2; robots 3 and 4 are the same service with another id
            _, env = service_process(compose, "robot-1", rewrite=to_loopback, host_env=HOST_ENV,
                                     extra_env={"OCCDIFF_ROBOT_ID": f"robot-{i + 1}"})
            assert env["OCCDIFF_HTTP_URL"] == "http://predictor:8000"
            # `predictor` is the network alias of every replica: on loopback, both servers' URLs
            robots.append(Robot(env, tuple(urls.values()), stop, seed=i))
        for robot in robots:
            robot.start()

        # phase 1: both replicas get work
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            served = Counter(r.server for robot in robots for r in list(robot.results) if r.ok)
            if served["server-a"] >= 5 and served["server-b"] >= 5:
                break
            time.sleep(0.1)
        assert served["server-a"] >= 5 and served["server-b"] >= 5, served
        mark(f"both servers got work: {dict(served)}")
        assert _zenoh_ok(urls["server-a"]) >= 5 and _zenoh_ok(urls["server-b"]) >= 5

        # phase 2: SIGKILL one replica while the robots keep sending
        procs.procs["server-a"].send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        procs.procs["server-a"].wait(timeout=10)
        mark("server-a SIGKILLed")
        time.sleep(4.0)
        stop.set()
        for robot in robots:
            robot.join(timeout=60)
            assert not robot.is_alive(), f"{robot.name} did not finish"
        mark(f"robots done: {sum(len(r.sent) for r in robots)} requests, "
             f"{sum(r.attempts > 1 for robot in robots for r in robot.results)} re-sent")

        done = subprocess.run(health, env={**_base_env(), "OCCDIFF_HTTP": f"127.0.0.1:{http_ports['server-a']}"},
                              capture_output=True, timeout=30)
        assert done.returncode != 0, "the health check passes on a killed server"

        # no request lost, none answered twice, every answer matches its request
        after_kill = 0
        for robot in robots:
            assert robot.sent, f"{robot.name} sent nothing"
            ids = [r.request_id for r in robot.results]
            assert len(ids) == len(set(ids)) == len(robot.sent), (robot.name, len(ids), len(robot.sent))
            for sent_at, fut, cube in robot.sent:
                response = fut.result(timeout=0)  # raises if the request failed
                predicted = response.occupied()[0]
                assert predicted[cube == 2].all() and not predicted[cube == 1].any(), "observed voxels changed"
                if sent_at > killed_at + 0.5:
                    after_kill += 1
            by_id = {r.request_id: r for r in robot.results}
            for sent_at, fut, _ in robot.sent:
                result = by_id[fut.result(timeout=0).request_id]
                assert result.ok, (robot.name, result.error)
                if sent_at > killed_at + 0.5:
                    assert result.server in ("server-b", urls["server-b"]), (robot.name, result.server)
        assert after_kill >= N_ROBOTS, f"only {after_kill} requests were sent after the kill"
        # requests in flight on the killed server were answered by the survivor, not dropped
        assert any(r.attempts > 1 for robot in robots for r in robot.results), "nothing was in flight at the kill"

        # the survivor drains and exits cleanly on SIGTERM, the router too
        for name in ("server-b", "router"):
            procs.procs[name].send_signal(signal.SIGTERM)
            assert procs.procs[name].wait(timeout=40) == 0, procs.log(name)
        assert router.returncode == 0
    finally:
        stop.set()
        procs.stop_all()
