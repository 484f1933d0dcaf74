"""``occdiff security init`` and the access control it writes: the files, their permissions, and the rules
(what each identity may send and receive). The rules are tried on real routers in
``tests/integration/test_zenoh_security.py``."""

from __future__ import annotations

import json
import shutil
import stat

import pytest

from occdiff.cli import main
from occdiff.commands_security import parse_servers
from occdiff.security import FleetSpec, Identity, access_control, fleet_files
from occdiff.shared.errors import ConfigError


def _spec(auth="both"):
    return FleetSpec(robots=(Identity("robot-1", "robot"), Identity("robot-2", "robot")),
                     servers=(Identity("gpu-a", "server"), Identity("server", "server", "*")), auth=auth)


def _allowed(acl, who, flow, message):
    policy = next(p for p in acl["policies"] if p["subjects"] == [who])
    rules = {r["id"]: r for r in acl["rules"]}
    return sorted(k for rid in policy["rules"] for k in rules[rid]["key_exprs"]
                  if flow in rules[rid]["flows"] and message in rules[rid]["messages"])


def test_each_robot_may_send_and_hear_only_on_its_own_keys():
    acl = access_control(_spec())
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert _allowed(acl, "robot-1", "ingress", "put") == ["occdiff/v1/servers/*/requests/robot-1"]
    assert _allowed(acl, "robot-1", "ingress", "declare_subscriber") == ["occdiff/v1/predictions/robot-1"]
    assert _allowed(acl, "robot-1", "egress", "put") == ["occdiff/v1/predictions/robot-1"]
    assert _allowed(acl, "robot-2", "ingress", "put") == ["occdiff/v1/servers/*/requests/robot-2"]
    assert _allowed(acl, "robot-1", "ingress", "liveliness_token") == []
    assert _allowed(acl, "robot-1", "ingress", "declare_queryable") == []


def test_servers_answer_any_robot_and_are_pinned_to_their_ids():
    acl = access_control(_spec())
    assert _allowed(acl, "gpu-a", "ingress", "put") == ["occdiff/v1/predictions/*"]
    assert _allowed(acl, "gpu-a", "ingress", "declare_subscriber") == ["occdiff/v1/servers/gpu-a/requests/*"]
    assert "occdiff/v1/servers/gpu-a" in _allowed(acl, "gpu-a", "ingress", "liveliness_token")
    assert _allowed(acl, "server", "ingress", "declare_subscriber") == ["occdiff/v1/servers/*/requests/*"]


def test_subjects_follow_the_auth_mode():
    for auth, fields in (("mtls", {"cert_common_names"}), ("usrpwd", {"usernames"}),
                         ("both", {"cert_common_names", "usernames"})):
        subjects = access_control(_spec(auth))["subjects"]
        assert all(set(s) - {"id"} == fields for s in subjects), auth


def test_fleet_files_point_into_the_folder_the_processes_see():
    files = fleet_files(_spec("both"), "/etc/occdiff/zenoh")
    tls = files["robot-1.json5"]["transport"]["link"]["tls"]
    assert tls["connect_certificate"] == "/etc/occdiff/zenoh/robot-1.pem" and tls["enable_mtls"] is True
    assert files["robot-1.json5"]["transport"]["auth"]["usrpwd"]["user"] == "robot-1"
    assert files["router.json5"]["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/etc/occdiff/zenoh/credentials.txt"
    assert files["credentials.txt"].count("\n") == 4


@pytest.mark.parametrize("bad", [
    dict(robots=(), servers=(Identity("s", "server"),)),
    dict(robots=(Identity("a", "robot"), Identity("a", "robot")), servers=(Identity("s", "server"),)),
    dict(robots=(Identity("router", "robot"),), servers=(Identity("s", "server"),)),
    dict(robots=(Identity("a", "robot"),), servers=(Identity("s", "server"),), auth="none"),
])
def test_bad_fleets_are_refused(bad):
    with pytest.raises(ConfigError):
        FleetSpec(**bad)


def test_ids_that_cannot_be_a_key_chunk_are_refused():
    with pytest.raises(ConfigError, match="robot name"):
        Identity("a/b", "robot")
    assert parse_servers("a, b=*") == [("a", "a"), ("b", "*")]


def test_security_init_writes_the_fleet_and_refuses_to_overwrite_it(tmp_path, capsys):
    out = tmp_path / "fleet"
    assert main(["security", "init", "--robots", "2", "--auth", "usrpwd", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["credentials.txt", "robot-1.json5", "robot-2.json5",
                                                     "router.json5", "server.json5"]
    assert stat.S_IMODE((out / "credentials.txt").stat().st_mode) == 0o600
    router = json.loads((out / "router.json5").read_text())
    assert router["access_control"]["default_permission"] == "deny"
    assert "occdiff router --listen tcp/0.0.0.0:7447" in capsys.readouterr().out
    assert main(["security", "init", "--robots", "2", "--auth", "usrpwd", "--out", str(out)]) == 2
    assert "already holds" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command line")
def test_security_init_with_mtls_makes_a_ca_and_one_certificate_each(tmp_path):
    import subprocess

    out = tmp_path / "fleet"
    assert main(["security", "init", "--robot-ids", "scout", "--hosts", "router,10.0.0.5", "--out", str(out),
                 "--paths-as", "/etc/occdiff/zenoh"]) == 0
    for name in ("ca", "router", "scout", "server"):
        assert (out / f"{name}.pem").is_file() and stat.S_IMODE((out / f"{name}-key.pem").stat().st_mode) == 0o600
    text = subprocess.run(["openssl", "x509", "-in", str(out / "router.pem"), "-noout", "-text"],
                          capture_output=True, text=True, check=True).stdout
    assert "DNS:router" in text and "IP Address:10.0.0.5" in text
    verify = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / "scout.pem")],
                            capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    assert json.loads((out / "scout.json5").read_text())["transport"]["link"]["tls"]["root_ca_certificate"] == \
        "/etc/occdiff/zenoh/ca.pem"


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command line")
def test_security_init_takes_a_relative_out_folder(tmp_path, monkeypatch):
    # as documented: `occdiff security init ... --out security` in the folder of compose.yaml
    monkeypatch.chdir(tmp_path)
    assert main(["security", "init", "--robots", "1", "--hosts", "router", "--out", "security",
                 "--paths-as", "/etc/occdiff/zenoh"]) == 0
    for name in ("ca", "router", "robot-1", "server"):
        assert (tmp_path / "security" / f"{name}.pem").is_file() and (tmp_path / "security" / f"{name}-key.pem").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["security"]
