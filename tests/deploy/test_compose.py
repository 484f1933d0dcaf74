"""compose.yaml: valid Compose Specification, and the deployment issue 8 asks for.

No Docker engine runs here, so these check what can be checked without one: the file against the
Compose Specification JSON schema (vendored by check-jsonschema), and its structure: a router with
scouting off, GPU and CPU server replicas, two robots, optional Prometheus, named volumes, and only
commands the ``occdiff`` CLI really has.
"""

from __future__ import annotations

import copy

import jsonschema
import pytest
import yaml
from compose_file import ROOT, compose_schema, interpolate, load_compose

from occdiff.cli import COMMANDS


@pytest.fixture(scope="module")
def compose():
    return load_compose()


@pytest.fixture(scope="module")
def validator():
    schema = compose_schema()
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def _errors(validator, doc):
    return [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(doc)]


def test_compose_file_validates_against_the_compose_spec(compose, validator):
    assert _errors(validator, compose) == []
    # as Compose sees it after interpolation with no host variables set (the documented defaults)
    assert _errors(validator, interpolate(compose, {})) == []


@pytest.mark.parametrize("break_it", [
    lambda d: d["services"]["router"].update(commmand=["router"]),           # misspelt key
    lambda d: d["services"]["server"]["deploy"].update(replicas=[2]),        # wrong type
    lambda d: d["services"]["robot-1"].update(restart=None, ports=[{"target": "x"}]),
    lambda d: d.update(volumes={"reports": {"driver": 3}}),
])
def test_the_schema_check_catches_broken_files(compose, validator, break_it):
    doc = copy.deepcopy(compose)
    break_it(doc)
    assert _errors(validator, doc), "the schema accepted a broken compose file"


def _flag_values(command: list[str], flag: str) -> list[str]:
    return [command[i + 1] for i, a in enumerate(command[:-1]) if a == flag]


def test_robot_commands_parse_with_occdiff_robot(compose):
    import argparse

    from occdiff.client.robot_cli import add_arguments, parse_servers

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    for name in ("robot-1", "robot-2"):
        command = interpolate(compose, {})["services"][name]["command"]
        args = parser.parse_args(command[1:])
        assert args.world == "env2" and args.robot_id == name and str(args.out) == f"/reports/{name}"
        assert parse_servers(args.server) == (("tcp/router:7447",), ("http://predictor:8000",))


def test_every_command_is_an_occdiff_subcommand(compose):
    for name, svc in compose["services"].items():
        if name == "prometheus":
            continue
        command = svc["command"]
        assert isinstance(command, list) and command, name
        assert command[0] in COMMANDS, f"{name} runs `occdiff {command[0]}`, which the CLI does not have"


def test_router_listens_on_all_interfaces_and_everyone_connects_to_it(compose):
    services = compose["services"]
    router = services["router"]
    assert router["command"][0] == "router"
    assert router["environment"]["OCCDIFF_ROUTER_LISTEN"] == "tcp/0.0.0.0:7447"
    assert any(str(p).endswith(":7447") for p in router["ports"])
    for name in ("server", "server-cpu"):
        env = services[name]["environment"]
        assert env["OCCDIFF_ZENOH"] == "tcp/router:7447" and env["OCCDIFF_ZENOH_MODE"] == "client", name
        assert "router" in services[name]["depends_on"]
    for name in ("robot-1", "robot-2"):
        assert _flag_values(services[name]["command"], "--server") == ["tcp/router:7447", "http://predictor:8000"]


def test_servers_gpu_reservation_cpu_profile_and_replicas(compose):
    services = compose["services"]
    gpu, cpu = services["server"], services["server-cpu"]
    assert gpu["profiles"] == ["gpu"] and cpu["profiles"] == ["cpu"]
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert any(d["driver"] == "nvidia" and "gpu" in d["capabilities"] for d in devices)
    assert gpu["environment"]["OCCDIFF_DEVICE"] == "cuda" and cpu["environment"]["OCCDIFF_DEVICE"] == "cpu"
    assert gpu["build"]["args"]["VARIANT"] == "cuda" and cpu["build"]["args"]["VARIANT"] == "cpu"
    defaults = interpolate(compose, {})["services"]
    assert int(defaults["server"]["deploy"]["replicas"]) >= 2
    assert int(defaults["server-cpu"]["deploy"]["replicas"]) >= 2
    assert int(interpolate(compose, {"OCCDIFF_DEPLOY_REPLICAS": "5"})["services"]["server"]["deploy"]["replicas"]) == 5
    for svc in (gpu, cpu):
        assert svc["environment"]["OCCDIFF_HTTP"] == "0.0.0.0:8000"
        assert "predictor" in svc["networks"]["default"]["aliases"]
        # a stop must leave time for the server's drain
        assert int(svc["stop_grace_period"].rstrip("s")) > int(svc["environment"]["OCCDIFF_DRAIN_TIMEOUT_S"])
    # a replica range on the host, so `--scale` does not collide on one port
    host_ports = defaults["server"]["ports"][0].split(":")[0]
    low, high = map(int, host_ports.split("-"))
    assert high - low + 1 >= int(defaults["server"]["deploy"]["replicas"])


