"""``occdiff train``: train the occupancy diffusion U-Net on a dataset of cubes.

The paper's recipe is the default (section IV): DDPM with 1,000 noise steps, noise (epsilon)
prediction, AdamW, a cosine learning-rate schedule after a 500-step linear warm-up from 1e-6 to
1e-4, batch 32. Everything is a flag, because on a CPU that recipe fills unknown space with noise
(docs/training.md, "Earlier model-type comparison"); v- or sample-prediction, the ``conditioned`` model type and a
loss that weighs the unobserved part are the levers.

One step: draw a batch of training cubes, rotate/flip them in x-y, optionally hide part of each
observation, encode ground truth as occupied +1 / free -1, noise it to a random timestep, and
regress the U-Net output on the prediction target with a per-voxel weighted squared error.

Keeps an EMA copy of the weights (what ships), writes a resumable checkpoint (model, EMA,
optimizer, RNG states, history) every few minutes, and on every checkpoint a model dir with the
EMA weights (fp16 safetensors + ``occdiff_model.json``) and ``loss_curve.png``. Optionally scores
validation cubes with inpainting every N steps: the learning curve on the card.

Runs on CUDA when present (bf16 autocast); on a CPU set ``--threads``.
"""

from __future__ import annotations

import argparse
import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["ENERGY_DISTANCES", "LOSSES", "PREDICTION_TYPES", "TrainConfig", "add_arguments", "config_from_args", "energy_score", "lr_at",
           "prior_identity_init", "run", "train", "training_ranges", "widen_for_noise"]

PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")
LOSSES = ("mse", "clipped", "hinge", "energy")
ENERGY_DISTANCES = ("rms", "voxel", "patch")
_ENERGY_KINDS = {"rms": "energy score of two generator draws per cube (weighted RMS distance)",
                 "voxel": "energy score of two generator draws per voxel (the CRPS), weighted mean over the cube",
                 "patch": "energy score of two generator draws per cubic patch (weighted RMS distance), patches "
                          "weighted by their share of the cube's weight"}
