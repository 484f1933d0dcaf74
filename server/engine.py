"""The diffusion engine: batched inpainting over many requests, one U-Net call per step for all cubes.

:class:`Engine` implements :class:`occdiff.server.jobs.EngineProtocol`. A batch is a list of
:class:`~occdiff.server.jobs.Job` (all with the same steps and sampler); each job contributes
``n_samples`` rows, each row with its job's masks and its own generator seeded from ``(job.seed,
sample index)``. Rows are cut into chunks of at most ``max_batch_samples`` and each chunk runs as one
batch through :func:`occdiff.model.sampler.sample_inpainting`. Since a row's result depends only on
its masks and seed, how jobs are grouped never changes what they get back.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from occdiff.model.devices import DeviceSettings, Precision, configure_threads, prepare_unet, select_device
from occdiff.model.sampler import inpaint_values, row_generators, sample_inpainting
from occdiff.model.unet import ModelCard, load_model
from occdiff.server.jobs import Job
from occdiff.shared.calibration import CalibrationMap, CardCalibration, is_occupied_only
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import ConflictingVoxels, FieldValueError, GeometryError, ShapeMismatch

if TYPE_CHECKING:
    import torch

__all__ = ["Engine", "row_symmetry"]

BoolArray = npt.NDArray[np.bool_]
FloatArray = npt.NDArray[np.float32]


class Engine:
    """Runs batches of inpainting jobs for one model on one device.

    Args:
        unet: the denoiser (its weights are used in place; see :func:`prepare_unet`).
        card: its model card.
        device: ``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``, ``"cuda:N"``.
        threads: CPU intra-op threads (``None``: torch's default).
        compile: wrap the U-Net in ``torch.compile`` (pays off on CUDA; first batches compile).
        max_batch_samples: most rows per U-Net call; larger batches run as several chunks.
        precision: ``"fp32"`` or ``"bf16"`` (``None``: bf16 autocast on CUDA, float32 on CPU; bf16 on a CPU
            casts a copy of the weights, see :meth:`DeviceSettings.for_device`).
        channels_last: NHWC tensors (``None``: on for CUDA and CPU bf16, off for CPU float32).
        calibrate: pass the probability cube through the card's ``calibration.probability`` map, when
            the card has one, and a cube with no observed free voxel through the card's occupied-only
            map when it has that (:class:`~occdiff.shared.calibration.CardCalibration`; False: the
            network's own estimate, what a calibration is fitted on).
        symmetry: predict sample ``k`` of a job on the observation turned by the ``k``-th symmetry of the
            cube's x-y square (:func:`row_symmetry`: quarter turns about z, then the same mirrored; half
            turns and mirrors when ``nx != ny``) and turn its prediction back. The network was trained on cubes turned and
            mirrored at random, so each turn is an equally valid view and the samples of a job become an
            ensemble over views as well as over noise. A row's result still depends only on its masks, its
            seed and its sample index. ``None``: the card's ``symmetry``.
    """

    def __init__(self, unet: Any, card: ModelCard, *, device: str | torch.device = "auto", threads: int | None = None,
                 compile: bool = False, max_batch_samples: int = 16, precision: Precision | None = None,
                 channels_last: bool | None = None, calibrate: bool = True, symmetry: bool | None = None) -> None:
        if not isinstance(max_batch_samples, int) or max_batch_samples < 1:
            raise FieldValueError(f"max_batch_samples must be a positive int, got {max_batch_samples!r}",
                                  field="max_batch_samples")
        self.device = select_device(device)
        self.threads = configure_threads(threads) if self.device.type == "cpu" else None
        self.settings = DeviceSettings.for_device(self.device, precision=precision, channels_last=channels_last)
        self.card = card
        self.model_id: str = card.model_id
        self.geometry: CubeGeometry = card.cube_geometry
        self.default_steps: int = card.default_steps
        self.max_steps: int = card.max_steps
        self.samplers: tuple[str, ...] = tuple(card.samplers)
        self.max_batch_samples: int = max_batch_samples
        self.compiled = compile
        self.symmetry: bool = card.symmetry if symmetry is None else bool(symmetry)
        self.unet = prepare_unet(unet, self.settings, compile=compile)
        maps = CardCalibration.from_dict(card.calibration) if calibrate else CardCalibration()
        self.calibration: CalibrationMap | None = maps.get("probability")
        self.calibration_occupied_only: CalibrationMap | None = maps.get("probability", occupied_only=True)

    @classmethod
    def from_dir(cls, path: str | Path, **kwargs: Any) -> Engine:
        """An engine for the model directory ``path`` (loaded offline; see :func:`load_model`)."""
        unet, card = load_model(path)
        return cls(unet, card, **kwargs)

    # ------------------------------------------------------------------------------------------ batches

    def _check(self, jobs: Sequence[Job]) -> tuple[int, str]:
        if not jobs:
            raise FieldValueError("a batch needs at least one job", field="jobs")
        steps, sampler = jobs[0].steps, jobs[0].sampler
        for job in jobs:
            if (job.steps, job.sampler) != (steps, sampler):
                raise FieldValueError(f"all jobs of a batch share steps and sampler: ({steps}, {sampler!r}) vs "
                                      f"({job.steps}, {job.sampler!r})", field="steps")
            for name in ("occupied", "free"):
                arr = getattr(job, name)
                if arr.shape != self.geometry.shape:
                    raise ShapeMismatch(f"{name} mask has shape {arr.shape}, the model's cube is "
                                        f"{self.geometry.shape}", field=name)
            if np.any(np.logical_and(job.occupied, job.free)):
                raise ConflictingVoxels("a voxel is marked both occupied and free", field="occupied")
            if not (isinstance(job.n_samples, int) and job.n_samples >= 1):
                raise FieldValueError(f"n_samples must be a positive int, got {job.n_samples!r}", field="n_samples")
        if not (isinstance(steps, int) and 1 <= steps <= self.max_steps):
            raise FieldValueError(f"steps must be in [1, {self.max_steps}], got {steps!r}", field="steps")
        if sampler not in self.samplers:
            raise FieldValueError(f"sampler {sampler!r} is not one of {list(self.samplers)}", field="sampler")
        return steps, sampler

    def run(self, jobs: Sequence[Job], *, on_step: Any = None) -> list[BoolArray]:
        """Run one batch; returns per job ``(n_samples, nz, nx, ny)`` bool predicted occupancy with every
        observed voxel kept exactly. ``on_step(step_index)`` is called after every diffusion step."""
        return self._run(jobs, on_step, probability=False)[0]

    def run_values(self, jobs: Sequence[Job]) -> list[FloatArray]:
        """As :meth:`run` before the card's threshold: per job ``(n_samples, nz, nx, ny)`` float32, each
        sample's final clean cube in the card's value encoding, observed voxels at exactly their
        observations' values. ``values > card.threshold`` is what :meth:`run` returns (what
        ``occdiff eval threshold`` chooses the threshold on)."""
        return self._run(jobs, None, probability=False, values=True)[0]

    def run_with_probability(self, jobs: Sequence[Job], *,
                             on_step: Any = None) -> list[tuple[BoolArray, FloatArray | None]]:
        """As :meth:`run`, and for each job whose ``probability`` is set its per-voxel probability of
        occupancy ``(nz, nx, ny)`` float32 (None for the others).

        The probability is the network's clean-cube estimate at the first denoising step (the highest
        noise level: its mean occupancy given the observations) read in the card's value encoding as
        ``(x0 - free) / (occupied - free)``, clipped to [0, 1] and averaged over the job's samples (for a
        model with a ``"noise"`` block, whose first estimates are draws, that average is their mean), then
        passed through the card's calibration map (:attr:`calibration`, or :attr:`calibration_occupied_only`
        for a job with no observed free voxel) when it has one; observed voxels
        are exactly 0 (free) or 1 (occupied).
        """
        masks, probability = self._run(jobs, on_step, probability=True)
        return list(zip(masks, probability, strict=True))

    def _run(self, jobs: Sequence[Job], on_step: Any, *, probability: bool,
             values: bool = False) -> tuple[list[Any], list[FloatArray | None]]:
        import torch

        steps, sampler = self._check(jobs)
        rows: list[tuple[int, int]] = [(j, k) for j, job in enumerate(jobs) for k in range(job.n_samples)]
        gens = {j: row_generators(job.seed, job.n_samples, self.device) for j, job in enumerate(jobs)}
        occ_jobs = torch.from_numpy(np.stack([np.asarray(job.occupied, dtype=bool) for job in jobs]))
        free_jobs = torch.from_numpy(np.stack([np.asarray(job.free, dtype=bool) for job in jobs]))
        occ_jobs, free_jobs = occ_jobs.to(self.device), free_jobs.to(self.device)
        want = probability and any(job.probability for job in jobs)
        outs: list[torch.Tensor] = []
        first_x0: list[torch.Tensor] = []

        def keep_first(i: int, x0: torch.Tensor) -> None:
            if i == 0:
                first_x0.append(x0)

        for start in range(0, len(rows), self.max_batch_samples):
            chunk = rows[start:start + self.max_batch_samples]
            index = torch.tensor([j for j, _ in chunk], device=self.device)
            occ, free = occ_jobs[index], free_jobs[index]
            turns = [row_symmetry(k, self.geometry) for _, k in chunk] if self.symmetry else []
            if turns:
                occ, free = _turn_rows(occ, turns), _turn_rows(free, turns)
            n_first = len(first_x0)
            pred = (inpaint_values if values else sample_inpainting)(
                self.unet, self.card, occ, free, [gens[j][k] for j, k in chunk],
                steps=steps, sampler=sampler, settings=self.settings, on_step=on_step,
                on_x0=keep_first if want else None)
            if turns:
                pred = _turn_rows(pred, turns, inverse=True)
                first_x0[n_first:] = [_turn_rows(x0, turns, inverse=True) for x0 in first_x0[n_first:]]
            outs.append(pred)
        flat = torch.cat(outs).cpu().numpy()
        result, at = [], 0
        for job in jobs:
            result.append(flat[at:at + job.n_samples])
            at += job.n_samples
        probs: list[FloatArray | None] = [None] * len(jobs)
        if want:
            enc = self.card.value_encoding
            lo, hi = float(enc["free"]), float(enc["occupied"])
            x0 = torch.cat(first_x0)
            at = 0
            for j, job in enumerate(jobs):
                if job.probability:
                    p = ((x0[at:at + job.n_samples].mean(dim=0) - lo) / (hi - lo)).clamp(0.0, 1.0)
                    p_np = p.cpu().numpy().astype(np.float32, copy=False)
                    calibrate = (self.calibration_occupied_only if is_occupied_only(job.free)
                                 else self.calibration)
                    if calibrate is not None:
                        p_np = calibrate(p_np)
                    p_np = np.where(occ_jobs[j].cpu().numpy(), np.float32(1.0),
                                    np.where(free_jobs[j].cpu().numpy(), np.float32(0.0), p_np))
                    probs[j] = p_np.astype(np.float32, copy=False)
                at += job.n_samples
        return result, probs

    def predict_cube(self, observed: npt.ArrayLike, n_samples: int = 1, steps: int | None = None,
                     sampler: str = "ddpm", seed: int = 0, *, progress: bool = False) -> BoolArray:
        """Predict one ternary cube ``[z, x, y]`` (UNKNOWN/FREE/OCCUPIED uint8): ``(n_samples, nz, nx, ny)``
        bool occupancy. ``progress`` shows a progress bar over the diffusion steps."""
        cube = np.asarray(observed)
        if cube.shape != self.geometry.shape:
            raise ShapeMismatch(f"cube has shape {cube.shape}, the model's cube is {self.geometry.shape}",
                                field="observed")
        if not np.isin(cube, (UNKNOWN, FREE, OCCUPIED)).all():
            raise GeometryError("cube values must be 0 (unknown), 1 (free) or 2 (occupied)", field="observed")
        job = Job(occupied=cube == OCCUPIED, free=cube == FREE, n_samples=n_samples,
                  steps=self.default_steps if steps is None else steps, sampler=sampler, seed=seed)
        if not progress:
            return self.run([job])[0]
        from occdiff.shared.progress import progress_bar

        chunks = -(-n_samples // self.max_batch_samples)
        with progress_bar(total=job.steps * chunks, desc="diffusion", unit="step") as bar:
            return self.run([job], on_step=lambda _i: bar.update(1))[0]

    def profile(self, batch_sizes: Sequence[int], *, steps: int = 2) -> list[tuple[int, int, float]]:
        """Time one batch of each size (after :meth:`warmup`): ``[(samples, steps, seconds), ...]``, what the
        batcher's cost model (latency budget) starts from before real batches have been seen."""
        import time

        steps = min(steps, self.max_steps)
        out = []
        for n in batch_sizes:
            t0 = time.perf_counter()
            self.run([self._blank_job(n, steps)])
            out.append((int(n), steps, time.perf_counter() - t0))
        return out

    def _blank_job(self, n_samples: int, steps: int) -> Job:
        """A job on an empty observation (warm-up and timing only)."""
        empty = np.zeros(self.geometry.shape, dtype=bool)
        sampler = "ddpm" if "ddpm" in self.samplers else self.samplers[0]
        return Job(occupied=empty, free=empty, n_samples=n_samples, steps=min(steps, self.max_steps),
                   sampler=sampler, seed=0)

    def warmup(self, *, steps: int = 2, batch_sizes: Sequence[int] | None = None) -> None:
        """Run throwaway batches so first requests pay no kernel selection or compile time.

        ``batch_sizes`` defaults to ``(1, max_batch_samples)``, and with ``compile`` also 2 (the second
        shape is where torch.compile switches to a dynamic batch dimension)."""
        if batch_sizes is None:
            batch_sizes = sorted({1, 2, self.max_batch_samples} if self.compiled else {1, self.max_batch_samples})
        for n in batch_sizes:
            self.run([self._blank_job(n, steps)])


