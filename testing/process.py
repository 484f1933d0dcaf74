"""A real ``occdiff serve`` in a subprocess, for integration tests and load tests.

    with start_test_server(model_dir, http_port=free_port(), zenoh_endpoint=f"tcp/127.0.0.1:{free_port()}") as srv:
        httpx.post(srv.url + "/v1/predict", ...)
        srv.kill()                      # SIGKILL
        srv = srv.restart()             # same ports, same server id

The helper waits until the server prints its ready line (and, with HTTP, until ``/readyz`` answers 200);
output goes to a log file (``srv.log_path``) so a chatty server never blocks on a full pipe.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

__all__ = ["NO_START_DELAY_JSON5", "TestServer", "free_port", "no_start_delay", "no_start_delay_file", "start_test_server"]

READY_LINE = "occdiff serve: ready"  # = occdiff.server.serve.READY_LINE (not imported: keeps this light)


# A Zenoh router (or peer) waits ``scouting/delay`` (500 ms by default) in ``zenoh.open`` for scouting to find
# others; test sessions only listen on loopback with scouting off, so there is nothing to wait for.
NO_START_DELAY_JSON5 = "{scouting: {delay: 0}}"


def no_start_delay(cfg: Any) -> Any:
    """``cfg`` (a ``zenoh.Config``) with the startup scouting delay set to 0; returns it."""
    cfg.insert_json5("scouting/delay", "0")
    return cfg


def no_start_delay_file(folder: str | os.PathLike[str]) -> Path:
    """A Zenoh JSON5 config file in ``folder`` that only sets the startup scouting delay to 0 (for
    ``--zenoh-config`` or a ``config_file`` argument; occdiff sets mode, endpoints and scouting over it)."""
    path = Path(folder) / "zenoh-no-start-delay.json5"
    path.write_text(NO_START_DELAY_JSON5 + "\n")
    return path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class TestServer:
    """A running ``occdiff serve`` subprocess."""

    __test__ = False  # not a pytest test class

    proc: subprocess.Popen[bytes]
    args: list[str]
    env: dict[str, str]
    log_path: Path
    http_port: int | None
    zenoh_endpoint: str | None
    server_id: str
    ready_timeout_s: float = 120.0
    _log: Any = field(default=None, repr=False)

    @property
    def url(self) -> str:
        if self.http_port is None:
            raise RuntimeError("this test server runs without HTTP")
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def pid(self) -> int:
        return self.proc.pid

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def terminate(self, timeout_s: float = 60.0) -> int:
        """SIGTERM (graceful drain) and wait; returns the exit status."""
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
        return self.wait(timeout_s)

    def kill(self) -> int:
        """SIGKILL and wait."""
        if self.alive():
            self.proc.kill()
        return self.wait(10.0)

    def wait(self, timeout_s: float = 60.0) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
            raise RuntimeError(f"the test server did not exit within {timeout_s:g} s; log:\n{self.log()[-3000:]}") from None
        finally:
            if self.proc.poll() is not None and self._log is not None:
                self._log.close()

    def restart(self) -> TestServer:
        """Start the same command again (same ports and server id) after this one has exited."""
        if self.alive():
            raise RuntimeError("stop the server before restarting it")
        return _launch(self.args, self.env, self.http_port, self.zenoh_endpoint, self.server_id,
                       self.ready_timeout_s, self.log_path.with_suffix(f".{int(time.time() * 1000)}.log"))

    def __enter__(self) -> TestServer:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.alive():
            try:
                self.terminate(30.0)
            except RuntimeError:
                pass


def start_test_server(model_dir: str | os.PathLike[str], http_port: int | None = None,
                      zenoh_endpoint: str | None = None, *, zenoh_mode: Literal["router", "client"] = "router",
                      server_id: str = "test-server", device: str = "cpu",
                      extra_args: Sequence[str] = (), env: Mapping[str, str] | None = None,
                      threads: int | None = 1, ready_timeout_s: float = 120.0,
                      log_dir: str | os.PathLike[str] | None = None) -> TestServer:
    """Start ``occdiff serve`` on loopback in a subprocess and wait until it is ready.

    ``http_port`` / ``zenoh_endpoint`` None turn that front-end off (at least one is needed). ``env``
    adds variables (e.g. ``OCCDIFF_API_TOKEN``); ``extra_args`` adds flags (e.g. ``--max-queue-samples 4``).
    Raises RuntimeError with the server's log when it exits or is not ready within ``ready_timeout_s``.
    """
    if http_port is None and zenoh_endpoint is None:
        raise ValueError("start_test_server needs http_port or zenoh_endpoint")
    args = [sys.executable, "-m", "occdiff", "serve", "--model", str(model_dir), "--device", device,
            "--server-id", server_id,
            "--http", f"127.0.0.1:{http_port}" if http_port is not None else "off",
            "--zenoh", zenoh_endpoint or "off", "--zenoh-mode", zenoh_mode]
    if threads is not None:
        args += ["--threads", str(threads)]
    args += list(extra_args)
    full_env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1", **(env or {})}
    folder = Path(log_dir) if log_dir is not None else Path(tempfile.mkdtemp(prefix="occdiff-serve-"))
    return _launch(args, full_env, http_port, zenoh_endpoint, server_id, ready_timeout_s, folder / "serve.log")


def _launch(args: list[str], env: dict[str, str], http_port: int | None, zenoh_endpoint: str | None,
            server_id: str, ready_timeout_s: float, log_path: Path) -> TestServer:
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "wb")  # noqa: SIM115  # kept open for the child's lifetime
    proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=os.getcwd())
    srv = TestServer(proc=proc, args=args, env=env, log_path=log_path, http_port=http_port,
                     zenoh_endpoint=zenoh_endpoint, server_id=server_id, ready_timeout_s=ready_timeout_s, _log=log)
    deadline = time.monotonic() + ready_timeout_s
    while True:
        if proc.poll() is not None:
            log.close()  # the child is gone: nothing writes to it any more
            raise RuntimeError(f"occdiff serve exited with status {proc.returncode} before it was ready; "
                               f"log:\n{srv.log()[-4000:]}")
        if READY_LINE in srv.log() and (http_port is None or _ready(srv.url)):
            return srv
        if time.monotonic() > deadline:
            srv.kill()
            raise RuntimeError(f"occdiff serve was not ready within {ready_timeout_s:g} s; log:\n{srv.log()[-4000:]}")
        time.sleep(0.05)


def _ready(url: str) -> bool:
    try:
        with urllib.request.urlopen(url + "/readyz", timeout=2) as resp:
            return bool(resp.status == 200)
    except (urllib.error.URLError, OSError):
        return False
