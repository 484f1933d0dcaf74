"""Occupancy inpainting: the diffusion loop that keeps every observation (paper, section III-C).

At every step the observed occupied (+1) and observed free (-1) voxels are noised to the current
noise level and pasted into the sample, so observations persist through the diffusion; the returned
cube keeps every observed voxel exactly. Unknown voxels are what the model predicts.

Each row of a batch has its own ``torch.Generator``, from which all of its noise is drawn in a fixed
order (initial noise, then per step the inpainting noise, the input noise of a model that takes a
``"noise"`` block, and, for DDPM, the variance noise). With the
kernel choices of :func:`occdiff.model.devices.prepare_unet`, a row's result depends on its masks
and generator only, never on its batch companions.

The loop makes no host-device synchronisation: the scheduler's bookkeeping runs on host tensors,
noise levels and timesteps are moved to the device once before the loop, and observations are
pasted with ``torch.where`` (no ``.item()``, no boolean-mask indexing).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from occdiff.model.devices import DeviceSettings
from occdiff.model.unet import (
    ModelCard,
    condition_channels,
    denoise,
    make_scheduler,
    model_input,
    prior_skip_term,
    takes_noise,
)
from occdiff.shared.errors import FieldValueError

if TYPE_CHECKING:
    import torch

__all__ = ["inpaint_values", "row_generators", "row_seed", "sample_inpainting"]


def row_seed(seed: int, index: int) -> int:
    """The 64-bit seed of sample ``index`` of a job seeded ``seed`` (well mixed, independent per index)."""
    ss = np.random.SeedSequence([int(seed) & 0xFFFF_FFFF_FFFF_FFFF, int(index)])
    return int(ss.generate_state(1, dtype=np.uint64)[0])


def row_generators(seed: int, n_samples: int, device: torch.device) -> list[torch.Generator]:
    """One generator per sample of a job, on ``device`` (noise is drawn where it is used)."""
    import torch

    gens = []
    for k in range(n_samples):
        g = torch.Generator(device=device)
        g.manual_seed(row_seed(seed, k))
        gens.append(g)
    return gens


def _row_noise(generators: Sequence[torch.Generator], shape: tuple[int, ...], device: torch.device) -> torch.Tensor:
    import torch

    # one draw per row from its own stream: the same numbers whatever the batch
    return torch.cat([torch.randn((1, *shape), generator=g, device=device) for g in generators])


def _x0_estimate(out: torch.Tensor, x_t: torch.Tensor, signal: torch.Tensor, noise: torch.Tensor,
                 prediction_type: str) -> torch.Tensor:
    """The clean-sample estimate from the model's output ``out`` at ``x_t = signal x0 + noise eps``."""
    if prediction_type == "sample":
        return out
    if prediction_type == "epsilon":
        return (x_t - noise * out) / signal
    return signal * x_t - noise * out  # v_prediction: v = signal eps - noise x0


def sample_inpainting(unet: Callable[..., Any], card: ModelCard, occupied: torch.Tensor, free: torch.Tensor,
                      generators: Sequence[torch.Generator], **options: Any) -> torch.Tensor:
    """Predict occupancy for a batch of cubes by inpainting diffusion: :func:`inpaint_values` (the same
    arguments; ``options`` are its keyword-only ones) thresholded at the card's ``threshold``.

    Returns:
        ``(B, nz, nx, ny)`` bool predicted occupancy on the device; observed voxels are exactly the
        observations (occupied stays occupied, free stays free).
    """
    import torch

    x = inpaint_values(unet, card, occupied, free, generators, **options)
    return torch.where(occupied | free, occupied, x > float(card.threshold))


