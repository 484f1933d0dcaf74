"""A fleet made by ``occdiff security init`` on loopback: a real ``occdiff router`` with mutual TLS and the
generated access control, a real ``occdiff serve`` behind it with the server credential, and robots with
theirs. Every denial of docs/security.md is tried from a real Zenoh session; user/password auth is tried
against a router in this process."""

from __future__ import annotations

import datetime as dt
import json
import queue
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

pytest.importorskip("torch")

from occdiff.client.loadtest import room_cube, verify_response  # noqa: E402
from occdiff.client.transports import ClientConfig, PredictionClient  # noqa: E402
from occdiff.client.transports.zenoh import ZenohPredictor, zenoh_config  # noqa: E402
from occdiff.commands_router import RouterSettings, router_config  # noqa: E402
from occdiff.security import FleetSpec, Identity, issue_certificate, make_ca, write_fleet  # noqa: E402
from occdiff.shared import keys  # noqa: E402
from occdiff.shared.protocol import ErrorReply, PredictRequest, PredictResponse, decode, encode  # noqa: E402
from occdiff.testing import free_port, start_test_server  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SERVER_ID = "sec-a"


class Router:
    """``occdiff router`` in a subprocess, its output in a log file."""

    def __init__(self, args: list[str], log: Path) -> None:
        self.log_path = log
        with log.open("wb") as out:
            self.proc = subprocess.Popen([sys.executable, "-m", "occdiff", "router", *args],
                                         stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 30
        while "listening on" not in self.log():
            assert self.proc.poll() is None and time.monotonic() < deadline, self.log()
            time.sleep(0.05)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for_log(self, text: str, timeout_s: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while text not in self.log():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=20)


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    out = tmp_path_factory.mktemp("fleet")
    spec = FleetSpec(robots=(Identity("robot-1", "robot"), Identity("robot-2", "robot")),
                     servers=(Identity("server", "server", "*"), Identity("server-b", "server")), auth="mtls")
    write_fleet(spec, out)
    return out


@pytest.fixture(scope="module")
def secure(fleet, tiny_model, tmp_path_factory):
    model = tiny_model
    port = free_port()
    endpoint = f"tls/localhost:{port}"
    router = Router(["--listen", endpoint, "--config", str(fleet / "router.json5")],
                    tmp_path_factory.mktemp("router") / "router.log")
    try:
        srv = start_test_server(model, zenoh_endpoint=endpoint, zenoh_mode="client", server_id=SERVER_ID,
                                extra_args=["--zenoh-config", str(fleet / "server.json5")],
                                log_dir=tmp_path_factory.mktemp("serve-sec"))
    except Exception:
        router.stop()
        raise
    yield router, endpoint
    srv.kill()
    router.stop()


def _session(endpoint: str, config: Path | None) -> zenoh.Session:
    return zenoh.open(zenoh_config([endpoint], config_file=None if config is None else str(config)))


def _request(geo, rid: str, robot: str, *, steps: int = 2) -> PredictRequest:
    cube = room_cube(np.random.default_rng(0), geo)
    return PredictRequest.from_cube(cube, request_id=rid, robot_id=robot, geometry=geo, origin=(1, 2, 3),
                                    n_samples=1, steps=steps)


def _client(fleet: Path, endpoint: str, robot: str) -> PredictionClient:
    return PredictionClient(ClientConfig(robot_id=robot, zenoh=(endpoint,), deadline_s=30,
                                         zenoh_config=str(fleet / f"{robot}.json5")))


def _inbox(session: zenoh.Session, key: str) -> queue.SimpleQueue[tuple[str, bytes]]:
    box: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    session.declare_subscriber(key, lambda s: box.put((str(s.key_expr), s.payload.to_bytes())))
    return box


def _drain(box: queue.SimpleQueue[tuple[str, bytes]], wait_s: float) -> list[tuple[str, bytes]]:
    time.sleep(wait_s)
    out = []
    while not box.empty():
        out.append(box.get())
    return out


def test_a_robot_with_its_certificate_predicts(fleet, secure):
    _, endpoint = secure
    with _client(fleet, endpoint, "robot-1") as client:
        assert client._zenoh.wait_for_servers(1, timeout_s=20) == {SERVER_ID}
        req = _request(client.geometry, "sec-ok-1", "robot-1")  # geometry: a model query through the ACL
        resp = client.submit(req).result(60)
        assert verify_response(req, resp) == []
        assert [r.transport for r in client.poll()] == ["zenoh"]
        assert client._zenoh.stats["foreign_replies"] == 0


def test_without_a_client_certificate_or_over_plain_tcp_no_session_opens(fleet, secure):
    router, endpoint = secure
    no_cert = fleet / "no-cert.json5"
    no_cert.write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(fleet / "ca.pem")}}}}))
    with pytest.raises(zenoh.ZError):
        _session(endpoint, no_cert)
    assert router.wait_for_log("peer sent no certificates"), router.log()[-2000:]
    with pytest.raises(zenoh.ZError):
        _session(endpoint.replace("tls/localhost", "tcp/127.0.0.1"), None)


