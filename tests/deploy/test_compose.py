"""compose.yaml: valid Compose Specification, and the deployment issues 8 and 18 ask for.

No Docker engine runs here, so these check what can be checked without one: the file against the
Compose Specification JSON schema (vendored by check-jsonschema), and its structure: a router with
scouting off, GPU and CPU server replicas, two robots, optional Prometheus, named volumes, and only
commands the ``occdiff`` CLI really has; and the secure fleet (profiles ``secure`` / ``secure-cpu``):
the same services on ``tls/`` with the files of the documented ``occdiff security init`` mounted.
"""

from __future__ import annotations

import copy

import jsonschema
import pytest
import yaml
from compose_file import (
    ROOT,
    SECURITY_MOUNT,
    compose_schema,
    documented_security_init,
    interpolate,
    load_compose,
    started_services,
)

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


OPEN = {"gpu": {"router", "server", "robot-1", "robot-2"}, "cpu": {"router", "server-cpu", "robot-1", "robot-2"}}
SECURE_ROBOTS = {f"robot-secure-{i}" for i in range(1, 5)}
SECURE = {"secure": {"router-secure", "server-secure", *SECURE_ROBOTS},
          "secure-cpu": {"router-secure", "server-cpu-secure", *SECURE_ROBOTS}}


@pytest.mark.parametrize("profile", [*OPEN, *SECURE])
def test_each_server_profile_starts_one_whole_fleet(compose, profile):
    # A profile can only add services, so the open router and robots carry the open profiles: with a
    # secure profile they must not start beside the secure router (one host port 7447, one alias `router`).
    assert started_services(compose, [profile]) == {**OPEN, **SECURE}[profile]
    assert started_services(compose, [profile, "monitoring"]) == {**OPEN, **SECURE}[profile] | {"prometheus"}
    zenoh_ports = [p for n in started_services(compose, [profile]) for p in compose["services"][n].get("ports", [])
                   if str(p).endswith(":7447")]
    assert len(zenoh_ports) == 1, zenoh_ports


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
        assert args.zenoh_config is None
    for name in sorted(SECURE_ROBOTS):
        robot_id = name.replace("-secure", "")
        args = parser.parse_args(interpolate(compose, {})["services"][name]["command"][1:])
        assert args.world == "env2" and args.robot_id == robot_id and str(args.out) == f"/reports/{robot_id}"
        # Zenoh only: HTTP has no per-robot identity, so a secure robot has no HTTP fallback
        assert parse_servers(args.server) == (("tls/router:7447",), ())
        assert args.zenoh_config == f"{SECURITY_MOUNT}/{robot_id}.json5"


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


def test_the_secure_fleet_speaks_tls_to_its_router_with_the_mounted_files(compose):
    services = compose["services"]
    router = services["router-secure"]
    assert router["command"] == ["router"]
    assert router["environment"] == {"OCCDIFF_ROUTER_LISTEN": "tls/0.0.0.0:7447",
                                     "OCCDIFF_ZENOH_CONFIG": f"{SECURITY_MOUNT}/router.json5"}
    assert router["healthcheck"] == services["router"]["healthcheck"]
    assert "router" in router["networks"]["default"]["aliases"]  # the name dialled, and in the certificate
    mount = f"./security:{SECURITY_MOUNT}:ro"
    for name in ("router-secure", "server-secure", "server-cpu-secure", *SECURE_ROBOTS):
        assert mount in services[name]["volumes"], name
        assert services[name]["volumes"] == [*(["reports:/reports"] if "robot" in name else []), mount], name
    for name in ("server-secure", "server-cpu-secure"):
        env = services[name]["environment"]
        assert env["OCCDIFF_ZENOH"] == "tls/router:7447" and env["OCCDIFF_ZENOH_MODE"] == "client", name
        assert env["OCCDIFF_ZENOH_CONFIG"] == f"{SECURITY_MOUNT}/server.json5", name
        assert list(services[name]["depends_on"]) == ["router-secure"], name
        # the servers' HTTP is no way around the access control: the workstation's loopback only
        assert all(str(p).startswith("127.0.0.1:") for p in services[name]["ports"]), name
    for name in SECURE_ROBOTS:
        assert list(services[name]["depends_on"]) == ["router-secure"], name
        assert "environment" not in services[name], "a secure robot needs no HTTP token"


def test_the_documented_security_init_writes_what_the_secure_services_read():
    import argparse

    from occdiff.commands_security import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(documented_security_init()[2:])
    assert args.security_command == "init" and args.auth == "mtls" and args.servers == "server=*"
    assert args.robots == 4 and str(args.out) == "security"        # robot-1..robot-4 in ./security
    assert args.paths_as == SECURITY_MOUNT                          # the paths inside the files: the mount
    assert "router" in args.hosts.split(",")                        # the name the secure services dial


