"""Server settings: one :class:`Settings`, built once at the entry point from flags and ``OCCDIFF_*`` variables.

Precedence: a command-line flag, else its environment variable, else the default. Nothing here reads the
environment at import time: :meth:`Settings.from_args` takes the environment as an argument.
"""

from __future__ import annotations

import argparse
import re
import socket
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Literal

from occdiff.shared import keys
from occdiff.shared.errors import ConfigError
from occdiff.shared.protocol import MAX_BATCH_ITEMS, MAX_MESSAGE_BYTES

__all__ = ["AUTO_BUDGET_BATCHES", "DEFAULT_MIN_QUEUE_SAMPLES", "ENV_PREFIX", "Settings", "add_arguments",
           "default_server_id", "parse_latency_budget"]

ENV_PREFIX = "OCCDIFF_"
DEFAULT_MIN_QUEUE_SAMPLES = 25
"""The default queue holds at least this many samples: a default robot round (1 robot-centric + up to 3
frontier-centric cubes x 5 samples = 20) with room for a second robot's first request (5)."""
AUTO_BUDGET_BATCHES = 4.0
"""``--latency-budget auto``: the budget is this many times the measured compute time of one full batch."""
_OFF = ("", "off", "none", "no", "false", "0")
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")


def default_server_id() -> str:
    """The host name, made safe for a Zenoh key chunk."""
    name = re.sub(rf"[^{keys.ID_CHARS}]", "-", socket.gethostname())[:64].strip("-.")
    return name or "occdiff"