@pytest.mark.parametrize("case", ["other CA", "expired"])
def test_a_certificate_from_another_ca_or_an_expired_one_is_refused_with_a_log_line(fleet, secure, tmp_path,
                                                                                    capfd, case):
    router, endpoint = secure
    if case == "other CA":
        other = make_ca(tmp_path, days=2, name="not the fleet CA")
        cert, key = issue_certificate(tmp_path, "robot-1", ca=other, days=2)
        router_says, robot_says = "UnknownIssuer", "UnknownCA"
    else:
        ca = (fleet / "ca.pem", fleet / "ca-key.pem")
        cert, key = issue_certificate(tmp_path, "robot-1", ca=ca, not_before=dt.datetime(2020, 1, 1, tzinfo=dt.UTC),
                                      not_after=dt.datetime(2020, 1, 2, tzinfo=dt.UTC))
        router_says, robot_says = "certificate expired", "CertificateExpired"
    cfg = tmp_path / "robot.json5"
    cfg.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(fleet / "ca.pem"), "enable_mtls": True,
        "connect_certificate": str(cert), "connect_private_key": str(key)}}}}))
    zenoh.init_log_from_env_or("warn")  # what `occdiff robot` does: Zenoh's refusals on stderr
    with pytest.raises(zenoh.ZError):
        _session(endpoint, cfg)
    said = capfd.readouterr()
    assert robot_says in said.out + said.err  # Zenoh's log goes to stdout
    assert router.wait_for_log(router_says), router.log()[-2000:]


def test_a_robot_cannot_read_another_robots_predictions(fleet, secure):
    _, endpoint = secure
    with _session(endpoint, fleet / "robot-2.json5") as spy:
        stolen = _inbox(spy, keys.predictions_key("robot-1"))
        stolen_all = _inbox(spy, f"{keys.PREFIX}/predictions/**")
        time.sleep(0.3)
        with _client(fleet, endpoint, "robot-1") as client:
            assert client._zenoh.wait_for_servers(1, timeout_s=20)
            req = _request(client.geometry, "sec-read-1", "robot-1")
            assert verify_response(req, client.submit(req).result(60)) == []
        assert _drain(stolen, 0.3) == [] and _drain(stolen_all, 0.0) == []


def test_a_robot_cannot_publish_as_another_robot_nor_predictions(fleet, secure):
    _, endpoint = secure
    with _session(endpoint, fleet / "robot-1.json5") as victim, \
            _session(endpoint, fleet / "robot-2.json5") as rogue, \
            _session(endpoint, fleet / "server-b.json5") as watcher:
        victim_box = _inbox(victim, keys.predictions_key("robot-1"))
        rogue_box = _inbox(rogue, keys.predictions_key("robot-2"))
        watch = _inbox(watcher, keys.requests_wildcard("server-b"))
        time.sleep(0.3)
        from occdiff.shared.cube import CubeGeometry

        geo = CubeGeometry()
        # on robot-1's request key: the router drops it, the server never sees it
        rogue.put(keys.requests_key(SERVER_ID, "robot-1"), encode(_request(geo, "sec-imp-1", "robot-1")))
        rogue.put(keys.requests_key("server-b", "robot-1"), encode(_request(geo, "sec-imp-2", "robot-1")))
        # on its own key, claiming robot-1 in the payload: the server answers robot-2 with an error
        rogue.put(keys.requests_key(SERVER_ID, "robot-2"), encode(_request(geo, "sec-imp-3", "robot-1")))
        # a forged prediction for robot-1: the router drops it
        fake = PredictResponse.from_masks(np.zeros((1, *geo.shape), bool), request_id="x", robot_id="robot-1",
                                          model_id="forged", geometry=geo, origin=(0, 0, 0), timings=_timings())
        rogue.put(keys.predictions_key("robot-1"), encode(fake))
        rogue.put(f"{keys.PREFIX}/predictions/robot-9", encode(fake))
        answers = _drain(rogue_box, 3.0)
        assert _drain(victim_box, 0.0) == []
        assert _drain(watch, 0.0) == []
        assert len(answers) == 1
        err = decode(answers[0][1])
        assert isinstance(err, ErrorReply) and err.field == "robot_id" and err.request_id == "sec-imp-3"


def _timings():
    from occdiff.shared.protocol import Timings

    return Timings(0.0, 0.001, 1, 1)


