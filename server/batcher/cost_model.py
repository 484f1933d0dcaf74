"""The cost model behind the latency budget: seconds an engine batch takes, learned online."""

from __future__ import annotations

from occdiff.shared.errors import ConfigError

__all__ = ["BatchCostModel"]


class BatchCostModel:
    """Seconds an engine batch takes, learned from the batches computed so far.

    Keeps an exponential moving average of seconds per diffusion step for each batch size (samples)
    seen. :meth:`estimate` interpolates linearly between the sizes seen, holds the smallest size's time
    below it and scales the largest size's time in proportion above it (an upper bound: batching never
    makes a sample dearer), then multiplies by the steps. Not thread-safe; the batcher calls it under
    its lock.
    """

    def __init__(self, smoothing: float = 0.3) -> None:
        if not 0 < smoothing <= 1:
            raise ConfigError(f"smoothing must lie in (0, 1], got {smoothing!r}", field="smoothing")
        self._alpha = smoothing
        self._per_step: dict[int, float] = {}

    def observe(self, samples: int, steps: int, compute_s: float) -> None:
        """Record one batch of ``samples`` samples and ``steps`` steps that took ``compute_s`` seconds."""
        if samples < 1 or steps < 1 or not (compute_s >= 0 and compute_s < float("inf")):
            return
        per = compute_s / steps
        old = self._per_step.get(samples)
        self._per_step[samples] = per if old is None else (1 - self._alpha) * old + self._alpha * per

    @property
    def ready(self) -> bool:
        return bool(self._per_step)

    def estimate(self, samples: int, steps: int) -> float | None:
        """Expected seconds for a batch of ``samples`` samples at ``steps`` steps; None before any batch."""
        if not self._per_step or samples < 1:
            return None
        sizes = sorted(self._per_step)
        if samples in self._per_step:
            per = self._per_step[samples]
        elif samples < sizes[0]:
            per = self._per_step[sizes[0]]
        elif samples > sizes[-1]:
            per = self._per_step[sizes[-1]] * samples / sizes[-1]
        else:
            hi = next(m for m in sizes if m > samples)
            lo = max(m for m in sizes if m < samples)
            w = (samples - lo) / (hi - lo)
            per = (1 - w) * self._per_step[lo] + w * self._per_step[hi]
        return per * steps

    def batches_s(self, samples: int, steps: int, cap: int) -> float | None:
        """Expected seconds to compute ``samples`` queued samples of one group in batches of ``cap``."""
        if samples <= 0:
            return 0.0
        full, rest = divmod(samples, cap)
        t_full = self.estimate(cap, steps) if full else 0.0
        t_rest = self.estimate(rest, steps) if rest else 0.0
        if t_full is None or t_rest is None:
            return None
        return full * t_full + t_rest
