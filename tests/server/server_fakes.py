"""A fake engine for unit tests of the batcher and the front-ends (the real one is tested elsewhere too)."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence

import numpy as np

from occdiff.server.jobs import Job
from occdiff.shared.cube import CubeGeometry

__all__ = ["FakeEngine", "ProbabilityFakeEngine", "SMALL_GEOMETRY", "make_job", "make_request", "make_stack"]

SMALL_GEOMETRY = CubeGeometry(shape=(3, 4, 4), voxel_size=0.1, z_below=0.1)


class FakeEngine:
    """Records every batch; sample ``i`` of a job is its observed occupied voxels plus voxel ``i`` (flat).

    ``hold()`` makes the next batches wait until ``release()``; ``started`` is set when a batch begins.
    """

    def __init__(self, geometry: CubeGeometry = SMALL_GEOMETRY, *, compute_s: float = 0.0,
                 fail_with: Exception | None = None) -> None:
        self.model_id = "fake-model"
        self.geometry = geometry
        self.default_steps = 30
        self.max_steps = 100
        self.samplers = ("ddpm", "ddim", "dpmsolver")
        self.max_batch_samples = 16
        self.compute_s = compute_s
        self.fail_with = fail_with
        self.batches: list[list[Job]] = []
        self.started = threading.Event()
        self._gate = threading.Event()
        self._gate.set()
        self.warmed = False

    def hold(self) -> None:
        self._gate.clear()

    def release(self) -> None:
        self._gate.set()

    def warmup(self) -> None:
        self.warmed = True

    def run(self, jobs: Sequence[Job]) -> list[np.ndarray]:
        self.batches.append(list(jobs))
        self.started.set()
        if not self._gate.wait(5):
            raise RuntimeError("fake engine held for 5 s")
        if self.compute_s:
            time.sleep(self.compute_s)
        if self.fail_with is not None:
            raise self.fail_with
        out = []
        for job in jobs:
            samples = np.repeat(job.occupied[None], job.n_samples, axis=0).copy()
            flat = samples.reshape(job.n_samples, -1)
            for i in range(job.n_samples):
                flat[i, i % flat.shape[1]] = True
            out.append(samples)
        return out


class ProbabilityFakeEngine(FakeEngine):
    """A :class:`FakeEngine` that also answers a probability cube: a job's sample frequency."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.probability_batches: list[list[Job]] = []

    def run_with_probability(self, jobs: Sequence[Job]) -> list[tuple[np.ndarray, np.ndarray | None]]:
        self.probability_batches.append(list(jobs))
        out = self.run(jobs)
        return [(m, m.mean(axis=0, dtype=np.float32) if j.probability else None) for j, m in zip(jobs, out, strict=True)]


def make_job(marker: int = 0, *, n_samples: int = 1, steps: int = 30, sampler: str = "ddpm",
             geometry: CubeGeometry = SMALL_GEOMETRY, probability: bool = False) -> Job:
    """A job whose observed occupied voxels spell ``marker`` in binary (so results identify their job)."""
    occ = np.zeros(geometry.shape, dtype=bool)
    flat = occ.reshape(-1)
    for bit in range(min(flat.size, 40)):
        flat[bit] = bool((marker >> bit) & 1)
    return Job(occupied=occ, free=np.zeros(geometry.shape, dtype=bool), n_samples=n_samples, steps=steps,
               sampler=sampler, seed=marker, probability=probability)


def make_request(request_id: str = "req-1", robot_id: str = "robot-1", *, geometry: CubeGeometry = SMALL_GEOMETRY,
                 seed_voxels: int = 3, **kw):
    """A valid PredictRequest of ``geometry`` with a few observed occupied and free voxels."""
    from occdiff.shared.cube import FREE, OCCUPIED
    from occdiff.shared.protocol import PredictRequest

    cube = np.zeros(geometry.shape, dtype=np.uint8)
    flat = cube.reshape(-1)
    flat[:seed_voxels] = OCCUPIED
    flat[seed_voxels:2 * seed_voxels] = FREE
    return PredictRequest.from_cube(cube, request_id=request_id, robot_id=robot_id, geometry=geometry,
                                    origin=(1, 2, 3), **kw)


def make_stack(engine: FakeEngine | None = None, *, max_batch_samples: int = 4, max_wait_s: float = 0.0,
               max_queue_samples: int = 16, ready: bool = True):
    """(engine, batcher, service) wired like ``occdiff serve`` wires them, with the batcher started."""
    from occdiff.server.batcher import Batcher, BatchPolicy
    from occdiff.server.metrics import ServerMetrics
    from occdiff.server.service import PredictionService

    engine = engine or FakeEngine()
    metrics = ServerMetrics()
    batcher = Batcher(engine, BatchPolicy(max_batch_samples=max_batch_samples, max_wait_s=max_wait_s,
                                          max_queue_samples=max_queue_samples), observer=metrics).start()
    service = PredictionService(engine, batcher, metrics=metrics, server_id="test-server")
    if ready:
        service.mark_ready()
    return engine, batcher, service