def test_a_forged_reply_is_dropped_and_counted_never_merged(fleet, secure):
    # server-b holds a server credential (it may publish predictions): the forger of this test. It sends
    # replies for the request's id without pause while the request is in flight, alternately naming
    # server-b and naming no server; each lands before, during or after the wait, and none may count.
    import threading

    _, endpoint = secure
    with _client(fleet, endpoint, "robot-1") as client, _session(endpoint, fleet / "server-b.json5") as forger:
        zp = client._zenoh
        assert zp.wait_for_servers(1, timeout_s=20) == {SERVER_ID}
        geo = client.geometry
        first = _request(geo, "sec-forge-0", "robot-1")  # robot-1 listens on its key from its first request on
        assert verify_response(first, zp.submit(first).result(60)) == []
        req = _request(geo, "sec-forge-1", "robot-1", steps=20)
        forged = encode(PredictResponse.from_masks(np.ones((1, *geo.shape), bool), request_id=req.request_id,
                                                   robot_id="robot-1", model_id="forged", geometry=geo,
                                                   origin=req.origin, timings=_timings()))
        key = keys.predictions_key("robot-1")
        stop, sent = threading.Event(), [0]

        def forge() -> None:
            while not stop.is_set() and sent[0] < 5000:
                forger.put(key, forged, attachment=keys.origin_attachment("server-b") if sent[0] % 2 else None,
                           congestion_control=zenoh.CongestionControl.BLOCK)
                sent[0] += 1
                time.sleep(0.001)

        t = threading.Thread(target=forge)
        t.start()
        try:
            time.sleep(0.05)
            resp = zp.submit(req, server_id=SERVER_ID).result(60)
            time.sleep(0.05)
        finally:
            stop.set()
            t.join()
        assert resp.model_id == "tiny-test" and verify_response(req, resp) == []
        deadline = time.monotonic() + 10
        while zp.stats["foreign_replies"] + zp.stats["unmatched_replies"] < sent[0] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert zp.stats["foreign_replies"] >= 1, dict(zp.stats)
        assert zp.stats["foreign_replies"] + zp.stats["unmatched_replies"] == sent[0], (sent, dict(zp.stats))
        assert zp.stats["replies"] == 2


def test_a_certificate_the_router_does_not_list_can_do_nothing(fleet, secure, tmp_path):
    # revoked by config: signed by the fleet CA, but its name is in no policy of router.json5
    _, endpoint = secure
    cert, key = issue_certificate(tmp_path, "robot-9", ca=(fleet / "ca.pem", fleet / "ca-key.pem"), days=2)
    cfg = tmp_path / "robot-9.json5"
    cfg.write_text(json.dumps({"transport": {"link": {"tls": {
        "root_ca_certificate": str(fleet / "ca.pem"), "enable_mtls": True,
        "connect_certificate": str(cert), "connect_private_key": str(key)}}}}))
    with ZenohPredictor([endpoint], timeout_s=5, config=zenoh_config([endpoint], config_file=str(cfg))) as zp:
        assert zp.wait_for_servers(1, timeout_s=3) == set()


# ---------------------------------------------------------------------------------------- user/password

@pytest.fixture
def usrpwd(tmp_path):
    spec = FleetSpec(robots=(Identity("robot-1", "robot"), Identity("robot-2", "robot")),
                     servers=(Identity("server", "server", "*"),), auth="usrpwd")
    write_fleet(spec, tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = router_config(RouterSettings(listen=(endpoint,), config_file=tmp_path / "router.json5"))
    with zenoh.open(cfg):
        yield tmp_path, endpoint


def test_user_password_refuses_no_or_wrong_credentials(usrpwd):
    folder, endpoint = usrpwd
    with pytest.raises(zenoh.ZError):
        _session(endpoint, None)
    wrong = json.loads((folder / "robot-1.json5").read_text())
    wrong["transport"]["auth"]["usrpwd"]["password"] = "not-it"
    (folder / "wrong.json5").write_text(json.dumps(wrong))
    with pytest.raises(zenoh.ZError):
        _session(endpoint, folder / "wrong.json5")
    with _session(endpoint, folder / "robot-1.json5"):
        pass


def test_user_password_with_access_control_pins_each_robot_to_its_keys(usrpwd):
    folder, endpoint = usrpwd
    with _session(endpoint, folder / "server.json5") as server, \
            _session(endpoint, folder / "robot-1.json5") as r1, _session(endpoint, folder / "robot-2.json5") as r2, \
            _session(endpoint, folder / "robot-2.json5") as spy:
        taken = _inbox(server, keys.requests_wildcard("s1"))
        heard = _inbox(r1, keys.predictions_key("robot-1"))
        spied = _inbox(spy, keys.predictions_key("robot-1"))  # another session: a session hears its own puts
        time.sleep(0.3)
        r1.put(keys.requests_key("s1", "robot-1"), b"mine")
        r2.put(keys.requests_key("s1", "robot-1"), b"as robot-1")
        server.put(keys.predictions_key("robot-1"), b"answer", attachment=keys.origin_attachment("s1"))
        r2.put(keys.predictions_key("robot-1"), b"forged")
        assert _drain(taken, 0.5) == [(keys.requests_key("s1", "robot-1"), b"mine")]
        assert _drain(heard, 0.0) == [(keys.predictions_key("robot-1"), b"answer")]
        assert _drain(spied, 0.0) == []
