"""``occdiff serve``: one engine, one batcher, HTTP (uvicorn) and Zenoh front-ends, graceful drain.

Start-up order: settings -> engine (weights) -> front-ends open (``/healthz`` live, ``/readyz`` 503) ->
warm-up -> batcher worker starts, ``/readyz`` 200, Zenoh liveliness token declared, the line
``occdiff serve: ready ...`` on stdout. Requests that arrive during warm-up wait in the (bounded) queue.

``SIGTERM`` / ``SIGINT``: ``/readyz`` 503 and the token is withdrawn, new work is refused
(``shutting_down``), queued and running work finishes within ``--drain-timeout-s``, the answers go out,
then HTTP and Zenoh close and the process exits 0.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from occdiff.server import settings as settings_mod
from occdiff.server.settings import Settings

__all__ = ["READY_LINE", "add_arguments", "run", "serve"]

log = logging.getLogger("occdiff.serve")

READY_LINE = "occdiff serve: ready"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    settings_mod.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    cfg = Settings.from_args(args, os.environ)
    # the engine thread holds the GIL for a whole batch: switch often so the front-ends' threads still answer
    # (docs/architecture.md, "Why the threads")
    sys.setswitchinterval(cfg.switch_interval_s)
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from occdiff.model.devices import resolve_precision, select_device
    from occdiff.server.engine import Engine  # torch: only now

    log.info("settings: %s", cfg.describe())
    # before the weights load: a precision the device cannot run is refused in one line (exit 2)
    precision = resolve_precision(select_device(cfg.device), cfg.precision)
    engine = Engine.from_dir(cfg.model, device=cfg.device, threads=cfg.threads, compile=cfg.compile,
                             max_batch_samples=cfg.max_batch_samples, precision=precision)
    return serve(engine, cfg)


def serve(engine: Any, cfg: Settings, *, stop: threading.Event | None = None,
          on_ready: Callable[[dict[str, Any]], None] | None = None) -> int:
    """Serve ``engine`` until ``stop`` is set (or SIGTERM/SIGINT in the main thread); returns the exit status.

    ``on_ready`` gets ``{"http": url | None, "zenoh": endpoint | None, "server_id": ...}`` once ready.
    """
    from occdiff.server.batcher import Batcher, BatchPolicy
    from occdiff.server.metrics import ServerMetrics
    from occdiff.server.service import PredictionService

    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())

    metrics = ServerMetrics()
    policy = BatchPolicy(max_batch_samples=cfg.max_batch_samples, max_wait_s=cfg.max_wait_ms / 1000.0,
                         max_queue_samples=cfg.queue_samples, early_start=cfg.early_start,
                         wait_fraction=cfg.wait_fraction, latency_budget_s=cfg.latency_budget_s,
                         latency_budget_batches=cfg.latency_budget_batches)
    batcher = Batcher(engine, policy, observer=metrics)
    service = PredictionService(engine, batcher, metrics=metrics, server_id=cfg.server_id,
                                max_message_bytes=cfg.max_body_bytes)
    zenoh_svc = None
    http: _HttpThread | None = None
    try:
        if cfg.http is not None:
            from occdiff.server.http_app import create_app

            app = create_app(service, max_body_bytes=cfg.max_body_bytes, max_batch_items=cfg.max_batch_items,
                             api_token=cfg.api_token, body_timeout_s=cfg.body_timeout_s)
            http = _HttpThread(app, cfg.http[0], cfg.http[1], cfg.log_level, cfg.drain_timeout_s)
            http.start()
        if cfg.zenoh is not None:
            from occdiff.server.zenoh_service import ZenohService

            zenoh_svc = ZenohService(service, endpoint=cfg.zenoh, mode=cfg.zenoh_mode, server_id=cfg.server_id,
                                     config_file=cfg.zenoh_config, max_payload_bytes=cfg.max_body_bytes).start()
        t0 = time.monotonic()
        log.info("warming the model up")
        engine.warmup()
        log.info("warm-up took %.2f s", time.monotonic() - t0)
        profile = getattr(engine, "profile", None)
        if policy.has_budget and profile is not None:
            # the latency budget's cost model starts from timed batches of each size, not from guesses
            sizes = sorted({1, cfg.max_batch_samples} | {2 ** k for k in range(1, 12) if 2 ** k < cfg.max_batch_samples})
            for samples, steps, seconds in profile(sizes, steps=4):
                batcher.seed_cost(samples, steps, seconds)
                log.info("cost model: %d samples x %d steps took %.3f s", samples, steps, seconds)
        batcher.start()
        service.mark_ready()
        if zenoh_svc is not None:
            zenoh_svc.announce()
        http_url = cfg.http_url
        if http is not None and cfg.http is not None and cfg.http[1] == 0:  # port 0: say which one it got
            http_url = http_url.rsplit(":", 1)[0] + f":{http.bound_port()}" if http_url else None
        where = {"http": http_url, "zenoh": cfg.zenoh, "zenoh_mode": cfg.zenoh_mode, "server_id": cfg.server_id,
                 "model_id": engine.model_id}
        print(f"{READY_LINE} http={where['http']} zenoh={where['zenoh']} mode={cfg.zenoh_mode} "
              f"server_id={cfg.server_id} model={engine.model_id}", flush=True)
        if on_ready is not None:
            on_ready(where)
        while not stop.wait(0.1):
            if http is not None and not http.is_alive():
                log.error("the HTTP server stopped on its own")
                break
    finally:
        log.info("draining: refusing new work, finishing what is queued")
        service.begin_drain()
        if zenoh_svc is not None:
            zenoh_svc.withdraw()
        stopped = batcher.close(drain=True, timeout_s=cfg.drain_timeout_s)
        if not stopped:
            log.warning("the engine was still busy after the %.0f s drain timeout", cfg.drain_timeout_s)
        if http is not None:
            http.stop(timeout_s=cfg.drain_timeout_s + 5)
        if zenoh_svc is not None:
            zenoh_svc.close()
        log.info("stopped")
    return 0


class _HttpThread:
    """uvicorn in a thread (it then leaves signal handling to us); ``start`` waits until it listens."""

    def __init__(self, app: Any, host: str, port: int, log_level: str, drain_timeout_s: float) -> None:
        import uvicorn

        config = uvicorn.Config(app, host=host, port=port, log_level=log_level.lower(), access_log=False,
                                lifespan="off", timeout_graceful_shutdown=max(1, int(drain_timeout_s)),
                                timeout_keep_alive=30)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="occdiff-http", daemon=True)
        self.host, self.port = host, port

    def start(self, timeout_s: float = 30.0) -> None:
        from occdiff.shared.errors import ConfigError

        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if not self.thread.is_alive():
                raise ConfigError(f"the HTTP server could not listen on {self.host}:{self.port} "
                                  "(port in use or address not available)", field="http")
            if time.monotonic() > deadline:
                raise ConfigError(f"the HTTP server did not start on {self.host}:{self.port} within {timeout_s:g} s",
                                  field="http")
            time.sleep(0.01)

    def is_alive(self) -> bool:
        return self.thread.is_alive()

    def bound_port(self) -> int:
        """The port actually listened on (differs from the asked one for port 0)."""
        for srv in getattr(self.server, "servers", []):
            for sock in srv.sockets:
                return int(sock.getsockname()[1])
        return self.port

    def stop(self, timeout_s: float) -> None:
        self.server.should_exit = True
        self.thread.join(timeout_s)
