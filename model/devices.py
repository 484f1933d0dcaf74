"""Where the U-Net runs and with which kernels: device choice, CPU threads, CUDA settings, machine facts.

:func:`prepare_unet` readies a U-Net for batched inference on one device:

- every device: the timestep embedding is computed once per batch instead of once per row. The sampler
  runs every cube of a batch at the same timestep, so the rows are equal anyway; computing one row
  also keeps the small ``(B, C)`` matrix products out of BLAS, whose results depend on ``B`` (GEMV at
  one row, blocked GEMM at more).
- CPU (float32 or bfloat16 weights): convolutions always go through oneDNN and see one memory
  layout, GroupNorm always sees NCHW, and the attention projections run one row at a time. PyTorch
  otherwise picks its native convolution for small single-row inputs, layouts flip between NCHW and
  NHWC with the batch size, the channels-last GroupNorm kernel and BLAS split their work by batch
  size; each changes the bits of a row's result with what else shares its batch. With this, a row's
  result is bitwise independent of its batch companions (tests check it). ``precision="bf16"``
  runs bfloat16 weights channels-last (AMX / AVX-512-BF16 where the CPU has it; see
  ``bench/results/`` for what it gains). Not every CPU can: :func:`bf16_support` probes it.
- CUDA: channels-last weights, optional ``torch.compile``; the sampler runs the U-Net under bf16
  autocast (:attr:`DeviceSettings.autocast_dtype`).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from occdiff.shared.errors import ConfigError, OccdiffError

if TYPE_CHECKING:
    import torch

__all__ = ["BF16_ENV", "DeviceSettings", "Precision", "bf16_support", "configure_threads", "describe_machine",
           "prepare_unet", "resolve_precision", "select_device"]

BF16_ENV = "OCCDIFF_CPU_BF16"
"""``OCCDIFF_CPU_BF16=0`` makes :func:`bf16_support` report no bf16 on the CPU whatever the probe finds (to
exercise the fp32-only path on any machine); ``1`` skips the probe and claims support."""


def select_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` picks CUDA when available, else CPU; ``"cpu"``, ``"cuda"``, ``"cuda:N"`` are checked."""
    import torch

    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise OccdiffError(f"unknown device {device!r}: {exc}", field="device") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise OccdiffError(f"device {device!r} asked for, but CUDA is not available here", field="device")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise OccdiffError(f"device {device!r}: only {torch.cuda.device_count()} CUDA device(s)", field="device")
    elif dev.type != "cpu":
        raise OccdiffError(f"device {device!r}: only cpu and cuda are supported", field="device")
    return dev


def configure_threads(threads: int | None) -> int:
    """Set torch's intra-op CPU thread count (``None`` keeps the current one); returns the count in use."""
    import torch

    if threads is not None:
        if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
            raise OccdiffError(f"threads must be a positive int, got {threads!r}", field="threads")
        torch.set_num_threads(threads)
    return int(torch.get_num_threads())


Precision = Literal["fp32", "bf16"]

_BF16_PROBE: dict[str, tuple[bool, str]] = {}


def bf16_support(device: torch.device, environ: Mapping[str, str] | None = None) -> tuple[bool, str]:
    """Whether the U-Net can run in bfloat16 on ``device``, and why not when it cannot.

    CUDA asks the driver. On a CPU the answer is a probe, never the CPU's name: one tiny bfloat16
    convolution through oneDNN (the kernel the bf16 U-Net uses), a linear layer and a GroupNorm. oneDNN
    refuses bf16 convolutions on CPUs without AVX-512 (BW/VL/DQ) or AVX-NE-CONVERT with a
    ``RuntimeError``; the probe turns that into ``(False, reason)``. The result is cached per device type;
    :data:`BF16_ENV` overrides it.
    """
    import torch

    env = os.environ if environ is None else environ
    if device.type == "cuda":
        ok = bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
        return ok, "" if ok else "this CUDA device has no bfloat16 support"
    forced = env.get(BF16_ENV, "").strip().lower()
    if forced in ("0", "no", "off", "false"):
        return False, f"bfloat16 on the CPU is switched off ({BF16_ENV}={env.get(BF16_ENV)})"
    if forced in ("1", "yes", "on", "true"):
        return True, ""
    if "cpu" not in _BF16_PROBE:
        _BF16_PROBE["cpu"] = _probe_cpu_bf16()
    return _BF16_PROBE["cpu"]