NUM_TRAIN_TIMESTEPS = 1000
ENERGY_PATCH = 8  # the default side, in voxels, of --energy-distance patch
# --repulsion must stay below sqrt(2): for Gaussian draws the best spread is L / sqrt(2 - L^2) times the truth's
REPULSION_MAX = math.sqrt(2.0)


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs; built once by :func:`config_from_args` (or by hand).

    Learning rate: linear warm-up from ``lr_start`` to ``lr`` over ``warmup_steps``, then cosine
    decay to ``lr_min`` at ``steps``. ``observed_weight`` is the loss weight of observed voxels
    (unobserved ones weigh 1). ``hide_prob``: chance per cube of forgetting its observation
    beyond a random plane. ``checkpoint`` defaults to ``runs/<out name>/checkpoint.pt``.
    ``condition``: a conditioned model's input blocks (``occdiff.model.unet.CONDITIONS``; None: the
    two observed masks). ``crop``: train on random ``crop x crop`` windows in x-y of each cube (the U-Net
    is convolutional; a 32 crop costs a quarter of a full cube), the condition computed on the whole
    cube first. ``timestep_spacing``: the card's inference spacing ("trailing" starts at t = 999, so
    even one step sees pure noise).
    ``extra_data``: more dataset dirs whose train splits join ``data``'s (validation uses ``data``).
    ``t_min``: training timesteps are drawn from ``[t_min, 1000)``; a model sampled with one or two
    trailing DDIM steps only ever sees t = 999 (and 499), so its capacity need not go to small t.
    ``prior_skip``: the card's :attr:`~occdiff.model.unet.ModelCard.prior_skip`; a fresh model then starts
    with a zeroed output convolution, i.e. exactly at its prior skip term.
    ``precision``: ``bf16`` trains under bf16 autocast on the CPU too (its speed-up on a CPU: docs/training.md);
    CUDA always uses bf16 autocast.
    """

    data: Path
    out: Path
    extra_data: tuple[Path, ...] = ()
    preset: str = "cpu"
    model_type: str = "unconditional"
    prediction_type: str = "epsilon"
    layers_per_block: int | None = None
    condition: tuple[str, ...] | None = None
    beta_schedule: str = "linear"
    timestep_spacing: str = "leading"
    crop: int | None = None
    init: str = "default"
    loss: str = "mse"  # mse | clipped (squared hinge) | hinge | energy
    repulsion: float = 1.0  # energy loss: weight of the draws' distance to each other (1: the energy score)
    energy_distance: str = "rms"  # energy loss: rms (one score per cube) | voxel (per voxel) | patch (per patch)
    energy_patch: int = ENERGY_PATCH  # energy_distance "patch": the patches' side in voxels
    steps: int = 2000
    batch_size: int = 32
    lr: float = 1e-4
    lr_start: float = 1e-6
    lr_min: float = 0.0
    warmup_steps: int = 500
    weight_decay: float = 1e-2
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    observed_weight: float = 1.0
    t_min: int = 0
    prior_skip: float = 0.0
    precision: str = "fp32"
    hide_prob: float = 0.0
    kinds: tuple[str, ...] | None = None
    limit: int | None = None
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    checkpoint: Path | None = None
    checkpoint_every_s: float = 300.0
    resume: bool = False
    init_from: Path | None = None
    eval_every: int = 0
    eval_cubes: int = 16
    eval_steps: int = 10
    eval_sampler: str = "ddim"
    default_steps: int = 30
    max_minutes: float | None = None
    model_id: str | None = None
    command: str = ""

    def __post_init__(self) -> None:
        from occdiff.shared.errors import FieldValueError

        def bad(field: str, why: str) -> FieldValueError:
            return FieldValueError(f"{field}: {why}", field=field)

        if self.prediction_type not in PREDICTION_TYPES:
            raise bad("prediction_type", f"must be one of {PREDICTION_TYPES}, got {self.prediction_type!r}")
        for name in ("steps", "batch_size", "eval_cubes", "eval_steps", "default_steps"):
            if getattr(self, name) < 1:
                raise bad(name, f"must be >= 1, got {getattr(self, name)}")
        if self.warmup_steps < 0 or self.eval_every < 0:
            raise bad("warmup_steps", "warmup_steps and eval_every must be >= 0")
        for name in ("lr", "lr_start"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise bad(name, f"must be a positive number, got {v}")
        if not (0.0 <= self.ema_decay < 1.0):
            raise bad("ema_decay", f"must lie in [0, 1), got {self.ema_decay}")
        if not (0.0 <= self.hide_prob <= 1.0):
            raise bad("hide_prob", f"must lie in [0, 1], got {self.hide_prob}")
        if not (self.observed_weight >= 0.0):
            raise bad("observed_weight", f"must be >= 0, got {self.observed_weight}")
        if not (0 <= self.t_min < NUM_TRAIN_TIMESTEPS):
            raise bad("t_min", f"must lie in [0, {NUM_TRAIN_TIMESTEPS}), got {self.t_min}")
        if not (math.isfinite(self.prior_skip) and self.prior_skip >= 0):
            raise bad("prior_skip", f"must be a finite number >= 0, got {self.prior_skip}")
        if self.prior_skip and (self.prediction_type != "sample" or "geometric_prior" not in (self.condition or ())):
            raise bad("prior_skip", "needs --prediction-type sample and a geometric_prior --condition block")
        if self.eval_sampler not in ("ddim", "ddpm"):
            raise bad("eval_sampler", f"must be ddim or ddpm, got {self.eval_sampler!r}")
        if self.precision not in ("fp32", "bf16"):
            raise bad("precision", f"must be fp32 or bf16, got {self.precision!r}")
        if self.crop is not None and not (8 <= self.crop and self.crop % 8 == 0):
            raise bad("crop", f"must be a multiple of 8, got {self.crop}")
        if self.timestep_spacing not in ("leading", "trailing", "linspace"):
            raise bad("timestep_spacing", f"must be leading, trailing or linspace, got {self.timestep_spacing!r}")
        if self.loss not in LOSSES:
            raise bad("loss", f"must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if self.loss != "mse" and self.prediction_type != "sample":
            raise bad("loss", f"the {self.loss} loss is for --prediction-type sample (targets are exactly +-1)")
        if (self.loss == "energy") != ("noise" in (self.condition or ())):
            raise bad("loss", "--loss energy trains a generator: it needs a last 'noise' --condition block, and "
                              "a 'noise' block needs --loss energy")
        if not (math.isfinite(self.repulsion) and 0.0 <= self.repulsion < REPULSION_MAX):
            raise bad("repulsion", f"must lie in [0, sqrt(2)) (at sqrt(2) and above the score has no least spread), "
                                   f"got {self.repulsion}")
        if self.repulsion != 1.0 and self.loss != "energy":
            raise bad("repulsion", "weighs a term of --loss energy; other losses have none")
        if self.energy_distance not in ENERGY_DISTANCES:
            raise bad("energy_distance", f"must be one of {', '.join(ENERGY_DISTANCES)}, got {self.energy_distance!r}")
        if self.energy_distance != "rms" and self.loss != "energy":
            raise bad("energy_distance", "is the distance of --loss energy; other losses have none")
        if isinstance(self.energy_patch, bool) or not isinstance(self.energy_patch, int) or self.energy_patch < 1:
            raise bad("energy_patch", f"must be a whole number of voxels >= 1, got {self.energy_patch!r}")
        if self.energy_patch != ENERGY_PATCH and self.energy_distance != "patch":
            raise bad("energy_patch", "is the patch side of --energy-distance patch; other distances have none")
        if self.init not in ("default", "prior-identity"):
            raise bad("init", f"must be default or prior-identity, got {self.init!r}")
        if self.resume and self.init_from is not None:
            raise bad("init_from", "give either --resume (a checkpoint) or --init-from (a model dir), not both")

    @property
    def checkpoint_path(self) -> Path:
        return self.checkpoint or Path("runs") / self.out.name / "checkpoint.pt"


def energy_score(first: Any, second: Any, target: Any, weight: Any, repulsion: float = 1.0,
                 distance: str = "rms", patch: int = ENERGY_PATCH) -> Any:
    """The energy score of two draws ``first``, ``second`` of each cube against ``target`` (all ``(B, ...)``),
    with the weighted root-mean-square distance over each cube's voxels: ``(d(first, target) + d(second,
    target)) / 2 - repulsion * d(first, second) / 2``, averaged over the batch. With ``repulsion`` 1 it is a
    strictly proper scoring rule: its expected value is least when the draws come from the target's own
    distribution, so the generator learns to spread where the observation leaves the scene open rather than to
    return the mean. Below 1 the least value lies at a narrower spread, between that and the (weighted spatial)
    median at 0: fewer wild draws, less diversity.

    ``distance="voxel"`` scores every voxel on its own with ``|a - b|`` and takes the weighted mean over the
    cube: the mean of the voxels' continuous ranked probability scores (CRPS, the one-dimensional energy
    score). The cube-wide RMS score is proper for the whole cube but lets single voxels' spread go; the
    per-voxel score is proper for each voxel's own distribution, so it asks every voxel's draws to spread as
    often as that voxel's truth varies.

    ``distance="patch"`` lies between the two: the last three axes are cut into ``patch``-voxel cubes (the
    ends padded with weight 0), each patch gets the RMS score of its own voxels, and the patches' scores are
    summed weighted by their share of the cube's weight. It is proper for each patch's joint distribution, so
    a patch's draws must spread as its truth varies while its voxels still vary together. ``patch=1`` is the
    per-voxel score and a patch as large as the cube the RMS score."""
    total = weight.flatten(1).sum(1).clamp_min(1.0)
    if distance == "patch":
        return _patch_energy_score(first, second, target, weight, repulsion, patch, total)

    def dist(a: Any, b: Any) -> Any:
        if distance == "voxel":
            return (weight * (a - b).abs()).flatten(1).sum(1) / total
        return ((weight * (a - b) ** 2).flatten(1).sum(1) / total + 1e-8).sqrt()

    return (0.5 * (dist(first, target) + dist(second, target)) - 0.5 * repulsion * dist(first, second)).mean()


def _patches(x: Any, side: int) -> Any:
    """``x`` ``(B, ..., Z, X, Y)`` as ``(B, patches, voxels per patch)``: cubes of ``side`` voxels along the
    last three axes, zero-padded at the far ends (the padding must carry weight 0)."""
    import torch.nn.functional as F

    z, h, w = x.shape[-3:]
    x = F.pad(x, (0, -w % side, 0, -h % side, 0, -z % side))
    b = x.shape[0]
    x = x.reshape(b, -1, x.shape[-3] // side, side, x.shape[-2] // side, side, x.shape[-1] // side, side)
    return x.permute(0, 2, 4, 6, 1, 3, 5, 7).reshape(b, -1, x.shape[1] * side ** 3)


def _patch_energy_score(first: Any, second: Any, target: Any, weight: Any, repulsion: float, side: int,
                        total: Any) -> Any:
    w = _patches(weight, side)
    mass = w.sum(-1)  # (B, P)

    def dist(a: Any, b: Any) -> Any:
        return ((w * _patches(a - b, side) ** 2).sum(-1) / mass.clamp_min(1e-12) + 1e-8).sqrt()

    score = 0.5 * (dist(first, target) + dist(second, target)) - 0.5 * repulsion * dist(first, second)
    return ((mass / total[:, None]) * score).sum(1).mean()


def widen_for_noise(state: dict[str, Any], unet: Any, *, scale: float = 0.1, generator: Any = None) -> dict[str, Any]:
    """``state`` (a U-Net state dict without a ``"noise"`` input block) fitted to ``unet``, which has one:
    the first convolution's weights for the new channels start small and random (``scale`` times the spread
    of the existing weights), so the two draws of the energy score differ from the first step on and the
    network starts out computing what ``state`` computed, up to that small term."""
    import torch

    w = state["conv_in.weight"]
    want = unet.conv_in.weight.shape
    extra = want[1] - w.shape[1]
    if extra <= 0 or w.shape[0] != want[0] or w.shape[2:] != want[2:]:
        return state
    new = torch.randn((w.shape[0], extra, *w.shape[2:]), generator=generator) * (scale * float(w.float().std()))
    return dict(state, **{"conv_in.weight": torch.cat([w.float(), new.to(w.device)], dim=1)})


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Learning rate at optimizer step ``step`` (0-based): warm-up, then half a cosine."""
    if step < cfg.warmup_steps:
        return cfg.lr_start + (cfg.lr - cfg.lr_start) * step / cfg.warmup_steps
    span = max(1, cfg.steps - cfg.warmup_steps)
    frac = min(1.0, (step - cfg.warmup_steps) / span)
    return cfg.lr_min + (cfg.lr - cfg.lr_min) * 0.5 * (1.0 + math.cos(math.pi * frac))


