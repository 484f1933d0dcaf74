"""The SceneSense U-Net, its model card, and the model directory on disk.

The denoiser is a diffusers :class:`~diffusers.UNet2DModel` over one cube with the ``nz`` height
layers as image channels and ``(nx, ny)`` as the image (paper, section IV). Two model types:

- ``unconditional``: the paper's U-Net, ``nz`` channels in and out; observations enter only through
  occupancy inpainting in the sampler.
- ``conditioned``: the same U-Net fed ``[x_t, observed_occupied, observed_free]`` (``3 * nz`` channels in,
  masks as 0/1 floats, ``nz`` out); inpainting still applies, so observations persist exactly.
  The card's ``condition`` list names the extra input blocks (:data:`CONDITIONS`, ``nz`` channels each)
  in order; ``None`` means the default ``["observed_occupied", "observed_free"]``. Adding
  ``"geometric_prior"`` feeds :func:`occdiff.model.prior.geometric_prior` of the masks as 0/1 floats
  (a learned residual over a hand-made completion). A last ``"noise"`` block is ``nz`` channels of standard
  normal noise drawn afresh for every network call (each sampler step draws it from the row's generator): the
  network is then a conditional generator of the clean cube, whose outputs differ from draw to draw where the
  observation leaves the scene open (trained with ``occdiff train --loss energy``).

Value encoding in diffusion space: occupied = +1.0, free = -1.0 (:data:`OCCUPIED_VALUE`,
:data:`FREE_VALUE`); a voxel is predicted occupied where the final clean sample exceeds
``card.threshold``.

A model directory is diffusers' ``save_pretrained`` layout (``config.json`` +
``diffusion_pytorch_model.safetensors``) plus the occdiff model card ``occdiff_model.json``
(:class:`ModelCard`). Loading is offline only and never unpickles anything.
"""

from __future__ import annotations

import inspect
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from occdiff.shared.calibration import check_calibration
from occdiff.shared.cube import DEFAULT_GEOMETRY, CubeGeometry
from occdiff.shared.errors import ConfigError, FieldValueError, GeometryError, ModelError
from occdiff.shared.protocol import SAMPLERS

if TYPE_CHECKING:
    import torch
    from diffusers import UNet2DModel
    from diffusers.schedulers.scheduling_utils import SchedulerMixin

__all__ = [
    "CARD_FILE",
    "CONDITIONS",
    "DEFAULT_CONDITION",
    "DEFAULT_SCHEDULER",
    "FREE_VALUE",
    "MODEL_TYPES",
    "OCCUPIED_VALUE",
    "PREDICTION_TYPES",
    "PRESETS",
    "VALUE_ENCODING",
    "WEIGHTS_FILE",
    "ModelCard",
    "ModelType",
    "PredictionType",
    "build_unet",
    "condition_channels",
    "count_parameters",
    "default_model_dir",
    "encode_occupancy",
    "in_channels_for",
    "load_model",
    "make_card",
    "make_scheduler",
    "model_input",
    "read_card",
    "save_model",
    "takes_noise",
    "write_card",
]

CARD_FILE = "occdiff_model.json"
WEIGHTS_FILE = "diffusion_pytorch_model.safetensors"
CARD_VERSION = 1
SHIPPED_MODEL = Path("models") / "occdiff-cpu"


def default_model_dir() -> Path:
    """The shipped cpu model: ``models/occdiff-cpu`` under the working directory or the source checkout."""
    here = Path(__file__).resolve().parents[1]
    candidates = [Path.cwd() / SHIPPED_MODEL, here / SHIPPED_MODEL]
    for c in candidates:
        if (c / CARD_FILE).is_file():
            return c
    raise ModelError("the shipped model is not there (looked in " + ", ".join(str(c) for c in candidates)
                     + "); pass --model DIR (a model directory written by `occdiff train`)", field="model")

ModelType = Literal["unconditional", "conditioned"]
PredictionType = Literal["epsilon", "v_prediction", "sample"]
MODEL_TYPES: tuple[str, ...] = ("unconditional", "conditioned")
# input blocks a conditioned U-Net may take after x_t, nz channels each
CONDITIONS: tuple[str, ...] = ("observed_occupied", "observed_free", "geometric_prior", "noise")
DEFAULT_CONDITION: tuple[str, ...] = ("observed_occupied", "observed_free")
PREDICTION_TYPES: tuple[str, ...] = ("epsilon", "v_prediction", "sample")

