"""What the batcher hands the engine: one :class:`Job` per request, the engine interface, and
:func:`run_isolated`, how a batch runs so that one job the engine cannot run fails only itself.

Kept free of torch so the batcher and the front-ends can be tested with a fake engine.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import CubeGeometry

__all__ = ["EngineProtocol", "IsolatedRun", "Job", "run_isolated"]

log = logging.getLogger(__name__)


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


@dataclass(frozen=True)
class IsolatedRun:
    """What :func:`run_isolated` got: per job, its ``(n_samples, z, x, y)`` result or the exception the
    engine raised on that job alone; ``split``: the batch failed as a whole and its jobs ran one by one
    (so the time it took is not one batch's)."""

    outputs: list[npt.NDArray[np.bool_] | Exception]
    split: bool


def run_isolated(engine: EngineProtocol, jobs: Sequence[Job]) -> IsolatedRun:
    """Run ``jobs`` as one batch; if the engine raises on a batch of several jobs, run each job alone.

    A batch fails as a whole whichever job caused it (a job the engine cannot run, a batch too big for
    the device's memory), so a failed batch is retried job by job: the companions of a bad job get their
    answers, and only a job that still raises alone fails, with its own exception. A single job's
    exception propagates as it is. Results are the same either way: a job's samples depend only on
    its own masks and seed (:class:`Job`).
    """
    try:
        return IsolatedRun(list(engine.run(jobs)), split=False)
    except Exception as exc:
        if len(jobs) < 2:
            raise
        log.warning("engine failed on a batch of %d jobs (%s: %s); running them one by one",
                    len(jobs), type(exc).__name__, exc)
    outputs: list[npt.NDArray[np.bool_] | Exception] = []
    for i, job in enumerate(jobs):
        try:
            (out,) = engine.run([job])
            outputs.append(out)
        except Exception as exc:
            log.exception("engine failed on job %d of %d, run alone", i + 1, len(jobs))
            outputs.append(exc)
    return IsolatedRun(outputs, split=True)
