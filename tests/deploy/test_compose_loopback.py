"""compose.yaml on loopback: the router, two server replicas and four ``occdiff robot`` processes run the
``command`` and ``environment`` of their compose services (hosts and ports rewritten to 127.0.0.1 and
free ports, the model directory to a tiny model saved for the test, the robots' runs made short).

Both servers must get work; one is SIGKILLed mid-run; the robots must carry on with the other and every
request must end with a correct prediction (none lost, none answered twice). The image's HEALTHCHECK
command is run against the live and the killed server too.

The secure profile the same way, from the files of the ``occdiff security init`` command that
docs/deployment.md shows (its mount folder rewritten to the test's folder, the router dialled as
``tls/localhost:PORT``): its robots predict through the mTLS router and its access control, and a robot
that holds no certificate of its own is refused at the handshake.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from compose_file import (
    ROOT,
    SECURITY_MOUNT,
    documented_security_init,
    free_port,
    load_compose,
    service_process,
)

pytestmark = [pytest.mark.integration, pytest.mark.slow]

TOKEN = "loopback-test-token"
HOST_ENV = {"OCCDIFF_DEPLOY_API_TOKEN": TOKEN}  # compose's token path on, end to end
N_ROBOTS = 4
# test-sized runs appended to the compose command: a short drive, a coarse LiDAR, small rounds of
# one-sample cubes, two diffusion steps of a tiny model: the test is about routing, not about maps.
# (Four robots' rounds then fit one surviving replica's queue, OCCDIFF_MAX_QUEUE_SAMPLES.)
ROBOT_TEST_FLAGS = ["--max-poses", "120", "--columns", "256", "--metrics-every", "0", "--snapshots", "0",
                    "--no-pictures", "--rc-samples", "1", "--fc-samples", "1", "--frontiers", "2", "--steps", "2"]


def _tiny_model(path: Path) -> Path:
    from occdiff.testing import save_untrained_model

    return save_untrained_model(path, model_id="tiny-deploy-test")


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


def _wait_log(procs: Processes, name: str, text: str, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in procs.log(name):
        if procs.procs[name].poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"{name}: no {text!r} in its log:\n{procs.log(name)}")
        time.sleep(0.1)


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



def _robot_records(out: Path) -> tuple[dict, list[dict]]:
    return json.loads((out / "metrics.json").read_text()), json.loads((out / "predictions.json").read_text())


def test_two_replicas_share_four_robots_and_survive_a_sigkill(tmp_path):
    compose = load_compose()
    model = _tiny_model(tmp_path / "model")
    router_port = free_port()
    http_ports = {"server-a": free_port(), "server-b": free_port()}
    urls = {name: f"http://127.0.0.1:{port}" for name, port in http_ports.items()}
    to_loopback = {"tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{router_port}",
                   "tcp/router:7447": f"tcp/127.0.0.1:{router_port}"}
    procs = Processes(tmp_path)
    t0 = time.monotonic()

    def mark(what: str) -> None:
        print(f"{time.monotonic() - t0:6.2f} s  {what}", flush=True)

    try:
        args, env = service_process(compose, "router", rewrite=to_loopback, host_env=HOST_ENV)
        procs.start("router", args, env)
        router_health = compose["services"]["router"]["healthcheck"]["test"]
        assert router_health[:2] == ["CMD", "python"]
        for name, port in http_ports.items():
            args, env = service_process(
                compose, "server-cpu", host_env=HOST_ENV,
                rewrite={**to_loopback, "0.0.0.0:8000": f"127.0.0.1:{port}", "/opt/occdiff/models/occdiff-cpu": str(model)},
                # in compose each replica's id is its container host name; here two share one host.
                # One torch thread each: two servers and four robots share this machine's 2 cores.
                extra_env={"OCCDIFF_SERVER_ID": name, "OCCDIFF_THREADS": "1"})
            assert env["OCCDIFF_ZENOH_MODE"] == "client" and env["OCCDIFF_API_TOKEN"] == TOKEN
            procs.start(name, args, env)
        for name, url in urls.items():
            _wait_ready(procs, name, url)
        mark("router and both servers ready")
        # the router service's compose health check passes on the live router
        probe = [sys.executable, *(a.replace("7447", str(router_port)) for a in router_health[2:])]
        assert subprocess.run(probe, capture_output=True, timeout=30).returncode == 0

        # the image's health check passes on a live server
        health = _healthcheck_command()
        for name, port in http_ports.items():
            done = subprocess.run(health, env={**_base_env(), "OCCDIFF_HTTP": f"127.0.0.1:{port}"},
                                  capture_output=True, timeout=30)
            assert done.returncode == 0, (name, done.stderr)

        outs = {}
        for i in range(1, N_ROBOTS + 1):
            # compose has robot-1 and robot-2; robots 3 and 4 are the same service under another id.
            # `predictor` is the network alias of every replica: on loopback, both servers' URLs.
            args, env = service_process(compose, "robot-1", host_env=HOST_ENV, rewrite={
                **to_loopback, "robot-1": f"robot-{i}", "/reports": str(tmp_path / "reports"),
                "http://predictor:8000": ",".join(urls.values())})
            assert env["OCCDIFF_API_TOKEN"] == TOKEN
            outs[f"robot-{i}"] = tmp_path / "reports" / f"robot-{i}"
            procs.start(f"robot-{i}", [*args, *ROBOT_TEST_FLAGS], env)
        robots = list(outs)

        # phase 1: both replicas get work
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            served = {name: _zenoh_ok(url) for name, url in urls.items()}
            if min(served.values()) >= 3:
                break
            for r in robots:
                assert procs.procs[r].poll() is None, f"{r} exited early:\n{procs.log(r)}"
            time.sleep(0.2)
        assert min(served.values()) >= 3, served
        mark(f"both servers got work: {served}")

        # phase 2: SIGKILL one replica while every robot is still driving and asking
        for r in robots:
            assert procs.procs[r].poll() is None, f"{r} finished before the kill: make its run longer"
        procs.procs["server-a"].send_signal(signal.SIGKILL)
        procs.procs["server-a"].wait(timeout=10)
        at_kill = _zenoh_ok(urls["server-b"])
        mark("server-a SIGKILLed")
        for r in robots:
            assert procs.procs[r].wait(timeout=90) == 0, procs.log(r)
        after = _zenoh_ok(urls["server-b"])
        mark(f"robots done; server-b answered {after - at_kill:.0f} Zenoh requests after the kill")

        done = subprocess.run(health, env={**_base_env(), "OCCDIFF_HTTP": f"127.0.0.1:{http_ports['server-a']}"},
                              capture_output=True, timeout=30)
        assert done.returncode != 0, "the health check passes on a killed server"

        # no request lost: every request of every robot ended merged, none failed or unfinished
        servers_used: Counter[str] = Counter()
        resent = 0
        for r in robots:
            summary, records = _robot_records(outs[r])
            pred = summary["predictions"]
            assert pred["submitted"] >= 4, (r, pred)
            assert pred["failed"] == {} and pred["unfinished"] == 0 and pred["ok"] == pred["submitted"], (r, pred)
            assert len({rec["request_id"] for rec in records}) == len(records) == pred["submitted"]
            assert all(rec["ok"] is True for rec in records), [rec for rec in records if not rec["ok"]][:3]
            servers_used.update(rec["server"] for rec in records)
            resent += sum(rec["attempts"] > 1 for rec in records)
            # the robot carried on with the survivor: it got predictions after server-a's last answer
            last_a = max((rec["submitted_pose"] for rec in records if rec["server"] == "server-a"), default=-1)
            assert any(rec["submitted_pose"] > last_a and rec["server"] in ("server-b", urls["server-b"])
                       for rec in records), f"{r} got nothing from server-b after server-a's last answer"
        mark(f"requests by server: {dict(servers_used)}, re-sent after a failure: {resent}")
        assert servers_used["server-a"] > 0 and servers_used["server-b"] > 0, servers_used
        assert after > at_kill, "server-b got no work after the kill"

        # the survivor drains and exits cleanly on SIGTERM, the router too
        for name in ("server-b", "router"):
            procs.procs[name].send_signal(signal.SIGTERM)
            assert procs.procs[name].wait(timeout=40) == 0, procs.log(name)
    finally:
        procs.stop_all()


def test_the_secure_profile_predicts_for_its_robots_and_refuses_one_without_a_certificate(tmp_path):
    compose = load_compose()
    model = _tiny_model(tmp_path / "model")
    router_port, http_port = free_port(), free_port()
    files = tmp_path / "security"  # ./security beside compose.yaml, mounted at SECURITY_MOUNT
    to_loopback = {"tls/0.0.0.0:7447": f"tls/localhost:{router_port}",
                   "tls/router:7447": f"tls/localhost:{router_port}", SECURITY_MOUNT: str(files)}
    procs = Processes(tmp_path)
    try:
        # the documented first-time command; WORKSTATION, its placeholder for the robots' name of the
        # workstation, is this host's loopback name, and the mount is where the files really are
        argv = [to_loopback.get(a, a.replace("WORKSTATION", "localhost")) for a in documented_security_init()]
        assert argv[0] == "occdiff"
        done = subprocess.run([sys.executable, "-m", *argv], cwd=tmp_path, env=_base_env(), capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == 0, done.stdout + done.stderr
        assert {f"robot-{i}.json5" for i in range(1, 5)} | {"router.json5", "server.json5"} <= \
            {p.name for p in files.iterdir()}

        args, env = service_process(compose, "router-secure", rewrite=to_loopback)
        assert env["OCCDIFF_ZENOH_CONFIG"] == str(files / "router.json5")
        procs.start("router-secure", args, env)
        _wait_log(procs, "router-secure", "listening on")
        args, env = service_process(
            compose, "server-cpu-secure",
            rewrite={**to_loopback, "0.0.0.0:8000": f"127.0.0.1:{http_port}",
                     "/opt/occdiff/models/occdiff-cpu": str(model)},
            extra_env={"OCCDIFF_SERVER_ID": "secure-a", "OCCDIFF_THREADS": "1"})
        procs.start("server", args, env)
        url = f"http://127.0.0.1:{http_port}"
        _wait_ready(procs, "server", url)

        outs = {}
        for i in (1, 2):
            args, env = service_process(compose, f"robot-secure-{i}",
                                        rewrite={**to_loopback, "/reports": str(tmp_path / "reports")})
            assert "--zenoh-config" in args and not any(a.startswith("http") for a in args)
            outs[f"robot-{i}"] = tmp_path / "reports" / f"robot-{i}"
            procs.start(f"robot-{i}", [*args, *ROBOT_TEST_FLAGS], env)
        # robot-secure-3's command with a file that trusts the fleet's CA but holds no certificate
        ca_only = tmp_path / "ca-only.json5"
        ca_only.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(files / "ca.pem")}}}}))
        args, env = service_process(compose, "robot-secure-3",
                                    rewrite={**to_loopback, "/reports": str(tmp_path / "reports")})
        args[args.index("--zenoh-config") + 1] = str(ca_only)
        procs.start("robot-3", [*args, *ROBOT_TEST_FLAGS], env)

        for r in ("robot-1", "robot-2", "robot-3"):
            assert procs.procs[r].wait(timeout=120) == 0, procs.log(r)
        submitted = 0
        for r, out in outs.items():
            summary, records = _robot_records(out)
            pred = summary["predictions"]
            assert pred["submitted"] >= 2, (r, pred)
            assert pred["failed"] == {} and pred["unfinished"] == 0 and pred["ok"] == pred["submitted"], (r, pred)
            assert {rec["server"] for rec in records} == {"secure-a"} and all(rec["ok"] for rec in records)
            submitted += pred["submitted"]
        assert _zenoh_ok(url) >= submitted

        # no session for robot-3: it mapped on without a single prediction; both ends say why
        refused, _ = _robot_records(tmp_path / "reports" / "robot-3")
        assert refused["predictions"]["submitted"] == 0 and refused["predictions"]["ok"] == 0
        assert "CertificateRequired" in procs.log("robot-3")
        assert "peer sent no certificates" in (tmp_path / "router-secure.log").read_text(errors="replace")

        for name in ("server", "router-secure"):
            procs.procs[name].send_signal(signal.SIGTERM)
            assert procs.procs[name].wait(timeout=40) == 0, procs.log(name)
    finally:
        procs.stop_all()