def test_two_robots_write_reports_to_a_named_volume(compose):
    services = compose["services"]
    robots = [n for n, s in services.items() if s["command"][:1] == ["robot"]]
    assert sorted(robots) == ["robot-1", "robot-2"]
    ids = {_flag_values(services[r]["command"], "--robot-id")[0] for r in robots}
    assert ids == {"robot-1", "robot-2"}
    for r in robots:
        assert "reports:/reports" in services[r]["volumes"]
        assert any(a.startswith("/reports/") for a in services[r]["command"])
        assert "profiles" not in services[r], "robots run in every profile"
    assert "reports" in compose["volumes"]


def test_named_volumes_are_declared(compose):
    declared = set(compose["volumes"])
    for name, svc in compose["services"].items():
        for vol in svc.get("volumes", []):
            source = vol.split(":")[0]
            if not source.startswith((".", "/")):
                assert source in declared, f"{name} uses undeclared volume {source}"


def test_optional_prometheus_scrapes_every_replica(compose):
    prom = compose["services"]["prometheus"]
    assert prom["profiles"] == ["monitoring"]
    assert ":" in prom["image"] and not prom["image"].endswith(":latest")
    mount = next(v for v in prom["volumes"] if v.startswith("./"))
    config = yaml.safe_load((ROOT / mount.split(":")[0]).read_text())
    job = next(j for j in config["scrape_configs"] if j["job_name"] == "occdiff-server")
    assert job["metrics_path"] == "/metrics"
    sd = job["dns_sd_configs"][0]
    assert sd["names"] == ["predictor"] and sd["port"] == 8000


@pytest.mark.parametrize(("text", "env", "want"), [
    ("${A:-x}", {}, "x"), ("${A:-x}", {"A": ""}, "x"), ("${A-x}", {"A": ""}, ""), ("${A-x}", {}, "x"),
    ("a${A}b", {"A": "1"}, "a1b"), ("$A/$$B", {"A": "1"}, "1/$B"), ("${A:-}", {}, ""),
])
def test_interpolation_follows_compose(text, env, want):
    assert interpolate(text, env) == want


def test_required_variables_are_reported():
    with pytest.raises(ValueError, match="A is required: set it"):
        interpolate("${A:?set it}", {})


def _settings_env(env: dict) -> dict[str, str]:
    return {k: str(v) for k, v in env.items() if v is not None}


@pytest.mark.parametrize("service", ["server", "server-cpu"])
def test_server_environment_is_what_occdiff_serve_reads(compose, service):
    import argparse
    from dataclasses import fields

    from occdiff.server.settings import ENV_PREFIX, Settings, add_arguments

    known = {ENV_PREFIX + f.name.upper() for f in fields(Settings)}
    env = _settings_env(interpolate(compose, {})["services"][service]["environment"])
    assert set(env) <= known, f"{service}: occdiff serve ignores {sorted(set(env) - known)}"
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    settings = Settings.from_args(parser.parse_args([]), env)
    assert settings.http == ("0.0.0.0", 8000) and settings.zenoh == "tcp/router:7447"
    assert settings.zenoh_mode == "client" and settings.api_token is None  # compose's empty default: no token
    assert str(settings.model).startswith("/opt/occdiff/models/")
    with_token = _settings_env(interpolate(compose, {"OCCDIFF_DEPLOY_API_TOKEN": "t0k"})["services"][service]
                               ["environment"])
    assert Settings.from_args(parser.parse_args([]), with_token).api_token == "t0k"
    assert settings.latency_budget_s is None and settings.precision == "auto"  # compose's defaults
    budget = _settings_env(interpolate(compose, {"OCCDIFF_DEPLOY_LATENCY_BUDGET_S": "4"})["services"][service]
                           ["environment"])
    assert Settings.from_args(parser.parse_args([]), budget).latency_budget_s == 4.0


def test_server_image_environment_is_what_occdiff_serve_reads():
    import re
    from dataclasses import fields

    from occdiff.server.settings import ENV_PREFIX, Settings

    known = {ENV_PREFIX + f.name.upper() for f in fields(Settings)}
    text = (ROOT / "docker" / "server.Dockerfile").read_text()
    used = set(re.findall(r"\b(OCCDIFF_[A-Z_]+)=", text))
    assert {"OCCDIFF_MODEL", "OCCDIFF_HTTP", "OCCDIFF_ZENOH", "OCCDIFF_ZENOH_MODE"} <= used
    assert used <= known, sorted(used - known)
