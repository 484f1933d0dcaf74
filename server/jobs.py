"""What the batcher hands the engine: one :class:`Job` per request, and the engine interface.

Kept free of torch so the batcher and the front-ends can be tested with a fake engine.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import CubeGeometry

__all__ = ["EngineProtocol", "Job"]


@dataclass(frozen=True, eq=False)
class Job:
    """One request's worth of diffusion work.

    ``occupied`` and ``free`` are the observed masks, ``geometry.shape`` bool arrays ``[z, x, y]``.
    The ``n_samples`` samples of a job use seeds derived from ``seed`` only, so a result never depends
    on what else shared its batch.
    """

    occupied: npt.NDArray[np.bool_]
    free: npt.NDArray[np.bool_]
    n_samples: int
    steps: int
    sampler: str
    seed: int


class EngineProtocol(Protocol):
    """What the server needs of an engine (the real one is :class:`occdiff.server.engine.Engine`)."""

    model_id: str
    geometry: CubeGeometry
    default_steps: int
    max_steps: int
    samplers: tuple[str, ...]
    max_batch_samples: int

    def run(self, jobs: Sequence[Job]) -> list[npt.NDArray[np.bool_]]:
        """Run one batch; all jobs share ``steps`` and ``sampler``. Returns, per job, predicted
        occupancy ``(n_samples, z, x, y)`` bool with every observed voxel kept exactly."""
        ...

    def warmup(self) -> None: ...