OCCUPIED_VALUE = 1.0
FREE_VALUE = -1.0
VALUE_ENCODING: dict[str, float] = {"occupied": OCCUPIED_VALUE, "free": FREE_VALUE}

_DOWN = ("DownBlock2D", "DownBlock2D", "AttnDownBlock2D", "DownBlock2D")
_UP = ("UpBlock2D", "AttnUpBlock2D", "UpBlock2D", "UpBlock2D")

# UNet2DModel keyword arguments per preset (sample_size and channel counts come from the geometry).
PRESETS: dict[str, dict[str, Any]] = {
    # the paper's Table I network: 101,144,845 parameters at 13 height layers, 101,167,895 at 23
    "paper": {"block_out_channels": (128, 256, 512, 512), "layers_per_block": 2,
              "down_block_types": _DOWN, "up_block_types": _UP},
    # small enough to train and serve on a CPU (timings: bench/results/engine.md, docs/training.md)
    "cpu": {"block_out_channels": (32, 64, 128, 128), "layers_per_block": 1,
            "down_block_types": _DOWN, "up_block_types": _UP},
    # for fast tests only; GroupNorm needs channels divisible by the group count
    "tiny": {"block_out_channels": (8, 16, 16, 16), "layers_per_block": 1, "norm_num_groups": 4,
             "attention_head_dim": 8, "down_block_types": _DOWN, "up_block_types": _UP},
}

# The training noise schedule (paper: 1,000 noise steps). Stored in every card; samplers are built from it.
DEFAULT_SCHEDULER: dict[str, Any] = {
    "num_train_timesteps": 1000,
    "beta_start": 0.0001,
    "beta_end": 0.02,
    "beta_schedule": "linear",
    "clip_sample": True,
    "clip_sample_range": 1.0,
}

_DOWNSAMPLING = 8  # three stride-2 downsamplers in the four-level U-Net


def _condition(model_type: str, condition: Sequence[str] | None) -> tuple[str, ...]:
    if model_type == "unconditional":
        if condition:
            raise ModelError(f"an unconditional model takes no condition, got {list(condition)}", field="condition")
        return ()
    if model_type != "conditioned":
        raise ModelError(f"model_type must be one of {list(MODEL_TYPES)}, got {model_type!r}", field="model_type")
    cond = DEFAULT_CONDITION if condition is None else tuple(condition)
    bad = [c for c in cond if c not in CONDITIONS]
    if bad or not cond or len(set(cond)) != len(cond):
        raise ModelError(f"condition must be distinct entries of {list(CONDITIONS)}, got {list(cond)}",
                         field="condition")
    if "noise" in cond and (cond[-1] != "noise" or len(cond) == 1):
        raise ModelError(f"the 'noise' block comes last, after at least one other block, got {list(cond)}",
                         field="condition")
    return cond


def _static_blocks(model_type: str, condition: Sequence[str] | None) -> tuple[str, ...]:
    return tuple(c for c in _condition(model_type, condition) if c != "noise")


def takes_noise(model_type: str, condition: Sequence[str] | None) -> bool:
    """Whether the model's input ends with a ``"noise"`` block (a fresh draw for every network call)."""
    return "noise" in _condition(model_type, condition)


def in_channels_for(model_type: str, nz: int, condition: Sequence[str] | None = None) -> int:
    """U-Net input channels: ``nz`` (unconditional) or ``nz * (1 + len(condition))`` (conditioned;
    ``3 * nz`` for the default condition: x_t + two masks)."""
    return nz * (1 + len(_condition(model_type, condition)))


def build_unet(preset: str, *, model_type: str = "unconditional", geometry: CubeGeometry = DEFAULT_GEOMETRY,
               condition: Sequence[str] | None = None, **overrides: Any) -> UNet2DModel:
    """A freshly initialised U-Net for ``preset`` over cubes of ``geometry``.

    ``overrides`` replace preset keywords (e.g. ``layers_per_block=2``). The image is ``(nx, ny)``, which
    must be a multiple of 8 (three downsamplings); channels are the ``nz`` height layers.
    """
    from diffusers import UNet2DModel

    if preset not in PRESETS:
        raise ModelError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}", field="preset")
    nz, nx, ny = geometry.shape
    if nx % _DOWNSAMPLING or ny % _DOWNSAMPLING:
        raise GeometryError(f"cube x, y sizes must be multiples of {_DOWNSAMPLING} for the U-Net, got "
                            f"{(nx, ny)}", field="shape")
    kwargs = dict(PRESETS[preset])
    kwargs.update(overrides)
    groups = kwargs.get("norm_num_groups", 32)
    if any(c % groups for c in kwargs["block_out_channels"]):
        raise ModelError(f"block_out_channels {kwargs['block_out_channels']} must be divisible by "
                         f"norm_num_groups={groups}", field="block_out_channels")
    return UNet2DModel(sample_size=(nx, ny), in_channels=in_channels_for(model_type, nz, condition), out_channels=nz,
                       **kwargs)