def inpaint_values(
    unet: Callable[..., Any],
    card: ModelCard,
    occupied: torch.Tensor,
    free: torch.Tensor,
    generators: Sequence[torch.Generator],
    *,
    steps: int,
    sampler: str = "ddpm",
    settings: DeviceSettings | None = None,
    on_step: Callable[[int], None] | None = None,
    on_x0: Callable[[int, torch.Tensor], None] | None = None,
) -> torch.Tensor:
    """The inpainting diffusion loop: the final clean sample of each cube, before the threshold.

    Args:
        unet: the denoiser (a prepared :class:`~diffusers.UNet2DModel`, or anything called as
            ``unet(x, t).sample``).
        card: the model card (prediction type, model type, noise schedule, value encoding, threshold).
        occupied, free: observed masks, ``(B, nz, nx, ny)`` bool on the device, never both true.
        generators: ``B`` generators on the device, one per row.
        steps: inference steps (``1 <= steps <= card.max_steps``).
        sampler: ``"ddpm"``, ``"ddim"`` or ``"dpmsolver"``.
        settings: autocast / memory format (default: plain, on ``occupied.device``).
        on_step: called with the step index after every step (progress bars).
        on_x0: called after every step with the step index and the network's estimate of the clean
            cube at that step, ``(B, nz, nx, ny)`` float32 in the card's value encoding, observed voxels
            pasted in (what the scheduler derives ``pred_original_sample`` from, before any clipping).
            At the first step (the highest noise level) it is the network's mean occupancy given the
            observations. Not computed unless given.

    Returns:
        ``(B, nz, nx, ny)`` float32 on the device in the card's value encoding; observed voxels are exactly
        the observations' values. Validation during training chooses the card's threshold on these.
    """
    import torch

    if occupied.shape != free.shape or occupied.dim() != 4:
        raise FieldValueError(f"occupied {tuple(occupied.shape)} and free {tuple(free.shape)} must both be "
                              "(B, nz, nx, ny)", field="occupied")
    n_rows = occupied.shape[0]
    if len(generators) != n_rows:
        raise FieldValueError(f"{len(generators)} generators for {n_rows} rows", field="seed")
    if not (isinstance(steps, int) and 1 <= steps <= card.max_steps):
        raise FieldValueError(f"steps must be in [1, {card.max_steps}], got {steps!r}", field="steps")
    device = occupied.device
    settings = settings or DeviceSettings(device=device)
    fmt = torch.channels_last if settings.channels_last else torch.contiguous_format
    model_dtype = settings.dtype or torch.float32
    shape = tuple(occupied.shape[1:])

    scheduler = make_scheduler(sampler, card)  # fresh per batch: set_timesteps mutates it
    with warnings.catch_warnings():
        # DPMSolverMultistepScheduler calls np.array() on a tensor (a numpy-2 DeprecationWarning); harmless
        warnings.filterwarnings("ignore", message=r".*__array__ implementation", category=DeprecationWarning)
        scheduler.set_timesteps(steps, device="cpu")  # host bookkeeping: no device sync inside step()
    if hasattr(scheduler, "set_begin_index"):
        scheduler.set_begin_index(0)  # else the multistep solver finds its first step with nonzero().item()
    timesteps_host = scheduler.timesteps
    # Noise level of each step's sample, x_t = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps: the forward process
    # that add_noise applies, computed up front because the multistep schedulers' add_noise looks step
    # indices up with nonzero()/.item().
    abar = scheduler.alphas_cumprod.to(torch.float64)[timesteps_host.long()]
    level_signal = abar.sqrt().to(device=device, dtype=torch.float32)
    level_noise = (1.0 - abar).sqrt().to(device=device, dtype=torch.float32)
    timesteps_dev = timesteps_host.to(device)

    enc = card.value_encoding
    observed = occupied | free
    clean_observed = torch.where(occupied, float(enc["occupied"]), float(enc["free"]))
    occ_f, free_f = occupied.to(torch.float32), free.to(torch.float32)
    # the condition blocks depend on the masks only (a geometric prior costs ms per cube): once per batch
    cond = condition_channels(occupied, free, card.model_type, card.condition)
    skip = prior_skip_term(cond, card.model_type, card.condition, card.prior_skip)
    generator_input = takes_noise(card.model_type, card.condition)
    step_kwargs: dict[str, Any] = {"generator": list(generators)} if sampler == "ddpm" else {}
    autocast = (torch.autocast(device_type=device.type, dtype=settings.autocast_dtype)
                if settings.autocast_dtype is not None else contextlib.nullcontext())

    x = _row_noise(generators, shape, device) * float(scheduler.init_noise_sigma)
    with torch.inference_mode():
        for i, t in enumerate(timesteps_host):
            noise = _row_noise(generators, shape, device)
            x = torch.where(observed, level_signal[i] * clean_observed + level_noise[i] * noise, x)
            z = _row_noise(generators, shape, device) if generator_input else None
            inp = model_input(scheduler.scale_model_input(x, t), occ_f, free_f, card.model_type, cond=cond, noise=z)
            with autocast:
                out = denoise(unet, inp.to(dtype=model_dtype).contiguous(memory_format=fmt), timesteps_dev[i], skip)
            if on_x0 is not None:
                on_x0(i, torch.where(observed, clean_observed, _x0_estimate(out, x, level_signal[i], level_noise[i],
                                                                            card.prediction_type)))
            x = scheduler.step(out, t, x, return_dict=False, **step_kwargs)[0]
            if on_step is not None:
                on_step(i)
        return torch.where(observed, clean_observed, x.float())