@pytest.mark.parametrize(("gpu_name", "cpu_name"), [("server", "server-cpu"), ("server-secure", "server-cpu-secure")])
def test_servers_gpu_reservation_cpu_profile_and_replicas(compose, gpu_name, cpu_name):
    services = compose["services"]
    gpu, cpu = services[gpu_name], services[cpu_name]
    profiles = {"server": (["gpu"], ["cpu"]), "server-secure": (["secure"], ["secure-cpu"])}[gpu_name]
    assert (gpu["profiles"], cpu["profiles"]) == profiles
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert any(d["driver"] == "nvidia" and "gpu" in d["capabilities"] for d in devices)
    assert gpu["environment"]["OCCDIFF_DEVICE"] == "cuda" and cpu["environment"]["OCCDIFF_DEVICE"] == "cpu"
    assert gpu["build"]["args"]["VARIANT"] == "cuda" and cpu["build"]["args"]["VARIANT"] == "cpu"
    defaults = interpolate(compose, {})["services"]
    assert int(defaults[gpu_name]["deploy"]["replicas"]) >= 2
    assert int(defaults[cpu_name]["deploy"]["replicas"]) >= 2
    assert int(interpolate(compose, {"OCCDIFF_DEPLOY_REPLICAS": "5"})["services"][gpu_name]["deploy"]["replicas"]) == 5
    for svc in (gpu, cpu):
        assert svc["environment"]["OCCDIFF_HTTP"] == "0.0.0.0:8000"
        assert "predictor" in svc["networks"]["default"]["aliases"]
        # a stop must leave time for the server's drain
        assert int(svc["stop_grace_period"].rstrip("s")) > int(svc["environment"]["OCCDIFF_DRAIN_TIMEOUT_S"])
    # a replica range on the host, so `--scale` does not collide on one port
    host_ports = defaults[gpu_name]["ports"][0].split(":")[-2]  # [127.0.0.1:]8000-8003:8000
    low, high = map(int, host_ports.split("-"))
    assert high - low + 1 >= int(defaults[gpu_name]["deploy"]["replicas"])


@pytest.mark.parametrize(("profile", "want"), [("gpu", {"robot-1", "robot-2"}),
                                             ("secure", {f"robot-{i}" for i in range(1, 5)})])
def test_the_robots_write_reports_to_a_named_volume(compose, profile, want):
    services = compose["services"]
    robots = [n for n in started_services(compose, [profile]) if services[n]["command"][:1] == ["robot"]]
    ids = {_flag_values(services[r]["command"], "--robot-id")[0] for r in robots}
    assert ids == want and len(robots) == len(want)
    for r in robots:
        assert "reports:/reports" in services[r]["volumes"]
        assert any(a.startswith("/reports/") for a in services[r]["command"])
        # formerly "no profile": the robots now come with every server profile instead (see above)
        assert set(services[r]["profiles"]) == ({"gpu", "cpu"} if profile in OPEN else {"secure", "secure-cpu"})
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


@pytest.mark.parametrize("service", ["server", "server-cpu", "server-secure", "server-cpu-secure"])
def test_server_environment_is_what_occdiff_serve_reads(compose, service):
    import argparse
    from dataclasses import fields

    from occdiff.server.settings import ENV_PREFIX, Settings, add_arguments

    known = {ENV_PREFIX + f.name.upper() for f in fields(Settings)} | {ENV_PREFIX + "LATENCY_BUDGET"}  # --latency-budget, no field of its own
    env = _settings_env(interpolate(compose, {})["services"][service]["environment"])
    assert set(env) <= known, f"{service}: occdiff serve ignores {sorted(set(env) - known)}"
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    settings = Settings.from_args(parser.parse_args([]), env)
    secure = service.endswith("-secure")
    assert settings.http == ("0.0.0.0", 8000) and settings.zenoh == ("tls" if secure else "tcp") + "/router:7447"
    assert str(settings.zenoh_config) == (f"{SECURITY_MOUNT}/server.json5" if secure else "None")
    assert settings.zenoh_mode == "client" and settings.api_token is None  # compose's empty default: no token
    assert str(settings.model).startswith("/opt/occdiff/models/")
    with_token = _settings_env(interpolate(compose, {"OCCDIFF_DEPLOY_API_TOKEN": "t0k"})["services"][service]
                               ["environment"])
    assert Settings.from_args(parser.parse_args([]), with_token).api_token == "t0k"
    assert settings.latency_budget_s is None and settings.precision == "auto"  # compose's defaults
    assert settings.latency_budget_batches is None
    for value, seconds, batches in (("4", 4.0, None), ("4x", None, 4.0)):
        budget = _settings_env(interpolate(compose, {"OCCDIFF_DEPLOY_LATENCY_BUDGET": value})["services"][service]
                               ["environment"])
        s = Settings.from_args(parser.parse_args([]), budget)
        assert (s.latency_budget_s, s.latency_budget_batches) == (seconds, batches)


def test_server_image_environment_is_what_occdiff_serve_reads():
    import re
    from dataclasses import fields

    from occdiff.server.settings import ENV_PREFIX, Settings

    known = {ENV_PREFIX + f.name.upper() for f in fields(Settings)} | {ENV_PREFIX + "LATENCY_BUDGET"}
    text = (ROOT / "docker" / "server.Dockerfile").read_text()
    used = set(re.findall(r"\b(OCCDIFF_[A-Z_]+)=", text))
    assert {"OCCDIFF_MODEL", "OCCDIFF_HTTP", "OCCDIFF_ZENOH", "OCCDIFF_ZENOH_MODE"} <= used
    assert used <= known, sorted(used - known)