def _ema(module: Any, decay: float) -> Any:
    """diffusers' EMA of ``module``'s parameters with its usual warm-up, ``decay_t = min(decay, (1 + t) / (10 +
    t))`` at optimizer step ``t`` (:func:`_ema_step`), so that a short run's EMA is not its initialisation."""
    from diffusers.training_utils import EMAModel

    return EMAModel(module.parameters(), decay=decay)


def _ema_step(ema: Any, module: Any, step: int) -> None:
    """Fold ``module``'s parameters after optimizer step ``step`` (0-based) into ``ema``. The step is set,
    not counted, so a resumed run continues the same decay schedule."""
    ema.optimization_step = step
    ema.step(module.parameters())


def prior_identity_init(unet: Any, nz: int, condition: tuple[str, ...], *, norm_gain: float = 10.0,
                        gain: float = 2.74, bias: float = -1.0) -> None:
    """Set a fresh conditioned U-Net so that its output already follows the geometric prior.

    The x0 estimate of each layer becomes ``gain * silu(norm_gain * norm(prior_z)) + bias``, ``norm`` the
    output GroupNorm's per-sample standardisation: at most -1 where the prior says free and at least +1
    where it says occupied (for layers up to ~99% occupied), whatever the noisy input, so sampling at init
    reproduces the geometric completion and a hinge loss on the +-1 target is zero wherever the prior is
    right. Training then learns a residual: the deep path enters through
    the zero-initialised second convolution of the last ResNet (as in zero-init residual blocks).

    How: ``conv_in`` copies prior layer ``z`` into feature ``z`` (centre tap 1); the last ResNet of the last
    up block passes its conv_in skip through (shortcut = identity on the skip, zero on the up path;
    ``conv2`` zero); ``conv_out`` reads feature ``z`` into layer ``z``. Needs the first level's GroupNorm
    to normalise single channels (``block_out_channels[0] == norm_num_groups >= nz``), as in the ``cpu``
    preset. Raises :class:`ModelError` otherwise.
    """
    import torch

    from occdiff.shared.errors import ModelError

    if "geometric_prior" not in condition:
        raise ModelError("prior-identity init needs 'geometric_prior' in the condition", field="init")
    ch = unet.config.block_out_channels[0]
    if not (ch == unet.config.norm_num_groups and ch >= nz):
        raise ModelError(f"prior-identity init needs block_out_channels[0] == norm_num_groups >= nz, got "
                         f"{ch}, {unet.config.norm_num_groups}, {nz}", field="init")
    first = nz * (1 + condition.index("geometric_prior"))  # x_t, then the condition blocks in order
    last = unet.up_blocks[-1].resnets[-1]
    with torch.no_grad():
        unet.conv_in.weight[:nz].zero_()
        unet.conv_in.bias[:nz].zero_()
        for z in range(nz):
            unet.conv_in.weight[z, first + z, 1, 1] = 1.0
        w = last.conv_shortcut.weight  # (ch, up_ch + ch, 1, 1): input is cat([up path, conv_in skip])
        w.zero_()
        up_ch = w.shape[1] - ch
        for c in range(ch):
            w[c, up_ch + c, 0, 0] = 1.0
        last.conv_shortcut.bias.zero_()
        last.conv2.weight.zero_()
        last.conv2.bias.zero_()
        unet.conv_norm_out.weight[:nz] = norm_gain
        unet.conv_norm_out.bias[:nz] = 0.0
        unet.conv_out.weight.zero_()
        unet.conv_out.bias.fill_(bias)
        for z in range(nz):
            unet.conv_out.weight[z, z, 1, 1] = gain


