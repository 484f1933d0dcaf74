"""Server settings: flags over OCCDIFF_* variables over defaults, each bad value one precise ConfigError."""

from __future__ import annotations

import argparse

import pytest

from occdiff.server import settings as settings_mod
from occdiff.server.settings import Settings
from occdiff.shared.errors import ConfigError


def parse(argv: list[str], env: dict[str, str] | None = None) -> Settings:
    parser = argparse.ArgumentParser()
    settings_mod.add_arguments(parser)
    return Settings.from_args(parser.parse_args(argv), env or {})


def test_defaults_bind_loopback():
    s = parse(["--model", "m"])
    assert s.http == ("127.0.0.1", 8000) and s.zenoh == "tcp/127.0.0.1:7447" and s.zenoh_mode == "router"
    # the default queue holds a default robot round (1 RC + up to n_max FC cubes) and a second robot's first cube
    from occdiff.client.frontiers import FrontierConfig
    from occdiff.client.robot import RobotConfig

    robot = RobotConfig()
    round_samples = robot.rc_samples + FrontierConfig().n_max * robot.fc_samples
    assert round_samples + robot.rc_samples <= s.queue_samples
    assert s.max_batch_samples == 8 and s.queue_samples == 25
    assert parse(["--model", "m", "--max-batch-samples", "2"]).queue_samples == 25
    assert parse(["--model", "m", "--max-batch-samples", "16"]).queue_samples == 32
    assert parse(["--model", "m", "--max-batch-samples", "32"]).queue_samples == 64
    assert parse(["--model", "m", "--max-queue-samples", "3"]).queue_samples == 3
    assert s.api_token is None and s.http_url == "http://127.0.0.1:8000"


def test_flags_win_over_environment_over_defaults():
    env = {"OCCDIFF_MODEL": "from-env", "OCCDIFF_MAX_BATCH_SAMPLES": "4", "OCCDIFF_MAX_WAIT_MS": "2.5",
           "OCCDIFF_ZENOH_MODE": "client", "OCCDIFF_HTTP": "0.0.0.0:9000", "OCCDIFF_API_TOKEN": "tok",
           "OCCDIFF_COMPILE": "true", "OCCDIFF_SERVER_ID": "gpu-1", "OCCDIFF_LATENCY_BUDGET_S": "12.5",
           "OCCDIFF_BODY_TIMEOUT_S": "7"}
    s = parse(["--max-batch-samples", "16"], env)
    assert str(s.model) == "from-env" and s.max_batch_samples == 16 and s.max_wait_ms == 2.5
    assert s.zenoh_mode == "client" and s.http == ("0.0.0.0", 9000) and s.compile and s.server_id == "gpu-1"
    assert s.api_token == "tok" and s.describe()["api_token"] == "set" and s.latency_budget_s == 12.5
    assert parse(["--model", "m"]).latency_budget_s is None
    assert parse(["--model", "m"], {"OCCDIFF_LATENCY_BUDGET_S": "off"}).latency_budget_s is None
    assert parse(["--model", "m"], {"OCCDIFF_LATENCY_BUDGET_S": ""}).latency_budget_s is None
    assert s.body_timeout_s == 7.0 and parse(["--model", "m"]).body_timeout_s == 30.0
    assert parse(["--model", "m", "--body-timeout-s", "2"], env).body_timeout_s == 2.0
    assert parse(["--model", "m"]).precision == "auto"
    assert parse(["--model", "m"], {"OCCDIFF_PRECISION": "bf16"}).precision == "bf16"
    assert parse(["--model", "m", "--precision", "fp32"], {"OCCDIFF_PRECISION": "bf16"}).precision == "fp32"
    assert parse(["--model", "flag"], env).model.name == "flag"


def test_off_turns_a_front_end_off():
    s = parse(["--model", "m", "--http", "off"])
    assert s.http is None and s.http_url is None
    assert parse(["--model", "m"], {"OCCDIFF_ZENOH": "off"}).zenoh is None
    with pytest.raises(ConfigError, match="serve nobody"):
        parse(["--model", "m", "--http", "off", "--zenoh", "off"])