def count_parameters(unet: torch.nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in unet.parameters() if p.requires_grad)


def encode_occupancy(occupied: torch.Tensor) -> torch.Tensor:
    """Ground-truth occupancy (bool, any shape) to diffusion values: occupied +1.0, free -1.0 (float32)."""
    import torch

    return torch.where(occupied, OCCUPIED_VALUE, FREE_VALUE).to(torch.float32)


def condition_channels(occupied: torch.Tensor, free: torch.Tensor, model_type: str,
                       condition: Sequence[str] | None = None) -> torch.Tensor | None:
    """The condition blocks of the U-Net input that depend on the masks only, ``(B, nz * blocks, nx, ny)``
    float32 (a ``"noise"`` block is not among them: :func:`model_input` appends it), or ``None`` for an
    unconditional model. Samplers compute them once per batch."""
    import torch

    cond = _static_blocks(model_type, condition)
    if not cond:
        return None
    blocks = []
    for name in cond:
        if name == "observed_occupied":
            blocks.append(occupied.to(torch.float32))
        elif name == "observed_free":
            blocks.append(free.to(torch.float32))
        else:
            from occdiff.model.prior import geometric_prior

            blocks.append(geometric_prior(occupied, free).to(torch.float32))
    return torch.cat(blocks, dim=1)