def _probe_cpu_bf16() -> tuple[bool, str]:
    import torch

    if not torch.backends.mkldnn.is_available():
        return False, "this torch build has no oneDNN (mkldnn), which the bf16 CPU path needs"
    try:
        with torch.inference_mode():
            x = torch.ones(1, 4, 6, 6, dtype=torch.bfloat16).contiguous(memory_format=torch.channels_last)
            w = torch.ones(4, 4, 3, 3, dtype=torch.bfloat16).contiguous(memory_format=torch.channels_last)
            y = torch.mkldnn_convolution(x, w, None, [1, 1], [1, 1], [1, 1], 1)
            y = torch.nn.functional.group_norm(y, 2)
            y = torch.nn.functional.linear(y.flatten(1)[:, :8], torch.ones(3, 8, dtype=torch.bfloat16))
            ok = bool(torch.isfinite(y.float()).all())
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return False, f"this CPU cannot run bfloat16 convolutions ({first})"
    return (True, "") if ok else (False, "a bfloat16 probe convolution gave non-finite values on this CPU")


def resolve_precision(device: torch.device, precision: str | None) -> Precision:
    """The precision to run: ``None`` / ``"auto"`` picks bf16 on a CUDA device that supports it, else fp32
    (never what the device cannot run); ``"bf16"`` where the device cannot run it raises
    :class:`~occdiff.shared.errors.ConfigError` with the reason."""
    if precision in (None, "auto"):
        return "bf16" if device.type == "cuda" and bf16_support(device)[0] else "fp32"
    if precision not in ("fp32", "bf16"):
        raise ConfigError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}", field="precision")
    if precision == "bf16":
        ok, why = bf16_support(device)
        if not ok:
            raise ConfigError(f"--precision bf16 cannot run on {device}: {why}; use --precision fp32 (or auto)",
                              field="precision")
    return precision  # type: ignore[return-value]


@dataclass(frozen=True)
class DeviceSettings:
    """How the sampler runs the U-Net on :attr:`device`.

    Attributes:
        device: where weights, masks and noise live.
        dtype: dtype of the U-Net's weights and inputs (the sampler's own arithmetic stays float32).
        autocast_dtype: dtype of autocast around the U-Net call (``None``: no autocast).
        channels_last: feed the U-Net NHWC tensors.
    """

    device: torch.device
    dtype: torch.dtype | None = None
    autocast_dtype: torch.dtype | None = None
    channels_last: bool = False

    @property
    def precision(self) -> Precision:
        """``"bf16"`` when the U-Net runs in bfloat16 (cast weights or autocast), else ``"fp32"``."""
        import torch

        return "bf16" if torch.bfloat16 in (self.dtype, self.autocast_dtype) else "fp32"

    @classmethod
    def for_device(cls, device: torch.device, *, precision: Precision | None = None,
                   channels_last: bool | None = None) -> DeviceSettings:
        """Defaults: bf16 autocast and channels-last on CUDA (where supported); float32 NCHW on CPU.

        ``precision="bf16"`` on CPU casts the weights to bfloat16 (oneDNN runs them on AMX/AVX-512-BF16
        where the CPU has it; autocast would re-cast every weight on every call) and defaults to
        channels-last, which oneDNN's bf16 convolutions prefer (float32 gains nothing from it). A precision
        the device cannot run raises :class:`~occdiff.shared.errors.ConfigError` (:func:`resolve_precision`).
        """
        import torch

        cuda = device.type == "cuda"
        bf16 = resolve_precision(device, precision) == "bf16"
        return cls(device=device,
                   dtype=torch.bfloat16 if bf16 and not cuda else torch.float32,
                   autocast_dtype=torch.bfloat16 if bf16 and cuda else None,
                   channels_last=(cuda or bf16) if channels_last is None else channels_last)


def _shared_timestep_embedding(unet: torch.nn.Module) -> None:
    # UNet2DModel broadcasts the timestep to (B,) before embedding it; keep one row, which the
    # resnets' `hidden + temb[:, :, None, None]` broadcasts back over the batch.
    if getattr(unet, "_occdiff_shared_timestep", False):
        return
    # Only without autograd: a training step (grad on) gives every row its own timestep.
    import torch

    def one_row(_m: torch.nn.Module, _i: Any, out: torch.Tensor) -> torch.Tensor | None:
        return None if torch.is_grad_enabled() else out[:1]

    unet.time_proj.register_forward_hook(one_row)
    unet._occdiff_shared_timestep = True  # type: ignore[assignment]