def _target(scheduler: Any, x0: Any, noise: Any, t: Any, prediction_type: str) -> Any:
    if prediction_type == "epsilon":
        return noise
    if prediction_type == "v_prediction":
        return scheduler.get_velocity(x0, noise, t)
    return x0


def _hardware(device: Any) -> str:
    from occdiff.model.devices import describe_machine

    m = describe_machine(device)
    if device.type == "cuda":
        return f"{m['gpu']} (CUDA {m['cuda']}), torch {m['torch']}"
    return f"CPU {m['cpu']}, {m['cpu_count']} cores visible, {m['torch_threads']} torch threads, torch {m['torch']}"


def _plot(path: Path, losses: list[float], evals: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2 if evals else 1, 1, figsize=(7, 6 if evals else 3.5), squeeze=False)
    ax = axes[0][0]
    y = np.asarray(losses, dtype=np.float64)
    if len(y):
        ax.plot(np.arange(1, len(y) + 1), y, color="0.8", lw=0.5, label="per step")
        k = max(1, min(100, len(y) // 20))
        smooth = np.convolve(y, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(k, len(y) + 1), smooth, color="C0", label=f"mean of {k}")
        ax.set_yscale("log")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel("weighted MSE")
    ax.set_title("training loss")
    ax.legend(loc="upper right")
    if evals:
        ax = axes[1][0]
        steps = [e["step"] for e in evals]
        for key, color in (("rc", "C1"), ("fc", "C2")):
            if all(key in e for e in evals):
                ax.plot(steps, [e[key] for e in evals], "o-", color=color, label=f"{key.upper()} IoU (val)")
        ax.set_xlabel("optimizer step")
        ax.set_ylabel("whole-cube IoU")
        ax.set_title("validation IoU of occupied voxels (inpainting, EMA weights)")
        ax.legend(loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _card(cfg: TrainConfig, scheduler: Any, geometry: Any, **fields: Any) -> Any:
    """The model card of this run (``fields``: what the run has learned or measured so far)."""
    from occdiff.model.unet import ModelCard

    return ModelCard(model_id=cfg.model_id or cfg.out.name, preset=cfg.preset, model_type=cfg.model_type,
                     prediction_type=cfg.prediction_type, geometry=geometry.to_dict(),
                     scheduler=dict(scheduler.config), condition=cfg.condition, prior_skip=cfg.prior_skip,
                     **fields)


def _save_dir(cfg: TrainConfig, unet: Any, ema: Any, scheduler: Any, geometry: Any, state: dict[str, Any],
              hardware: str) -> None:
    """Write the model dir: EMA weights as fp16, the card, the loss curve."""
    import copy

    import torch
    from diffusers.utils import logging as dlogging

    from occdiff.model.unet import save_model

    shipped = copy.deepcopy(unet).to("cpu")
    ema.copy_to(shipped.parameters())
    level = dlogging.get_verbosity()
    dlogging.set_verbosity_error()  # its note on casting with to() concerns fp16 inference, not storage
    try:
        shipped = shipped.to(torch.float16)
    finally:
        dlogging.set_verbosity(level)
    losses = state["losses"]
    stride = max(1, len(losses) // 200)
    training = {
        "command": cfg.command,
        "data": [str(cfg.data), *map(str, cfg.extra_data)],
        "train_cubes": state.get("train_cubes"),
        "data_manifest": state.get("manifest_summary", {}),
        "truth_version": state.get("truth_version", 1),
        "steps": state["step"],
        "batch_size": cfg.batch_size,
        "samples_seen": state["step"] * cfg.batch_size,
        "wall_time_s": round(state["wall_s"], 1),
        "hardware": hardware,
        "preset": cfg.preset,
        "layers_per_block": cfg.layers_per_block,
        "crop": cfg.crop,
        "init": cfg.init,
        "optimizer": {"name": "AdamW", "lr": cfg.lr, "lr_start": cfg.lr_start, "lr_min": cfg.lr_min,
                      "warmup_steps": cfg.warmup_steps, "schedule": "linear warm-up then cosine",
                      "schedule_steps": cfg.steps, "weight_decay": cfg.weight_decay, "grad_clip": cfg.grad_clip},
        "ema_decay": cfg.ema_decay,
        "loss": {"kind": {"mse": "weighted MSE on the prediction target",
                          "clipped": "weighted squared hinge relu(1 - x0 * out)^2 (x0 = +-1)",
                          "hinge": "weighted hinge relu(1 - x0 * out) (x0 = +-1)",
                          "energy": _ENERGY_KINDS[cfg.energy_distance]}[cfg.loss],
                 "observed_weight": cfg.observed_weight, "t_min": cfg.t_min,
                 **({"repulsion": cfg.repulsion, "distance": cfg.energy_distance} if cfg.loss == "energy" else {}),
                 **({"patch_voxels": cfg.energy_patch} if cfg.loss == "energy" and cfg.energy_distance == "patch"
                    else {})},
        "precision": "bf16 autocast" if cfg.precision == "bf16" or "CUDA" in hardware else "fp32",
        "augmentation": {"rot90_xy": True, "flip": True, "hide_prob": cfg.hide_prob},
        "seed": cfg.seed,
        "segments": state["segments"],
        "loss_curve": {"stride": stride, "mean_loss": [
            round(float(sum(losses[i:i + stride]) / len(losses[i:i + stride])), 6)
            for i in range(0, len(losses), stride)]},
        "val_curve": state["evals"],
        "loss_curve_png": "loss_curve.png",
    }
    metrics = dict(state.get("card_metrics", {}))
    card = _card(cfg, scheduler, geometry, threshold=float(state.get("threshold", 0.0)), training=training,
                 metrics=metrics, default_steps=cfg.default_steps,
                 training_ranges=state.get("training_ranges") or {})
    cfg.out.mkdir(parents=True, exist_ok=True)
    save_model(cfg.out, shipped, card)
    _plot(cfg.out / "loss_curve.png", losses, state["evals"])


# What datasets made before a parameter existed were generated with (occdiff.sim.dataset.DatasetParams's
# defaults; the server may not import the simulator).
_DATASET_DEFAULTS: dict[str, tuple[float, float]] = {
    "sensor_height": (0.9, 1.1), "yaw_deg": (0.0, 0.0), "source_voxel": (0.1, 0.1), "dropout": (0.0, 0.0),
    "glass": (0.0, 0.0), "shear_deg": (0.0, 0.0), "pose_noise": (0.0, 0.0), "angle_noise": (0.0, 0.0)}
_DEFAULT_TOUR_POSES = 100  # DatasetParams.max_poses
_RANGE_NAMES = {"sensor_height": "sensor_height_m", "yaw_deg": "yaw_deg", "source_voxel": "source_voxel_m",
                "dropout": "dropout", "glass": "glass", "shear_deg": "shear_deg", "pose_noise": "pose_noise_m",
                "angle_noise": "angle_noise_deg"}


def training_ranges(manifests: list[dict[str, Any]]) -> dict[str, list[float]]:
    """The span of the robustness parameters over the training datasets' manifests, for the card's
    ``training_ranges`` (robots compare their sensor height with ``sensor_height_m``). Yaw spans a
    quarter turn at most in the data; training's 90° rotations and flips cover the rest of the circle."""
    out: dict[str, list[float]] = {}
    for key, name in _RANGE_NAMES.items():
        spans = [tuple(m.get("params", {}).get(key, _DATASET_DEFAULTS[key])) for m in manifests]
        out[name] = [float(min(a for a, _ in spans)), float(max(b for _, b in spans))]
    share = [float(m.get("params", {}).get("occupied_only", 0.0)) for m in manifests]
    out["occupied_only_share"] = [min(share), max(share)]
    # how far into its tour (poses, 0.5 m apart) a dataset's robot drove: how much map a cube's observation had
    tour = [float(m.get("params", {}).get("max_poses", _DEFAULT_TOUR_POSES)) for m in manifests]
    out["tour_poses"] = [min(tour), max(tour)]
    return out


def _save_checkpoint(cfg: TrainConfig, unet: Any, ema: Any, opt: Any, state: dict[str, Any],
                     rng: Any, gen: Any) -> None:
    import torch

    path = cfg.checkpoint_path
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"model": unet.state_dict(), "ema": ema.shadow_params, "opt": opt.state_dict(), "state": state,
                "numpy_rng": rng.bit_generator.state, "torch_rng": gen.get_state(),
                "config": {k: str(v) for k, v in vars(cfg).items()}}, tmp)
    tmp.replace(path)  # atomic: a kill mid-write never leaves a broken checkpoint


def train(cfg: TrainConfig, *, progress: bool = True) -> dict[str, Any]:
    """Run (or continue) training as ``cfg`` says; returns the final state summary.

    Raises :class:`~occdiff.shared.errors.DataError` for a bad dataset and
    :class:`~occdiff.shared.errors.ModelError` for a bad ``init_from`` dir or checkpoint.
    """
    import numpy as np
    import torch
    from diffusers import DDPMScheduler

    from occdiff.model.unet import (
        DEFAULT_SCHEDULER,
        build_unet,
        condition_channels,
        denoise,
        load_model,
        model_input,
        prior_skip_term,
    )
    from occdiff.shared.cube import CubeGeometry
    from occdiff.shared.errors import ModelError
    from occdiff.shared.progress import progress_bar
    from occdiff.sim.shards import read_manifest
    from occdiff.train.data import augment_batch, hide_observations, load_cubes
    from occdiff.train.validation import ValidationSet, validate

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available()
                          else ("cpu" if cfg.device == "auto" else cfg.device))
    if cfg.precision == "bf16" and device.type == "cpu":
        from occdiff.model.devices import resolve_precision

        resolve_precision(device, "bf16")  # refuses a CPU without bfloat16 convolutions (ConfigError)
    manifest = read_manifest(cfg.data)
    manifests = [manifest] + [read_manifest(extra) for extra in cfg.extra_data]
    truths = {str(d): int(m.get("truth_version", 1)) for d, m in zip((cfg.data, *cfg.extra_data), manifests, strict=True)}
    if len(set(truths.values())) > 1:
        from occdiff.shared.errors import DataError

        raise DataError(f"the datasets' truth differs (truth_version per dataset: {truths}); regenerate the older "
                        "ones with this version's `occdiff data generate` before pooling them", field="data")
    truth_version = next(iter(truths.values()))
    ranges = training_ranges(manifests)
    data = load_cubes(cfg.data, "train", kinds=cfg.kinds, limit=cfg.limit)
    for extra in cfg.extra_data:
        data = data.concat(load_cubes(extra, "train", kinds=cfg.kinds, limit=cfg.limit))
    geometry = (CubeGeometry.from_dict(manifest["geometry"]) if "geometry" in manifest
                else CubeGeometry(shape=data.shape))
    if geometry.shape != data.shape:
        raise ModelError(f"manifest geometry {geometry.shape} does not match the shards' cubes {data.shape}")
    val = ValidationSet.load(cfg.data, cfg.eval_cubes) if cfg.eval_every else None

    torch.manual_seed(cfg.seed)
    overrides: dict[str, Any] = {}
    if cfg.layers_per_block is not None:
        overrides["layers_per_block"] = cfg.layers_per_block
    unet = build_unet(cfg.preset, model_type=cfg.model_type, geometry=geometry, condition=cfg.condition,
                      **overrides).to(device)
    # the card's schedule (clip_sample applies at inference only; training never calls step())
    scheduler = DDPMScheduler(**{**DEFAULT_SCHEDULER, "num_train_timesteps": NUM_TRAIN_TIMESTEPS,
                                 "beta_schedule": cfg.beta_schedule, "prediction_type": cfg.prediction_type,
                                 "timestep_spacing": cfg.timestep_spacing})
    opt = torch.optim.AdamW(unet.parameters(), lr=cfg.lr_start, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
    state: dict[str, Any] = {"train_cubes": len(data), "step": 0, "wall_s": 0.0, "losses": [], "evals": [], "segments": [],
                             "manifest_summary": {k: manifest[k] for k in ("generator", "version", "counts")
                                                  if k in manifest},
                             "truth_version": truth_version, "training_ranges": ranges}
    ema: Any
    ckpt = cfg.checkpoint_path
    if cfg.resume and ckpt.exists():
        try:
            blob = torch.load(ckpt, map_location=device, weights_only=False)
            unet.load_state_dict(blob["model"])
            opt.load_state_dict(blob["opt"])
        except (OSError, RuntimeError, KeyError) as exc:
            raise ModelError(f"{ckpt}: cannot resume from this checkpoint: {exc}") from None
        ema = _ema(unet, cfg.ema_decay)
        ema.shadow_params = [s.to(device) for s in blob["ema"]]
        state = blob["state"]
        rng.bit_generator.state = blob["numpy_rng"]
        gen.set_state(blob["torch_rng"])
    elif cfg.init_from is not None:
        src, src_card = load_model(cfg.init_from)
        src_condition = src_card.condition
        if cfg.condition is not None and src_condition is not None and tuple(src_condition) + ("noise",) == cfg.condition:
            src_condition = cfg.condition  # the same model with a noise block added: widen_for_noise below
        if (src_card.model_type, src_card.preset, src_condition) != (cfg.model_type, cfg.preset, cfg.condition):
            raise ModelError(f"{cfg.init_from}: is a {src_card.preset}/{src_card.model_type} model with condition "
                             f"{src_card.condition}, this run trains {cfg.preset}/{cfg.model_type} with "
                             f"{cfg.condition}", field="init_from")
        if float(src_card.prior_skip) != cfg.prior_skip:
            raise ModelError(f"{cfg.init_from}: has prior_skip {src_card.prior_skip:g}, this run trains with "
                             f"--prior-skip {cfg.prior_skip:g}", field="init_from")
        try:
            unet.load_state_dict(widen_for_noise({k: v.float() for k, v in src.state_dict().items()}, unet,
                                                 generator=gen))
        except RuntimeError as exc:
            raise ModelError(f"{cfg.init_from}: weights do not fit this architecture: {exc}") from None
        ema = _ema(unet, cfg.ema_decay)
        old = dict(src_card.training or {})
        state["step"] = int(old.get("steps", 0))
        state["wall_s"] = float(old.get("wall_time_s", 0.0))
        state["segments"] = list(old.get("segments", []))
        state["evals"] = list(old.get("val_curve", []))
        stride = int(old.get("loss_curve", {}).get("stride", 1))
        state["losses"] = [v for v in old.get("loss_curve", {}).get("mean_loss", []) for _ in range(stride)]
        state["threshold"] = float(src_card.threshold)
        rng = np.random.default_rng([cfg.seed, state["step"]])
        gen.manual_seed(cfg.seed * 1_000_003 + state["step"])
    else:
        if cfg.init == "prior-identity":
            prior_identity_init(unet, geometry.nz, tuple(cfg.condition or ()))
        if cfg.prior_skip:
            with torch.no_grad():  # start exactly at the prior skip term
                unet.conv_out.weight.zero_()
                unet.conv_out.bias.zero_()
        ema = _ema(unet, cfg.ema_decay)
    hardware = _hardware(device)
    state["train_cubes"] = len(data)
    state["segments"].append({"start_step": state["step"], "command": cfg.command, "hardware": hardware})
    state["truth_version"] = truth_version
    state["training_ranges"] = ranges  # this segment's data (a resumed or continued run keeps training on it)

    autocast = (torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda"
                else torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.precision == "bf16"))
    alphas = scheduler.alphas_cumprod.to(device)
    scheduler.alphas_cumprod = alphas
    t_start = time.monotonic()
    last_ckpt = t_start
    deadline = t_start + cfg.max_minutes * 60 if cfg.max_minutes else None
    start_step = state["step"]
    bar = progress_bar(total=cfg.steps, initial=start_step, desc="train", unit="step", disable=not progress,
                       dynamic_ncols=True)
    unet.train()

    energy = cfg.loss == "energy"

    def wall() -> float:
        return state["wall_s"] + (time.monotonic() - t_start)

    def do_eval() -> None:
        assert val is not None
        import copy

        probe = copy.deepcopy(unet)
        ema.copy_to(probe.parameters())
        res = validate(probe, _card(cfg, scheduler, geometry), val, steps=cfg.eval_steps, seed=cfg.seed,
                       sampler=cfg.eval_sampler)
        res["step"] = state["step"]
        state["evals"].append(res)
        state["threshold"] = res["threshold"]
        bar.write(f"step {state['step']}: val IoU rc {res['rc']:.3f} fc {res['fc']:.3f} "
                  f"(threshold {res['threshold']:+.2f}; sensor-only rc {res['sensor_rc']:.3f} "
                  f"fc {res['sensor_fc']:.3f})")

    try:
        while state["step"] < cfg.steps:
            if deadline is not None and time.monotonic() > deadline:
                bar.write(f"stopping at step {state['step']}: --max-minutes {cfg.max_minutes} reached")
                break
            step = state["step"]
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            idx = rng.integers(0, len(data), size=cfg.batch_size)
            truth, occ, free = augment_batch(data.batch(idx), rng)
            if cfg.hide_prob > 0:
                occ, free = hide_observations(occ, free, rng, cfg.hide_prob)
            x0 = torch.from_numpy(truth).to(device, torch.float32) * 2.0 - 1.0
            occ_t = torch.from_numpy(occ).to(device, torch.float32)
            free_t = torch.from_numpy(free).to(device, torch.float32)
            cond = condition_channels(occ_t, free_t, cfg.model_type, cfg.condition)
            if cfg.crop is not None and cfg.crop < min(x0.shape[2:]):
                i0, j0 = (int(rng.integers(0, n - cfg.crop + 1)) for n in x0.shape[2:])
                win = (slice(None), slice(None), slice(i0, i0 + cfg.crop), slice(j0, j0 + cfg.crop))
                x0, occ_t, free_t = x0[win], occ_t[win], free_t[win]
                cond = cond[win] if cond is not None else None
            noise = torch.randn(x0.shape, generator=gen).to(device)
            t = torch.randint(cfg.t_min, NUM_TRAIN_TIMESTEPS, (cfg.batch_size,), generator=gen).to(device)
            x_t = scheduler.add_noise(x0, noise, t)
            target = _target(scheduler, x0, noise, t, cfg.prediction_type)
            weight = 1.0 + (cfg.observed_weight - 1.0) * (occ_t + free_t)
            z = None
            if energy:  # the energy score compares two draws of the generator per cube
                x_t, occ_t, free_t, t = (torch.cat([v, v]) for v in (x_t, occ_t, free_t, t))
                cond = torch.cat([cond, cond]) if cond is not None else None
                z = torch.randn(x_t.shape, generator=gen).to(device)
            skip = prior_skip_term(cond, cfg.model_type, cfg.condition, cfg.prior_skip)
            with autocast:
                out = denoise(unet, model_input(x_t, occ_t, free_t, cfg.model_type, cond=cond, noise=z), t, skip)
            if energy:
                first, second = out.float().chunk(2)
                loss = energy_score(first, second, target, weight, cfg.repulsion, cfg.energy_distance,
                                    cfg.energy_patch)
            else:
                if cfg.loss == "mse":
                    err = (out.float() - target) ** 2
                else:
                    # samplers clip the x0 estimate to [-1, 1] (clip_sample), so overshooting the right sign
                    # costs nothing: a hinge on the +-1 target (squared for "clipped"); the plain hinge's
                    # gradient does not grow with how wrong a voxel is
                    err = torch.relu(1.0 - target * out.float())
                    err = err ** 2 if cfg.loss == "clipped" else err
                loss = (weight * err).sum() / weight.sum().clamp_min(1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(unet.parameters(), cfg.grad_clip)
            opt.step()
            _ema_step(ema, unet, step)
            state["step"] = step + 1
            lv = float(loss.detach())
            if not math.isfinite(lv):
                raise ModelError(f"loss became {lv} at step {step}; lower --lr")
            state["losses"].append(lv)
            bar.update(1)
            bar.set_postfix(loss=f"{lv:.4f}", lr=f"{lr_at(step, cfg):.1e}")
            if cfg.eval_every and state["step"] % cfg.eval_every == 0:
                do_eval()
            if time.monotonic() - last_ckpt > cfg.checkpoint_every_s:
                state_now = dict(state, wall_s=wall())
                _save_checkpoint(cfg, unet, ema, opt, state_now, rng, gen)
                _save_dir(cfg, unet, ema, scheduler, geometry, state_now, hardware)
                last_ckpt = time.monotonic()
    except KeyboardInterrupt:
        # Ctrl-C / SIGINT ends a run cleanly: what was trained is saved below
        bar.write(f"interrupted at step {state['step']}: saving")
    finally:
        bar.close()
    if cfg.eval_every and (not state["evals"] or state["evals"][-1]["step"] != state["step"]):
        do_eval()
    state["wall_s"] = wall()
    state["segments"][-1]["end_step"] = state["step"]
    state["segments"][-1]["wall_time_s"] = round(time.monotonic() - t_start, 1)
    _save_checkpoint(cfg, unet, ema, opt, state, rng, gen)
    _save_dir(cfg, unet, ema, scheduler, geometry, state, hardware)
    return {"step": state["step"], "wall_s": state["wall_s"], "last_loss": state["losses"][-1] if
            state["losses"] else None, "evals": state["evals"], "out": str(cfg.out),
            "steps_this_run": state["step"] - start_step}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrainConfig(data=Path("."), out=Path("."))
    a = parser.add_argument
    a("--data", type=Path, required=True, action="append",
      help="dataset dir (manifest.json, train/ val/ shards); repeat to pool train splits (val: the first)")
    a("--out", type=Path, required=True, help="model dir to write, e.g. models/occdiff-cpu")
    a("--preset", default=d.preset, help="U-Net size: paper, cpu or tiny (default %(default)s)")
    a("--model-type", default=d.model_type, help="unconditional or conditioned (default %(default)s)")
    a("--prediction-type", default=d.prediction_type, choices=PREDICTION_TYPES)
    a("--layers-per-block", type=int, default=None, help="override the preset's ResNet layers per block")
    a("--condition", default=None,
      help="conditioned inputs, comma-separated: observed_occupied,observed_free[,geometric_prior][,noise]")
    a("--beta-schedule", default=d.beta_schedule, help="DDPM beta schedule (default %(default)s)")
    a("--timestep-spacing", default=d.timestep_spacing, choices=("leading", "trailing", "linspace"),
      help="inference timestep spacing stored on the card (default %(default)s)")
    a("--init", default="default", choices=("default", "prior-identity"),
      help="prior-identity: a fresh conditioned model starts out reproducing its geometric_prior input")
    a("--loss", default="mse", choices=LOSSES,
      help="clipped / hinge: (squared) hinge on the +-1 target, for --prediction-type sample; energy: the energy "
           "score of two draws of a generator that takes a last 'noise' --condition block (default %(default)s)")
    a("--repulsion", type=float, default=d.repulsion,
      help="--loss energy: weight in [0, sqrt(2)) of the two draws' distance to each other; 1 is the energy "
           "score, lower trades spread for single-draw accuracy, higher asks for more spread than the truth's "
           "(default %(default)s)")
    a("--energy-distance", default=d.energy_distance, choices=ENERGY_DISTANCES,
      help="--loss energy: rms scores each cube as one vector (weighted RMS distance); voxel scores every voxel "
           "on its own (|a - b|, the CRPS) and averages, proper for each voxel's spread; patch scores each "
           "--energy-patch cube of voxels by its RMS distance and sums them by weight (default %(default)s)")
    a("--energy-patch", type=int, default=d.energy_patch,
      help="--energy-distance patch: the patches' side in voxels (default %(default)s)")
    a("--crop", type=int, default=None, help="train on random CROP x CROP x-y windows (multiple of 8)")
    a("--steps", type=int, default=d.steps, help="optimizer steps in total, also the cosine's length")
    a("--batch-size", type=int, default=d.batch_size)
    a("--lr", type=float, default=d.lr, help="peak learning rate (default %(default)s)")
    a("--lr-start", type=float, default=d.lr_start, help="learning rate at step 0 of the warm-up")
    a("--lr-min", type=float, default=d.lr_min, help="learning rate at the end of the cosine")
    a("--warmup-steps", type=int, default=d.warmup_steps)
    a("--weight-decay", type=float, default=d.weight_decay)
    a("--ema-decay", type=float, default=d.ema_decay)
    a("--observed-weight", type=float, default=d.observed_weight,
      help="loss weight of observed voxels; unobserved weigh 1 (default %(default)s)")
    a("--t-min", type=int, default=d.t_min,
      help="draw training timesteps from [T_MIN, 1000) (default %(default)s); for models sampled in 1-2 steps")
    a("--prior-skip", type=float, default=d.prior_skip,
      help="x0 = U-Net output + PRIOR_SKIP * (2 prior - 1): learn a correction to the geometric prior "
           "(needs --prediction-type sample and a geometric_prior block; default %(default)s)")
    a("--precision", default=d.precision, choices=("fp32", "bf16"),
      help="CPU training precision: bf16 autocast uses AMX where present (default %(default)s; CUDA: bf16)")
    a("--hide-prob", type=float, default=d.hide_prob,
      help="chance per cube of forgetting observations beyond a random plane (default %(default)s)")
    a("--kinds", default=None, help="comma-separated cube kinds to train on: rc,fc,random (default all)")
    a("--limit", type=int, default=None, help="use only the first N training cubes (overfit checks)")
    a("--seed", type=int, default=d.seed)
    a("--device", default=d.device, help="auto, cpu, cuda or cuda:N")
    a("--threads", type=int, default=None, help="torch CPU threads (set 2 on a shared 2-core box)")
    a("--checkpoint", type=Path, default=None, help="checkpoint file (default runs/<out name>/checkpoint.pt)")
    a("--checkpoint-every", type=float, default=d.checkpoint_every_s, help="seconds between checkpoints")
    a("--resume", action="store_true", help="continue from --checkpoint if it exists")
    a("--init-from", type=Path, default=None, help="start from a model dir's weights and step count")
    a("--eval-every", type=int, default=d.eval_every, help="score validation cubes every N steps (0: never)")
    a("--eval-cubes", type=int, default=d.eval_cubes, help="validation cubes per kind (rc, fc)")
    a("--eval-steps", type=int, default=d.eval_steps, help="inpainting steps for validation")
    a("--eval-sampler", default=d.eval_sampler, choices=("ddim", "ddpm"),
      help="validation sampler, which also picks the card's threshold: use the one the model will be served "
           "with (default %(default)s)")
    a("--default-steps", type=int, default=d.default_steps,
      help="inference steps the card asks for when a request names none (default %(default)s, the paper's)")
    a("--max-minutes", type=float, default=None, help="stop (and save) after this much wall time")
    a("--model-id", default=None, help="model id on the card (default: the out dir's name)")
    a("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip()) if args.kinds else None
    return TrainConfig(
        data=args.data[0], extra_data=tuple(args.data[1:]), out=args.out, preset=args.preset, model_type=args.model_type,
        prediction_type=args.prediction_type, layers_per_block=args.layers_per_block,
        condition=tuple(c.strip() for c in args.condition.split(",") if c.strip()) if args.condition else None,
        beta_schedule=args.beta_schedule, timestep_spacing=args.timestep_spacing, crop=args.crop,
        init=args.init, loss=args.loss, repulsion=args.repulsion,
        energy_distance=args.energy_distance, energy_patch=args.energy_patch, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
        lr_start=args.lr_start, lr_min=args.lr_min, warmup_steps=args.warmup_steps,
        weight_decay=args.weight_decay, ema_decay=args.ema_decay, observed_weight=args.observed_weight,
        t_min=args.t_min, prior_skip=args.prior_skip, precision=args.precision, hide_prob=args.hide_prob, kinds=kinds, limit=args.limit,
        seed=args.seed, device=args.device,
        threads=args.threads, checkpoint=args.checkpoint, checkpoint_every_s=args.checkpoint_every,
        resume=args.resume, init_from=args.init_from, eval_every=args.eval_every, eval_cubes=args.eval_cubes,
        eval_steps=args.eval_steps, eval_sampler=args.eval_sampler, default_steps=args.default_steps, max_minutes=args.max_minutes, model_id=args.model_id,
        command="occdiff train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2
        else "occdiff train",
    )


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    summary = train(cfg, progress=not args.no_progress)
    print(f"trained to step {summary['step']} ({summary['steps_this_run']} this run, "
          f"{summary['wall_s']:.0f} s in total); model dir {summary['out']}")
    return 0

