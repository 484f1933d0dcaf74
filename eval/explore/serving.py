"""The predictor an exploration run asks: none (sensor only), the shipped or a given model served in this
process, or any running server by URL (HTTP) or Zenoh endpoint."""

from __future__ import annotations

import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from occdiff.shared.errors import ConfigError

__all__ = ["SERVER_HELP", "predictor"]

SERVER_HELP = ("none (sensor only), inprocess (serve --model in this process; default the shipped "
               "models/occdiff-cpu), an HTTP URL (http://HOST:PORT) or a Zenoh endpoint (tcp/HOST:PORT)")


@contextmanager
def predictor(server: str, *, model: Path | None = None, threads: int = 1,
              robot_id: str = "explore") -> Iterator[tuple[Any, dict[str, Any]]]:
    """``(client or None, description)`` for ``server`` (see :data:`SERVER_HELP`); closes what it opened."""
    from occdiff.client.transports import ClientConfig, PredictionClient

    if server == "none":
        yield None, {"server": "none"}
        return
    if server == "inprocess":
        import torch

        from occdiff.model.unet import default_model_dir
        from occdiff.testing import InProcessServer

        model_dir = model if model is not None else default_model_dir()
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        torch.use_deterministic_algorithms(True)
        torch.set_num_threads(threads)
        sys.setswitchinterval(0.0005)  # the engine thread must not starve the loop's network threads
        with InProcessServer(model_dir, threads=threads, max_batch_samples=16, max_queue_samples=256,
                             server_id="explore-eval") as srv:
            ccfg = ClientConfig(robot_id=robot_id, http=(srv.http_url,), deadline_s=600.0, max_attempts=2)
            with PredictionClient(ccfg) as client:
                card = srv.engine.card
                shown = os.path.relpath(model_dir) if Path(model_dir).resolve().is_relative_to(Path.cwd()) else model_dir
                yield client, {"server": "inprocess", "model": str(shown), "model_id": card.model_id,
                               "default_steps": card.default_steps, "threads": threads}
        return
    if server.startswith(("http://", "https://")):
        ccfg = ClientConfig(robot_id=robot_id, http=(server,), deadline_s=600.0, max_attempts=2)
    elif server.startswith(("tcp/", "tls/")):
        ccfg = ClientConfig(robot_id=robot_id, zenoh=(server,), deadline_s=600.0, max_attempts=2)
    else:
        raise ConfigError(f"--server must be {SERVER_HELP}; got {server!r}", field="server")
    with PredictionClient(ccfg) as client:
        yield client, {"server": server}
