"""Zenoh over TLS, as docs/deployment.md sets it up: a real ``occdiff serve`` listening on a ``tls/``
endpoint with a certificate signed by a test CA (made here with the openssl command line), and robot
clients that trust that CA through ``ClientConfig.zenoh_config``. A client that does not trust it,
or speaks plain TCP to the TLS port, finds no server."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pytest

pytest.importorskip("torch")

from occdiff.client.loadtest import room_cube, verify_response  # noqa: E402
from occdiff.client.transports import ClientConfig, PredictionClient  # noqa: E402
from occdiff.client.transports.zenoh import ZenohPredictor, zenoh_config  # noqa: E402
from occdiff.shared.errors import ConfigError  # noqa: E402
from occdiff.shared.protocol import PredictRequest  # noqa: E402
from occdiff.testing import free_port, start_test_server  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def _openssl(*args: str, cwd) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="module")
def tls_dir(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command line is needed to make the test certificates")
    d = tmp_path_factory.mktemp("tls")
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=occdiff test CA", cwd=d)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router-key.pem", "-out", "router.csr",
             "-subj", "/CN=localhost", cwd=d)
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
             "-out", "router.pem", "-days", "2", "-extfile", "san.ext", cwd=d)
    # the files of docs/deployment.md, "Zenoh TLS" (without mTLS)
    tls = {"listen_certificate": str(d / "router.pem"), "listen_private_key": str(d / "router-key.pem")}
    (d / "server.json5").write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    (d / "robot.json5").write_text(json.dumps({"transport": {"link": {"tls": {"root_ca_certificate": str(d / "ca.pem")}}}}))
    return d


@pytest.fixture(scope="module")
def tls_server(tls_dir, tiny_model, tmp_path_factory):
    model = tiny_model
    port = free_port()
    srv = start_test_server(model, zenoh_endpoint=f"tls/localhost:{port}", server_id="tls-a",
                            extra_args=["--zenoh-config", str(tls_dir / "server.json5")],
                            log_dir=tmp_path_factory.mktemp("serve-tls"))
    yield srv, port
    srv.kill()


def test_a_robot_that_trusts_the_ca_predicts_over_tls(tls_dir, tls_server):
    _, port = tls_server
    cfg = ClientConfig(robot_id="tls-robot", zenoh=(f"tls/localhost:{port}",), deadline_s=30,
                       zenoh_config=str(tls_dir / "robot.json5"))
    with PredictionClient(cfg) as client:
        assert client._zenoh.wait_for_servers(1, timeout_s=20) == {"tls-a"}
        geo = client.geometry
        cube = room_cube(np.random.default_rng(0), geo)
        req = PredictRequest.from_cube(cube, request_id="tls-1", robot_id="tls-robot", geometry=geo,
                                       origin=(1, 2, 3), n_samples=2, steps=2)
        resp = client.submit(req).result(60)
        assert verify_response(req, resp) == []
        assert [r.transport for r in client.poll()] == ["zenoh"]


def test_without_the_ca_or_without_tls_no_server_is_found(tls_dir, tls_server):
    _, port = tls_server
    untrusting = ZenohPredictor([f"tls/localhost:{port}"], timeout_s=5)  # system roots only: handshake refused
    plain = ZenohPredictor([f"tcp/127.0.0.1:{port}"], timeout_s=5)  # not TLS at all
    try:
        assert untrusting.wait_for_servers(1, timeout_s=4) == set()
        assert plain.wait_for_servers(1, timeout_s=2) == set()
    finally:
        untrusting.close()
        plain.close()


def test_a_missing_zenoh_config_file_is_a_precise_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot load the Zenoh config") as exc:
        zenoh_config(["tls/localhost:7447"], config_file=str(tmp_path / "nope.json5"))
    assert exc.value.field == "zenoh_config"


def test_occdiff_loadtest_over_tls_with_zenoh_config(tls_dir, tls_server, tmp_path):
    from occdiff.cli import main

    _, port = tls_server
    out = tmp_path / "tls-load.json"
    rc = main(["loadtest", "--zenoh", f"tls/localhost:{port}", "--zenoh-config", str(tls_dir / "robot.json5"),
               "--robots", "2", "--duration", "2", "--rate", "1", "--steps", "2", "--json", str(out), "--no-progress"])
    report = json.loads(out.read_text())
    assert rc == 0 and report["ok"] >= 2 and report["lost"] == 0 and report["mismatched"] == 0
    assert report["transports_used"] == {"zenoh": report["ok"]}