def model_input(x_t: torch.Tensor, occupied: torch.Tensor, free: torch.Tensor, model_type: str, *,
                condition: Sequence[str] | None = None, cond: torch.Tensor | None = None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
    """The U-Net input for noisy cubes ``x_t`` ``(B, nz, nx, ny)``.

    ``occupied``/``free`` are the observed masks, ``(B, nz, nx, ny)`` 0/1 floats of ``x_t``'s dtype (or
    bool). Unconditional: ``x_t`` itself. Conditioned: ``[x_t, *condition blocks]`` along channels
    (default ``[x_t, occupied, free]``); ``cond`` passes blocks already made by :func:`condition_channels`.
    ``noise`` (``x_t``'s shape) is the ``"noise"`` block of a model that takes one (:func:`takes_noise`),
    appended last.
    """
    import torch

    if model_type == "unconditional":
        _condition(model_type, condition)
        return x_t
    if cond is None:
        cond = condition_channels(occupied, free, model_type, condition)
    assert cond is not None
    blocks = [x_t, cond.to(x_t.dtype)] + ([noise.to(x_t.dtype)] if noise is not None else [])
    return torch.cat(blocks, dim=1)


def prior_skip_term(cond: torch.Tensor | None, model_type: str, condition: Sequence[str] | None,
                    gain: float) -> torch.Tensor | None:
    """``gain * (2 * prior - 1)`` from the condition blocks made by :func:`condition_channels`, or None
    when ``gain`` is 0 (see :attr:`ModelCard.prior_skip`)."""
    if not gain:
        return None
    blocks = _static_blocks(model_type, condition)
    if cond is None or "geometric_prior" not in blocks:
        raise ModelError("prior_skip needs a conditioned model with a 'geometric_prior' block", field="prior_skip")
    nz = cond.shape[1] // len(blocks)
    k = list(blocks).index("geometric_prior")
    return cond[:, k * nz:(k + 1) * nz].float() * (2.0 * gain) - gain


def denoise(unet: Any, inp: torch.Tensor, t: Any, skip: torch.Tensor | None) -> torch.Tensor:
    """The model's prediction in float32: the U-Net's output, plus the prior skip term when there is one."""
    out = unet(inp, t).sample.float()
    return out if skip is None else out + skip


@dataclass
class ModelCard:
    """What a model is and how to use it; stored as ``occdiff_model.json`` beside the weights.

    Attributes:
        model_id: a name for responses and logs ([A-Za-z0-9_.-]).
        preset: the :data:`PRESETS` entry the U-Net was built from (or ``"custom"``).
        model_type: ``"unconditional"`` or ``"conditioned"``.
        prediction_type: what the U-Net predicts: ``"epsilon"``, ``"v_prediction"`` or ``"sample"``.
        geometry: :meth:`CubeGeometry.to_dict` of the cubes it was trained on.
        value_encoding: diffusion values of occupied and free voxels.
        threshold: a voxel is predicted occupied where the final clean sample exceeds it.
        default_steps: inference steps when a request names none (paper: 30).
        max_steps: the most inference steps a request may ask for.
        samplers: the samplers this model may be run with.
        scheduler: the DDPMScheduler config of the training noise schedule.
        training: how it was trained (command, data, steps, wall_time_s, hardware, ...).
        metrics: held-out evaluation results.
        condition: a conditioned model's input blocks after x_t (:data:`CONDITIONS`); ``None``: the
            default ``observed_occupied, observed_free``.
        prior_skip: for a ``sample``-predicting model conditioned on ``geometric_prior``: the x0 estimate
            is the U-Net's output plus ``prior_skip * (2 * prior - 1)``, so the network learns a
            correction to the geometric completion rather than carrying it through every layer
            (:func:`denoise`). 0: the output alone.
        training_ranges: what the training data spanned, ``{name: [min, max]}``; robots check their own
            against it, e.g. ``sensor_height_m``: the sensor's height above the floor, metres.
        calibration: monotone maps from the model's probability of occupancy to the occupied frequency
            seen on held-out data (:mod:`occdiff.shared.calibration`): ``probability`` for the probability
            cube (the server applies it), ``frequency`` for the fraction of samples that predict occupied,
            and ``fit``: on what they were fitted. Empty: uncalibrated.
        symmetry: predict sample ``k`` of a request on the cube turned by the ``k``-th symmetry of its x-y
            square and turn the prediction back (:class:`~occdiff.server.engine.Engine`'s ``symmetry``), so
            a request's samples are an ensemble over views as well as over noise. False: every sample sees
            the cube as it is.
    """

    model_id: str
    preset: str
    model_type: str = "unconditional"
    prediction_type: str = "epsilon"
    geometry: dict[str, Any] = field(default_factory=DEFAULT_GEOMETRY.to_dict)
    value_encoding: dict[str, float] = field(default_factory=lambda: dict(VALUE_ENCODING))
    threshold: float = 0.0
    default_steps: int = 30
    max_steps: int = 1000
    samplers: tuple[str, ...] = SAMPLERS
    scheduler: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_SCHEDULER))
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    condition: tuple[str, ...] | None = None
    prior_skip: float = 0.0
    training_ranges: dict[str, list[float]] = field(default_factory=dict)
    calibration: dict[str, Any] = field(default_factory=dict)
    symmetry: bool = False
    card_version: int = CARD_VERSION

    def __post_init__(self) -> None:
        self.samplers = tuple(self.samplers)
        if self.model_type not in MODEL_TYPES:
            raise ModelError(f"model card: model_type {self.model_type!r} is not one of {list(MODEL_TYPES)}",
                             field="model_type")
        if self.condition is not None:
            if not isinstance(self.condition, list | tuple):
                raise ModelError(f"model card: condition must be a list, got {self.condition!r}", field="condition")
            self.condition = tuple(self.condition)
        _condition(self.model_type, self.condition)
        if self.prediction_type not in PREDICTION_TYPES:
            raise ModelError(f"model card: prediction_type {self.prediction_type!r} is not one of "
                             f"{list(PREDICTION_TYPES)}", field="prediction_type")
        try:
            CubeGeometry.from_dict(self.geometry)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ModelError(f"model card: bad geometry {self.geometry!r}: {exc}", field="geometry") from None
        if set(self.value_encoding) != {"occupied", "free"}:
            raise ModelError(f"model card: value_encoding needs 'occupied' and 'free', got {self.value_encoding!r}",
                             field="value_encoding")
        if not (isinstance(self.threshold, int | float) and math.isfinite(self.threshold)):
            raise ModelError(f"model card: threshold must be a finite number, got {self.threshold!r}",
                             field="threshold")
        n_train = self.scheduler.get("num_train_timesteps") if isinstance(self.scheduler, dict) else None
        if not isinstance(n_train, int) or n_train < 1:
            raise ModelError("model card: scheduler.num_train_timesteps must be a positive int", field="scheduler")
        if not (isinstance(self.max_steps, int) and 1 <= self.max_steps <= n_train):
            raise ModelError(f"model card: max_steps must be in [1, {n_train}], got {self.max_steps!r}",
                             field="max_steps")
        if not (isinstance(self.default_steps, int) and 1 <= self.default_steps <= self.max_steps):
            raise ModelError(f"model card: default_steps must be in [1, max_steps={self.max_steps}], got "
                             f"{self.default_steps!r}", field="default_steps")
        if not (isinstance(self.prior_skip, int | float) and math.isfinite(self.prior_skip) and self.prior_skip >= 0):
            raise ModelError(f"model card: prior_skip must be a finite number >= 0, got {self.prior_skip!r}",
                             field="prior_skip")
        if self.prior_skip and (self.prediction_type != "sample"
                                or "geometric_prior" not in (_condition(self.model_type, self.condition) or ())):
            raise ModelError("model card: prior_skip needs prediction_type 'sample' and a 'geometric_prior' "
                             "condition block", field="prior_skip")
        if not isinstance(self.training_ranges, dict) or not all(
                isinstance(v, list | tuple) and len(v) == 2 and all(isinstance(x, int | float) and math.isfinite(x)
                                                                    for x in v) and v[0] <= v[1]
                for v in self.training_ranges.values()):
            raise ModelError(f"model card: training_ranges must map names to [min, max] numbers, got "
                             f"{self.training_ranges!r}", field="training_ranges")
        self.training_ranges = {str(k): [float(v[0]), float(v[1])] for k, v in self.training_ranges.items()}
        try:
            check_calibration(self.calibration)
        except ConfigError as exc:
            raise ModelError(f"model card: {exc}", field="calibration") from None
        if not isinstance(self.symmetry, bool):
            raise ModelError(f"model card: symmetry must be true or false, got {self.symmetry!r}", field="symmetry")
        unknown = [s for s in self.samplers if s not in SAMPLERS]
        if unknown or not self.samplers:
            raise ModelError(f"model card: samplers must be a non-empty subset of {list(SAMPLERS)}, got "
                             f"{list(self.samplers)}", field="samplers")

    @property
    def cube_geometry(self) -> CubeGeometry:
        return CubeGeometry.from_dict(self.geometry)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["samplers"] = list(self.samplers)
        if self.condition is not None:
            d["condition"] = list(self.condition)
        return d

    @classmethod
    def from_dict(cls, d: Any) -> ModelCard:
        """Validate and build a card from parsed JSON; raises :class:`ModelError` naming the bad field."""
        if not isinstance(d, dict):
            raise ModelError(f"model card must be a JSON object, got {type(d).__name__}")
        known = {f for f in cls.__dataclass_fields__}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ModelError(f"model card: unknown field(s) {unknown}", field=unknown[0])
        for name in ("model_id", "preset"):
            if not isinstance(d.get(name), str) or not d[name]:
                raise ModelError(f"model card: {name!r} must be a non-empty string", field=name)
        version = d.get("card_version", CARD_VERSION)
        if version != CARD_VERSION:
            raise ModelError(f"model card version {version!r} is not supported (expected {CARD_VERSION})",
                             field="card_version")
        try:
            return cls(**d)
        except TypeError as exc:
            raise ModelError(f"model card: {exc}") from None


