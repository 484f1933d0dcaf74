"""The predictor an exploration run asks: none (sensor only), the shipped or a given model served in this
process, or any running server by URL (HTTP) or Zenoh endpoint."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from occdiff.client.robot_cli import add_pmm_probability_argument
from occdiff.shared.errors import ConfigError

__all__ = ["SERVER_HELP", "add_run_arguments", "predictor"]

SERVER_HELP = ("none (sensor only), inprocess (serve --model in this process; default the shipped "
               "models/occdiff-cpu), an HTTP URL (http://HOST:PORT) or a Zenoh endpoint (tcp/HOST:PORT)")


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of one exploration run that ``occdiff explore`` and ``occdiff eval explore`` share: the
    in-process server, the seed, the budget and stop, the LiDAR and the prediction rounds."""
    parser.add_argument("--model", type=Path, default=None, help="model dir for --server inprocess")
    parser.add_argument("--threads", type=int, default=1, help="CPU threads of an in-process server")
    parser.add_argument("--seed", type=int, default=0, help="run seed (LiDAR noise, frontier sampling, diffusion)")
    parser.add_argument("--budget", type=float, default=200.0, help="path-length budget of a run, metres")
    parser.add_argument("--coverage-target", type=float, default=0.9, help="stop a run at this coverage")
    parser.add_argument("--columns", type=int, default=256, help="LiDAR columns per revolution (64 beams)")
    parser.add_argument("--predict-every", type=int, default=8, help="poses between prediction rounds")
    parser.add_argument("--samples", type=int, default=None,
                        help="samples per RC / FC cube (default: the robot's, as occdiff robot)")
    add_pmm_probability_argument(parser)  # as occdiff robot
    parser.add_argument("--block-agreement", type=float, default=None, metavar="SHARE",
                        help="a predicted wall blocks gain rays and frontiers where at least this share of a "
                             "cube's samples call a voxel occupied (default: where the merged map's PMM "
                             "belief is above its threshold)")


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