def row_symmetry(index: int, geometry: CubeGeometry) -> tuple[int, bool]:
    """The x-y symmetry that sample ``index`` of a job is predicted under: ``(quarter turns about z, mirror
    in y)``. A square cube (``nx == ny``) has 8: the 4 turns, then the 4 turns mirrored; otherwise the 4
    made of half turns and mirrors. Indices past the group wrap round."""
    _, nx, ny = geometry.shape
    if nx == ny:
        return index % 4, bool(index // 4 % 2)
    return 2 * (index % 2), bool(index // 2 % 2)


def _turn_rows(x: torch.Tensor, turns: Sequence[tuple[int, bool]], *, inverse: bool = False) -> torch.Tensor:
    """Row ``i`` of ``x`` (``(B, nz, nx, ny)``) turned by ``turns[i]`` (``inverse``: turned back)."""
    import torch

    rows = []
    for row, (quarter, mirror) in zip(x, turns, strict=True):
        if inverse:
            row = torch.rot90(row, -quarter, dims=(1, 2))
            rows.append(torch.flip(row, dims=(2,)) if mirror else row)
        else:
            row = torch.flip(row, dims=(2,)) if mirror else row
            rows.append(torch.rot90(row, quarter, dims=(1, 2)))
    return torch.stack(rows)
