"""``occdiff serve`` inside this process, for the demo, the paper's experiments and tests."""

from __future__ import annotations

import threading
from pathlib import Path

__all__ = ["InProcessServer"]


class InProcessServer:
    """``occdiff serve`` in a thread of this process: engine, batcher, HTTP (uvicorn) and a
    Zenoh router-mode session, on 127.0.0.1 at free ports.

    Use as a context manager; :attr:`http_url` and :attr:`zenoh_endpoint` say where it listens.
    """

    def __init__(self, model_dir: Path, *, threads: int | None = 1, max_batch_samples: int = 8,
                 max_queue_samples: int = 64, server_id: str = "demo-server", log_level: str = "warning") -> None:
        from occdiff.server.engine import Engine
        from occdiff.server.settings import Settings
        from occdiff.testing.process import free_port

        self.engine = Engine.from_dir(model_dir, device="cpu", threads=threads, max_batch_samples=max_batch_samples)
        self.settings = Settings(model=model_dir, device="cpu", http=("127.0.0.1", free_port()),
                                 zenoh=f"tcp/127.0.0.1:{free_port()}", zenoh_mode="router", server_id=server_id,
                                 max_batch_samples=max_batch_samples, max_queue_samples=max_queue_samples,
                                 # one robot sends a round of cubes at once: gather them into one batch
                                 early_start=False, max_wait_ms=50.0,
                                 drain_timeout_s=10.0, threads=threads, log_level=log_level)
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None

    @property
    def http_url(self) -> str:
        url = self.settings.http_url
        assert url is not None
        return str(url)

    @property
    def zenoh_endpoint(self) -> str:
        assert self.settings.zenoh is not None
        return str(self.settings.zenoh)

    def start(self, timeout_s: float = 120.0) -> InProcessServer:
        from occdiff.server.serve import serve
        from occdiff.shared.errors import TransportError

        def main() -> None:
            try:
                serve(self.engine, self.settings, stop=self._stop, on_ready=lambda _w: self._ready.set())
            except BaseException as exc:  # handed to the main thread
                self._error = exc
                self._ready.set()

        self._thread = threading.Thread(target=main, name="occdiff-demo-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise TransportError(f"the in-process server was not ready within {timeout_s:g} s")
        if self._error is not None:
            raise self._error
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.settings.drain_timeout_s + 15)

    def __enter__(self) -> InProcessServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