@dataclass(frozen=True)
class Settings:
    """Everything ``occdiff serve`` is configured with (see ``docs/server.md`` for each one).

    ``http`` is ``(host, port)`` or None (HTTP off); ``zenoh`` an endpoint like ``tcp/127.0.0.1:7447``
    or None (Zenoh off). Times in seconds unless the name says otherwise.
    """

    model: Path
    device: str = "auto"
    http: tuple[str, int] | None = ("127.0.0.1", 8000)
    zenoh: str | None = "tcp/127.0.0.1:7447"
    zenoh_mode: Literal["router", "client"] = "router"
    zenoh_config: Path | None = None
    server_id: str = "occdiff"
    max_batch_samples: int = 8
    max_wait_ms: float = 10.0
    max_queue_samples: int | None = None  # None: see queue_samples
    early_start: bool = True
    wait_fraction: float = 0.05
    latency_budget_s: float | None = None  # None: admit by queue length alone (or by latency_budget_batches)
    latency_budget_batches: float | None = None  # the budget in full-batch compute times (measured at start)
    max_body_bytes: int = MAX_MESSAGE_BYTES
    body_timeout_s: float = 30.0
    max_batch_items: int = 64
    drain_timeout_s: float = 30.0
    threads: int | None = None
    compile: bool = False
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    log_level: str = "info"
    switch_interval_s: float = 0.0005
    api_token: str | None = None

    def __post_init__(self) -> None:
        if self.http is not None:
            host, port = self.http
            if not host or not (0 <= port <= 65535):
                raise ConfigError(f"--http must be HOST:PORT with a port in [0, 65535], got {host}:{port}",
                                  field="http")
        if self.zenoh is not None and not _ENDPOINT_RE.match(self.zenoh):
            raise ConfigError(f"--zenoh must be a Zenoh endpoint like tcp/127.0.0.1:7447, got {self.zenoh!r}",
                              field="zenoh")
        if self.http is None and self.zenoh is None:
            raise ConfigError("both --http and --zenoh are off: the server would serve nobody", field="http")
        if self.zenoh_mode not in ("router", "client"):
            raise ConfigError(f"--zenoh-mode must be 'router' or 'client', got {self.zenoh_mode!r}",
                              field="zenoh_mode")
        try:
            keys.validate_id(self.server_id, "--server-id")
        except ConfigError as exc:
            raise ConfigError(exc.message, field="server_id") from None
        _check_range("max_batch_samples", self.max_batch_samples, 1, 4096)
        _check_range("max_wait_ms", self.max_wait_ms, 0, 60_000)
        _check_range("wait_fraction", self.wait_fraction, 0, 1)
        if self.max_queue_samples is not None:
            _check_range("max_queue_samples", self.max_queue_samples, 1, 1 << 20)
        if self.latency_budget_s is not None:
            _check_range("latency_budget_s", self.latency_budget_s, 1e-3, 3600)
        if self.latency_budget_batches is not None:
            _check_range("latency_budget_batches", self.latency_budget_batches, 1, 1000)
            if self.latency_budget_s is not None:
                raise ConfigError("give the latency budget once: in seconds (--latency-budget-s, --latency-budget "
                                  "4.5s) or in batch times (--latency-budget 4x / auto), not both",
                                  field="latency_budget")
        _check_range("max_body_bytes", self.max_body_bytes, 1024, 1 << 30)
        _check_range("body_timeout_s", self.body_timeout_s, 1e-3, 3600)
        _check_range("max_batch_items", self.max_batch_items, 1, MAX_BATCH_ITEMS)
        _check_range("drain_timeout_s", self.drain_timeout_s, 0, 3600)
        if self.threads is not None:
            _check_range("threads", self.threads, 1, 1024)
        _check_range("switch_interval_s", self.switch_interval_s, 1e-6, 1.0)
        if self.precision not in ("auto", "fp32", "bf16"):
            raise ConfigError(f"--precision must be auto, fp32 or bf16, got {self.precision!r}", field="precision")
        if self.log_level.lower() not in ("debug", "info", "warning", "error", "critical"):
            raise ConfigError(f"--log-level must be debug, info, warning, error or critical, got {self.log_level!r}",
                              field="log_level")

    @property
    def queue_samples(self) -> int:
        """The effective queue bound, samples: ``--max-queue-samples``, else ``max(2 x max batch samples,
        DEFAULT_MIN_QUEUE_SAMPLES)`` so that one default robot round always fits an otherwise idle server."""
        if self.max_queue_samples is not None:
            return self.max_queue_samples
        return max(2 * self.max_batch_samples, DEFAULT_MIN_QUEUE_SAMPLES)

    @property
    def http_url(self) -> str | None:
        if self.http is None:
            return None
        host, port = self.http
        return f"http://{f'[{host}]' if ':' in host else host}:{port}"

    def describe(self) -> dict[str, Any]:
        """The settings for logs, with the token hidden."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["api_token"] = "set" if self.api_token else None
        out["model"] = str(self.model)
        out["zenoh_config"] = str(self.zenoh_config) if self.zenoh_config else None
        return out

    @classmethod
    def from_args(cls, args: argparse.Namespace, env: Mapping[str, str]) -> Settings:
        """Flags (None when not given) over ``OCCDIFF_*`` variables in ``env`` over defaults."""

        def pick(name: str) -> Any:
            flag = getattr(args, name, None)
            if flag is not None:
                return flag
            raw = env.get(ENV_PREFIX + name.upper())
            return None if raw is None else _parse(name, raw)

        model = pick("model")
        if model is None:
            raise ConfigError("no model: pass --model DIR or set OCCDIFF_MODEL", field="model")
        kw: dict[str, Any] = {"model": Path(model)}
        for f in fields(cls):
            if f.name in ("model", "api_token"):
                continue
            val = pick(f.name)
            if f.name in ("http", "zenoh") and isinstance(val, str):
                val = _parse(f.name, val)
                kw[f.name] = val
                continue
            if val is not None:
                kw[f.name] = val
        if kw.get("http") is _NONE:
            kw["http"] = None
        if kw.get("zenoh") is _NONE:
            kw["zenoh"] = None
        if kw.get("latency_budget_s") is _NONE:
            kw["latency_budget_s"] = None
        raw_budget = getattr(args, "latency_budget", None)
        if raw_budget is not None and getattr(args, "latency_budget_s", None) is not None:
            raise ConfigError("give the latency budget once: --latency-budget or --latency-budget-s, not both",
                              field="latency_budget")
        if raw_budget is None and getattr(args, "latency_budget_s", None) is None:
            raw_budget = env.get(ENV_PREFIX + "LATENCY_BUDGET")  # a flag beats the environment
        if raw_budget is not None:
            seconds, batches = parse_latency_budget(raw_budget)
            kw["latency_budget_s"], kw["latency_budget_batches"] = seconds, batches
        if kw.get("zenoh_config") is not None:
            kw["zenoh_config"] = Path(kw["zenoh_config"])
        kw.setdefault("server_id", default_server_id())
        token = env.get(ENV_PREFIX + "API_TOKEN")
        kw["api_token"] = token if token else None
        return cls(**kw)


_NONE = object()  # "explicitly off" for --http / --zenoh


def parse_latency_budget(raw: str) -> tuple[float | None, float | None]:
    """``--latency-budget`` text to ``(seconds, batch_times)``, at most one of them set: ``"4x"`` ->
    ``(None, 4.0)``, ``"4.5s"`` / ``"4.5"`` -> ``(4.5, None)``, ``"auto"`` -> ``(None, AUTO_BUDGET_BATCHES)``,
    ``"off"`` -> ``(None, None)``."""
    text = raw.strip().lower()
    if text in _OFF:
        return None, None
    if text == "auto":
        return None, AUTO_BUDGET_BATCHES
    unit = text[-1:] if text[-1:] in ("x", "s") else "s"
    number = text[:-1] if text[-1:] in ("x", "s") else text
    try:
        value = float(number)
    except ValueError:
        raise ConfigError(f"--latency-budget must be Nx (batch times), SECONDS (e.g. 4.5s), auto or off, "
                          f"got {raw!r}", field="latency_budget") from None
    return (value, None) if unit == "s" else (None, value)


def _check_range(name: str, value: float, lo: float, hi: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not lo <= value <= hi:
        raise ConfigError(f"--{name.replace('_', '-')} must lie in [{lo:g}, {hi:g}], got {value!r}", field=name)


_INTS = ("max_batch_samples", "max_queue_samples", "max_body_bytes", "max_batch_items", "threads")
_FLOATS = ("max_wait_ms", "wait_fraction", "latency_budget_s", "latency_budget_batches", "body_timeout_s",
           "drain_timeout_s", "switch_interval_s")


def _parse(name: str, raw: str) -> Any:
    """One setting from its text form (environment variables, and ``--http`` / ``--zenoh`` flags)."""
    text = raw.strip()
    env = ENV_PREFIX + name.upper()
    if name == "http":
        if text.lower() in _OFF:
            return _NONE
        host, sep, port = text.rpartition(":")
        host = host.strip("[]")
        if not sep or not host or not port.isdigit():
            raise ConfigError(f"--http / {env} must be HOST:PORT (or 'off'), got {raw!r}", field="http")
        return (host, int(port))
    if name == "zenoh":
        return _NONE if text.lower() in _OFF else text
    if name == "latency_budget_s" and text.lower() in _OFF:
        return _NONE  # explicitly off (e.g. compose's empty default)
    if name in _INTS:
        try:
            return int(text)
        except ValueError:
            raise ConfigError(f"{env} must be an integer, got {raw!r}", field=name) from None
    if name in _FLOATS:
        try:
            return float(text)
        except ValueError:
            raise ConfigError(f"{env} must be a number, got {raw!r}", field=name) from None
    if name in ("compile", "early_start"):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in _OFF:
            return False
        raise ConfigError(f"{env} must be true or false, got {raw!r}", field=name)
    return text


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``occdiff serve`` flags; every default is None so that environment variables can fill in. The
    defaults the help text names are :class:`Settings`' own (one table: the dataclass)."""
    a = parser.add_argument
    d = {f.name: f.default for f in fields(Settings)}
    http = d["http"]
    a("--model", metavar="DIR", help="model directory (occdiff_model.json + diffusers weights) [OCCDIFF_MODEL]")
    a("--device", help=f"auto, cpu, cuda or cuda:N (default {d['device']}) [OCCDIFF_DEVICE]")
    a("--http", metavar="HOST:PORT", help=f"HTTP bind address, 'off' to disable (default {http[0]}:{http[1]}) [OCCDIFF_HTTP]")
    a("--zenoh", metavar="ENDPOINT",
      help=f"Zenoh endpoint, 'off' to disable (default {d['zenoh']}) [OCCDIFF_ZENOH]")
    a("--zenoh-mode", choices=("router", "client"),
      help="router: listen on --zenoh (robots connect here); client: connect to a router at --zenoh "
           f"(default {d['zenoh_mode']}) [OCCDIFF_ZENOH_MODE]")
    a("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config (TLS, access control) [OCCDIFF_ZENOH_CONFIG]")
    a("--server-id", help="id in the Zenoh keys (default: host name) [OCCDIFF_SERVER_ID]")
    a("--max-batch-samples", type=int, help=f"samples per engine batch (default {d['max_batch_samples']}) [OCCDIFF_MAX_BATCH_SAMPLES]")
    a("--max-wait-ms", type=float, help=f"longest wait for a batch to fill, ms (default {d['max_wait_ms']:g}) [OCCDIFF_MAX_WAIT_MS]")
    a("--max-queue-samples", type=int,
      help=f"queued samples before shedding (default: max(2 x max batch samples, {DEFAULT_MIN_QUEUE_SAMPLES})) "
           "[OCCDIFF_MAX_QUEUE_SAMPLES]")
    a("--no-early-start", dest="early_start", action="store_const", const=False,
      help="always wait --max-wait-ms for a batch to fill, even when every active robot is already queued "
           "[OCCDIFF_EARLY_START=false]")
    a("--wait-fraction", type=float,
      help="while active robots have nothing queued, a batch waits this fraction of a batch's compute time "
           f"after the engine frees up for them (default {d['wait_fraction']:g}) [OCCDIFF_WAIT_FRACTION]")
    a("--latency-budget", metavar="Nx|SECONDS|auto|off",
      help="shed a request at once when the server expects to answer it (or one already queued) later than "
           "this after arrival: 'Nx' = N times the compute time of one full batch, measured at start and "
           "learned from the batches run so far (portable across machines); '4.5s' or '4.5' = seconds; "
           f"'auto' = {AUTO_BUDGET_BATCHES:g}x (default: off) [OCCDIFF_LATENCY_BUDGET]")
    a("--latency-budget-s", type=float,
      help="the latency budget in seconds (same as --latency-budget SECONDS) [OCCDIFF_LATENCY_BUDGET_S]")
    a("--max-body-bytes", type=int, help=f"HTTP body / Zenoh payload limit (default {MAX_MESSAGE_BYTES}) "
                                         "[OCCDIFF_MAX_BODY_BYTES]")
    a("--body-timeout-s", type=float,
      help="longest an HTTP request body may take to arrive, s; slower bodies get 408 body_timeout "
           f"(default {d['body_timeout_s']:g}) [OCCDIFF_BODY_TIMEOUT_S]")
    a("--max-batch-items", type=int, help=f"items per /v1/predict/batch (default {d['max_batch_items']}) [OCCDIFF_MAX_BATCH_ITEMS]")
    a("--drain-timeout-s", type=float, help=f"longest drain on SIGTERM, s (default {d['drain_timeout_s']:g}) [OCCDIFF_DRAIN_TIMEOUT_S]")
    a("--threads", type=int, help="torch intra-op threads (default: torch's) [OCCDIFF_THREADS]")
    a("--compile", action="store_const", const=True, help="torch.compile the U-Net [OCCDIFF_COMPILE]")
    a("--precision", choices=("auto", "fp32", "bf16"),
      help="U-Net precision: auto = bf16 autocast on a CUDA device that supports it, else float32; bf16 on a "
           "CPU needs bfloat16 convolutions (AVX-512 or AMX; probed at start, refused with exit 2 where "
           f"missing) (default {d['precision']}) [OCCDIFF_PRECISION]")
    a("--log-level", help=f"debug, info, warning, error (default {d['log_level']}) [OCCDIFF_LOG_LEVEL]")
    a("--switch-interval-s", type=float,
      help=f"sys.setswitchinterval for the server process (default {d['switch_interval_s']:g}) [OCCDIFF_SWITCH_INTERVAL_S]")