@pytest.mark.parametrize(("argv", "env", "words"), [
    ([], {}, "no model"),
    (["--model", "m", "--http", "localhost"], {}, "HOST:PORT"),
    (["--model", "m", "--zenoh", "127.0.0.1:7447"], {}, "Zenoh endpoint"),
    (["--model", "m", "--max-batch-samples", "0"], {}, "--max-batch-samples must lie in"),
    (["--model", "m"], {"OCCDIFF_MAX_WAIT_MS": "soon"}, "OCCDIFF_MAX_WAIT_MS must be a number"),
    (["--model", "m"], {"OCCDIFF_MAX_QUEUE_SAMPLES": "1.5"}, "must be an integer"),
    (["--model", "m"], {"OCCDIFF_COMPILE": "maybe"}, "true or false"),
    (["--model", "m", "--server-id", "a/b"], {}, "--server-id"),
    (["--model", "m", "--log-level", "loud"], {}, "--log-level"),
    (["--model", "m", "--latency-budget-s", "0"], {}, "--latency-budget-s must lie in"),
    (["--model", "m"], {"OCCDIFF_BODY_TIMEOUT_S": "0"}, "--body-timeout-s must lie in"),
    (["--model", "m", "--latency-budget", "soon"], {}, "--latency-budget must be Nx"),
    (["--model", "m", "--latency-budget", "0.5x"], {}, "--latency-budget-batches must lie in"),
    (["--model", "m", "--latency-budget", "2x", "--latency-budget-s", "3"], {}, "not both"),
    (["--model", "m"], {"OCCDIFF_PRECISION": "fp16"}, "--precision must be auto, fp32 or bf16"),
])
def test_bad_values_are_precise_config_errors(argv, env, words):
    with pytest.raises(ConfigError, match=words):
        parse(argv, env)


def test_a_latency_budget_in_batch_times_or_seconds():
    assert (parse(["--model", "m", "--latency-budget", "2.5x"]).latency_budget_batches,
            parse(["--model", "m", "--latency-budget", "2.5x"]).latency_budget_s) == (2.5, None)
    auto = parse(["--model", "m", "--latency-budget", "auto"])
    assert auto.latency_budget_batches == settings_mod.AUTO_BUDGET_BATCHES and auto.latency_budget_s is None
    for text in ("4.5s", "4.5", " 4.5S "):
        s = parse(["--model", "m", "--latency-budget", text])
        assert (s.latency_budget_s, s.latency_budget_batches) == (4.5, None)
    off = parse(["--model", "m", "--latency-budget", "off"], {"OCCDIFF_LATENCY_BUDGET_S": "3"})
    assert (off.latency_budget_s, off.latency_budget_batches) == (None, None)
    env = parse(["--model", "m"], {"OCCDIFF_LATENCY_BUDGET": "3x"})
    assert env.latency_budget_batches == 3.0
    # a flag beats the environment, whichever of the two flags it is
    assert parse(["--model", "m", "--latency-budget-s", "2"], {"OCCDIFF_LATENCY_BUDGET": "3x"}).latency_budget_s == 2.0


def test_help_names_the_settings_own_defaults():
    import dataclasses
    import re

    p = argparse.ArgumentParser()
    settings_mod.add_arguments(p)
    text = " ".join(p.format_help().split())
    found = re.findall(r"\(default ([^()]+?)\) \[OCCDIFF_([A-Z_]+)", text)
    defaults = {f.name: f.default for f in dataclasses.fields(Settings)}
    assert len(found) >= 12
    for shown, env in found:
        want = defaults[env.lower()]
        if env == "HTTP":
            want = f"{want[0]}:{want[1]}"
        elif isinstance(want, float):
            want = f"{want:g}"
        assert shown == str(want), (env, shown, want)