def make_card(model_id: str, preset: str, *, model_type: str = "unconditional", prediction_type: str = "epsilon",
              geometry: CubeGeometry = DEFAULT_GEOMETRY, **fields: Any) -> ModelCard:
    """A card with the defaults above (1,000-step linear DDPM schedule, 30 inference steps, threshold 0)."""
    return ModelCard(model_id=model_id, preset=preset, model_type=model_type, prediction_type=prediction_type,
                     geometry=geometry.to_dict(), **fields)


def _check_match(unet: UNet2DModel, card: ModelCard, where: str) -> None:
    """Raise :class:`ModelError` when the U-Net's shape does not fit the card's geometry and model type."""
    nz, nx, ny = card.cube_geometry.shape
    cfg = unet.config
    want_in = in_channels_for(card.model_type, nz, card.condition)
    if cfg.in_channels != want_in or cfg.out_channels != nz:
        raise ModelError(f"{where}: U-Net has {cfg.in_channels} input / {cfg.out_channels} output channels, the card "
                         f"({card.model_type}, {nz} height layers) needs {want_in} / {nz}", field="geometry")
    size = cfg.sample_size
    size = (size, size) if isinstance(size, int) else tuple(size)
    if size != (nx, ny):
        raise ModelError(f"{where}: U-Net sample_size {size} does not match the card's cube (x, y) = {(nx, ny)}",
                         field="geometry")


