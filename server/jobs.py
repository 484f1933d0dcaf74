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
    on what else shared its batch. ``probability``: also return the per-voxel probability of occupancy
    (:meth:`EngineProtocol.run_with_probability`).
    """

    occupied: npt.NDArray[np.bool_]
    free: npt.NDArray[np.bool_]
    n_samples: int
    steps: int
    sampler: str
    seed: int
    probability: bool = False


Probability = npt.NDArray[np.float32]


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

    def run_with_probability(self, jobs: Sequence[Job]) -> list[tuple[npt.NDArray[np.bool_], Probability | None]]:
        """As :meth:`run`, and per job also its probability of occupancy ``(z, x, y)`` float32 in [0, 1]
        (observed voxels exactly 0 or 1) where ``job.probability`` is set, None elsewhere. Called only for
        a batch with such a job; an engine without it serves no probability (the service says so in its
        model description and refuses such requests)."""
        ...

    def warmup(self) -> None: ...


@dataclass(frozen=True)
class IsolatedRun:
    """What :func:`run_isolated` got: per job, its ``(n_samples, z, x, y)`` result or the exception the
    engine raised on that job alone; ``split``: the batch failed as a whole and its jobs ran one by one
    (so the time it took is not one batch's)."""

    outputs: list[npt.NDArray[np.bool_] | Exception]
    split: bool
    probability: list[Probability | None] | None = None  # per job, when some job asked for it


def _run(engine: EngineProtocol, jobs: Sequence[Job]) -> tuple[list[npt.NDArray[np.bool_]], list[Probability | None]]:
    if any(j.probability for j in jobs):
        pairs = engine.run_with_probability(jobs)
        return [m for m, _ in pairs], [p for _, p in pairs]
    return list(engine.run(jobs)), [None] * len(jobs)


def run_isolated(engine: EngineProtocol, jobs: Sequence[Job]) -> IsolatedRun:
    """Run ``jobs`` as one batch; if the engine raises on a batch of several jobs, run each job alone.

    A batch fails as a whole whichever job caused it (a job the engine cannot run, a batch too big for
    the device's memory), so a failed batch is retried job by job: the companions of a bad job get their
    answers, and only a job that still raises alone fails, with its own exception. A single job's
    exception propagates as it is. Results are the same either way: a job's samples depend only on
    its own masks and seed (:class:`Job`).
    """
    try:
        outputs, probability = _run(engine, jobs)
        return IsolatedRun(list(outputs), split=False, probability=probability)
    except Exception as exc:
        if len(jobs) < 2:
            raise
        log.warning("engine failed on a batch of %d jobs (%s: %s); running them one by one",
                    len(jobs), type(exc).__name__, exc)
    outputs: list[npt.NDArray[np.bool_] | Exception] = []
    probabilities: list[Probability | None] = []
    for i, job in enumerate(jobs):
        try:
            (out,), (prob,) = _run(engine, [job])
            outputs.append(out)
            probabilities.append(prob)
        except Exception as exc:
            log.exception("engine failed on job %d of %d, run alone", i + 1, len(jobs))
            outputs.append(exc)
            probabilities.append(None)
    return IsolatedRun(outputs, split=True, probability=probabilities)