def _batch_invariant_cpu_kernels(unet: torch.nn.Module, memory_format: torch.memory_format) -> None:
    import torch

    if getattr(unet, "_occdiff_invariant_cpu", False) or not torch.backends.mkldnn.is_available():
        return

    def contiguous_input(_m: torch.nn.Module, args: tuple[Any, ...]) -> tuple[Any, ...] | None:
        if torch.is_grad_enabled():
            return None
        x = args[0]
        x = x.contiguous(memory_format=memory_format) if x.dim() == 4 else x.contiguous()
        return (x, *args[1:])

    def nchw_input(_m: torch.nn.Module, args: tuple[Any, ...]) -> tuple[Any, ...] | None:
        # GroupNorm's channels-last CPU kernel splits its reductions by batch size; the NCHW one does not
        return None if torch.is_grad_enabled() else (args[0].contiguous(), *args[1:])

    for m in unet.modules():
        if isinstance(m, torch.nn.Conv2d) and m.padding_mode == "zeros" and not isinstance(m.padding, str):
            pointwise = (m.kernel_size == (1, 1) and m.stride == (1, 1) and m.padding == (0, 0)
                         and m.dilation == (1, 1) and m.groups == 1)

            def forward(x: torch.Tensor, m: torch.nn.Conv2d = m, plain: Any = m.forward,
                        pointwise: bool = pointwise) -> torch.Tensor:
                if torch.is_grad_enabled() or x.dtype != m.weight.dtype or torch.is_autocast_enabled("cpu"):
                    return plain(x)
                if pointwise and x.dtype == torch.float32:
                    # one GEMM per row (what PyTorch picks for 1x1 at small batches): invariant and cheaper
                    return torch.ops.aten.thnn_conv2d(x.contiguous(), m.weight, [1, 1], m.bias, [1, 1], [0, 0])
                return torch.mkldnn_convolution(x, m.weight, m.bias, m.padding, m.stride, m.dilation, m.groups)

            m.forward = forward  # type: ignore[method-assign]
            m.register_forward_pre_hook(contiguous_input)
        elif isinstance(m, torch.nn.GroupNorm):
            m.register_forward_pre_hook(nchw_input)
        elif isinstance(m, torch.nn.Linear):
            # attention projections see (B, tokens, C): one product per row keeps BLAS's blocking
            # independent of B
            def linear(x: torch.Tensor, m: torch.nn.Linear = m, plain: Any = m.forward) -> torch.Tensor:
                if torch.is_grad_enabled() or x.dim() != 3 or x.shape[0] == 1:
                    return plain(x)
                return torch.cat([plain(x[i:i + 1]) for i in range(x.shape[0])])

            m.forward = linear  # type: ignore[method-assign]
    unet._occdiff_invariant_cpu = True  # type: ignore[assignment]


def prepare_unet(unet: torch.nn.Module, settings: DeviceSettings, *, compile: bool = False) -> torch.nn.Module:
    """Move ``unet`` to the device in eval mode with the kernel choices above; returns the module to call
    (the compiled one when ``compile``).

    Modifies ``unet`` in place (unless it must be cast to another dtype, then a copy): hooks that act only while autograd is off (the sampler runs under
    ``torch.inference_mode``) and assume one timestep for the whole batch, as the sampler does. A model
    still being trained may be passed: with grad enabled it computes exactly as before.
    """
    import torch

    if settings.dtype is not None and next(unet.parameters()).dtype != settings.dtype:
        unet = copy.deepcopy(unet)  # a cast copy: the caller's weights keep their dtype
        # torch's own Module.to: diffusers' override logs a float32-modules warning this U-Net has no use for
        torch.nn.Module.to(unet, dtype=settings.dtype)
    unet.eval()
    unet.to(settings.device)
    fmt = torch.channels_last if settings.channels_last else torch.contiguous_format
    unet.to(memory_format=fmt)
    _shared_timestep_embedding(unet)
    if settings.device.type == "cpu" and settings.autocast_dtype is None and not compile:
        # (torch.compile cannot trace mkldnn_convolution, and Inductor picks its own kernels anyway:
        # a compiled CPU U-Net is not bitwise batch-invariant)
        _batch_invariant_cpu_kernels(unet, fmt)
    if compile:
        # default dynamic=None: the first batch size compiles static, the next one recompiles with a
        # dynamic batch dimension, after which no size compiles again
        return torch.compile(unet)  # type: ignore[return-value]
    return unet


def describe_machine(device: torch.device | None = None) -> dict[str, Any]:
    """:func:`occdiff.shared.machine.describe_machine` with torch's side: its threads, CUDA and the device
    (the GPU's name on one), for benchmark records."""
    import torch

    from occdiff.shared.machine import describe_machine as machine

    info = machine(libraries=("torch", "diffusers"))
    info.update(torch_threads=torch.get_num_threads(), cuda_available=torch.cuda.is_available())
    if device is not None:
        info["device"] = str(device)
        if device.type == "cuda":
            info["gpu"] = torch.cuda.get_device_name(device)
            info["cuda"] = torch.version.cuda
    return info