def save_model(path: str | Path, unet: UNet2DModel, card: ModelCard) -> Path:
    """Write ``unet`` (config.json + safetensors) and ``card`` to directory ``path``; returns the path."""
    _check_match(unet, card, "save_model")
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    unet.save_pretrained(out, safe_serialization=True)
    write_card(out, card)
    return out


def write_card(path: str | Path, card: ModelCard) -> Path:
    """Write ``card`` as model directory ``path``'s card, atomically (a reader never sees half a card)."""
    out = Path(path)
    tmp = out / (CARD_FILE + ".tmp")
    tmp.write_text(json.dumps(card.to_dict(), indent=1, sort_keys=True) + "\n")
    tmp.replace(out / CARD_FILE)
    return out / CARD_FILE


def read_card(path: str | Path) -> ModelCard:
    """Read and validate the model card of model directory ``path``."""
    p = Path(path)
    if not p.is_dir():
        raise ModelError(f"model directory {str(p)!r} does not exist or is not a directory", field="model")
    card_path = p / CARD_FILE
    if not card_path.is_file():
        raise ModelError(f"model directory {str(p)!r} has no model card {CARD_FILE}", field="model")
    try:
        raw = json.loads(card_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"model card {str(card_path)!r} is not readable JSON: {exc}", field="model") from None
    return ModelCard.from_dict(raw)


def load_model(path: str | Path, *, device: str | torch.device = "cpu",
               dtype: torch.dtype | None = None) -> tuple[UNet2DModel, ModelCard]:
    """Load a model directory offline: ``(unet in eval mode on device, card)``.

    Raises :class:`ModelError` on a missing directory, card, config or weights file, on weights that do not
    fit the config, or on a U-Net whose shape does not fit the card.
    """
    card = read_card(path)
    p = Path(path)
    for name in ("config.json", WEIGHTS_FILE):
        if not (p / name).is_file():
            raise ModelError(f"model directory {str(p)!r} has no {name} (a diffusers save_pretrained layout with "
                             f"safetensors weights is expected)", field="model")
    from diffusers import UNet2DModel

    try:
        # low_cpu_mem_usage needs accelerate, which the server does not require
        unet = UNet2DModel.from_pretrained(p, local_files_only=True, use_safetensors=True, low_cpu_mem_usage=False,
                                           torch_dtype=dtype)
    except (OSError, ValueError, RuntimeError, KeyError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelError(f"cannot load the U-Net from {str(p)!r}: {first}", field="model") from None
    _check_match(unet, card, f"model directory {str(p)!r}")
    unet.eval()
    unet.to(device=device)
    return unet, card


def make_scheduler(sampler: str, card: ModelCard) -> SchedulerMixin:
    """A fresh scheduler for one batch (``set_timesteps`` mutates it, so never share one).

    ``"ddpm"`` (DDPMScheduler), ``"ddim"`` (DDIMScheduler, eta 0) or ``"dpmsolver"``
    (DPMSolverMultistepScheduler, DPM-Solver++), all on the card's training noise schedule and
    prediction type.
    """
    from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler

    if sampler not in SAMPLERS:
        raise FieldValueError(f"sampler {sampler!r} is not one of {list(SAMPLERS)}", field="sampler")
    if sampler not in card.samplers:
        raise FieldValueError(f"model {card.model_id!r} does not allow sampler {sampler!r} (allowed: "
                              f"{list(card.samplers)})", field="sampler")
    cls: Any = {"ddpm": DDPMScheduler, "ddim": DDIMScheduler, "dpmsolver": DPMSolverMultistepScheduler}[sampler]
    # keep only what this scheduler takes: a card stores a DDPMScheduler config, and diffusers logs a
    # warning for every foreign key on every batch otherwise
    accepted = set(inspect.signature(cls.__init__).parameters) - {"self"}
    cfg = {k: v for k, v in card.scheduler.items() if k in accepted}
    cfg["prediction_type"] = card.prediction_type
    if sampler == "dpmsolver":
        cfg.update(algorithm_type="dpmsolver++", solver_order=2)
    return cls.from_config(cfg)
