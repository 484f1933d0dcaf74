"""``occdiff router``: settings, its Zenoh config, and a real router process that client sessions talk
through (pub/sub and liveliness, the two things occdiff's servers and robots need from it)."""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from compose_file import ROOT, free_port

from occdiff.client.transports.zenoh import zenoh_config
from occdiff.commands_router import (
    DEFAULT_LISTEN,
    RouterSettings,
    add_arguments,
    router_config,
    settings_from,
)
from occdiff.shared.errors import ConfigError


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_flags_win_over_environment_over_defaults(tmp_path):
    cfg = tmp_path / "z.json5"
    cfg.write_text("{}")
    assert settings_from(_args(), {}).listen == (DEFAULT_LISTEN,)
    env = {"OCCDIFF_ROUTER_LISTEN": "tcp/0.0.0.0:7447, tls/0.0.0.0:7448", "OCCDIFF_ZENOH_CONFIG": str(cfg)}
    s = settings_from(_args(), env)
    assert s.listen == ("tcp/0.0.0.0:7447", "tls/0.0.0.0:7448") and s.config_file == cfg
    s = settings_from(_args("--listen", "tcp/127.0.0.1:1", "--listen", "tcp/127.0.0.1:2"), env)
    assert s.listen == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"listen": ()}, "listen"),
    ({"listen": ("127.0.0.1:7447",)}, "listen"),
    ({"listen": ("tcp/",)}, "listen"),
    ({"config_file": Path("/nonexistent/zenoh.json5")}, "config"),
    ({"duration_s": 0.0}, "duration"),
])
def test_bad_settings_are_precise_errors(kwargs, field):
    with pytest.raises(ConfigError) as info:
        RouterSettings(**kwargs)
    assert info.value.field == field


def test_config_is_a_router_with_scouting_off_even_over_a_config_file(tmp_path):
    base = tmp_path / "zenoh.json5"
    # a file that asks for the opposite of everything the router must be
    base.write_text('{ mode: "peer", scouting: { multicast: { enabled: true }, gossip: { enabled: true } },'
                    ' listen: { endpoints: ["tcp/0.0.0.0:9999"] } }')
    cfg = router_config(RouterSettings(listen=("tcp/127.0.0.1:7447",), config_file=base))
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False


def test_a_config_file_zenoh_rejects_is_a_config_error(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(ConfigError) as info:
        router_config(RouterSettings(config_file=bad))
    assert info.value.field == "config"


def _client_config(port: int):
    return zenoh_config([f"tcp/127.0.0.1:{port}"])


def _start_router(port: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "occdiff", "router", "--listen", f"tcp/127.0.0.1:{port}",
                             "--duration", "60"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    line = proc.stdout.readline()  # the router prints one line once its session is open
    assert "listening on" in line, (line, proc.poll())
    return proc


@pytest.mark.integration
def test_router_process_carries_puts_and_liveliness_between_clients():
    import zenoh

    port = free_port()
    proc = _start_router(port)
    try:
        got: list[bytes] = []
        with zenoh.open(_client_config(port)) as a, zenoh.open(_client_config(port)) as b:
            a.declare_subscriber("occdiff/v1/predictions/r1", lambda s: got.append(s.payload.to_bytes()))
            token = b.liveliness().declare_token("occdiff/v1/servers/s1")
            deadline = time.monotonic() + 5
            seen: list[str] = []
            while not seen and time.monotonic() < deadline:
                seen = [str(r.ok.key_expr) for r in a.liveliness().get("occdiff/v1/servers/*", timeout=1) if r.ok]
            assert seen == ["occdiff/v1/servers/s1"]
            for i in range(20):
                b.put("occdiff/v1/predictions/r1", str(i).encode(), congestion_control=zenoh.CongestionControl.BLOCK)
            while len(got) < 20 and time.monotonic() < deadline:
                time.sleep(0.02)
            token.undeclare()
        assert got == [str(i).encode() for i in range(20)]
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "stopped" in err


@pytest.mark.slow
@pytest.mark.integration
def test_a_taken_port_is_a_one_line_error():
    port = free_port()
    proc = _start_router(port)
    try:
        second = subprocess.run([sys.executable, "-m", "occdiff", "router", "--listen", f"tcp/127.0.0.1:{port}",
                                 "--duration", "1"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=10)
    assert second.returncode == 2
    assert second.stderr.startswith("occdiff router: error: could not open the Zenoh router on tcp/127.0.0.1:")
    assert "Traceback" not in second.stderr
