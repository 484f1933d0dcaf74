"""How the batcher trades latency for throughput: :class:`BatchPolicy`."""

from __future__ import annotations

from dataclasses import dataclass

from occdiff.shared.errors import ConfigError

__all__ = ["BatchPolicy"]


@dataclass(frozen=True)
class BatchPolicy:
    """How the batcher trades latency for throughput.

    Attributes:
        max_batch_samples: samples per engine batch (a single bigger request still runs, alone).
        max_wait_s: longest wait, seconds from the oldest queued request, for a batch to fill.
        max_queue_samples: queued (not yet running) samples before new work is shed.
        early_start: start at once, without waiting, when every active robot (one that sent at least two
            requests, the last within ``active_window_s`` or 3 batch durations) has a request queued.
        active_window_s: seconds a robot counts as active after its last request.
        wait_fraction: with early start, while active robots have nothing queued, a batch starts no
            sooner than this fraction of the recent batch compute time after the engine became free.
        latency_budget_s: if set, shed (:class:`Overloaded`) a request that the cost model expects could
            not be answered within this many seconds of its arrival, or whose admission would push an
            already queued request past its own budget. None: admit by ``max_queue_samples`` alone.
        latency_budget_batches: the budget instead as a multiple of the cost model's time for one full
            batch (``max_batch_samples``) at the request's steps; give at most one of the two.
    """

    max_batch_samples: int = 8
    max_wait_s: float = 0.010
    max_queue_samples: int = 8
    early_start: bool = True
    active_window_s: float = 5.0
    wait_fraction: float = 0.05
    latency_budget_s: float | None = None
    latency_budget_batches: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.max_batch_samples, int) and self.max_batch_samples >= 1):
            raise ConfigError(f"max_batch_samples must be an int >= 1, got {self.max_batch_samples!r}",
                              field="max_batch_samples")
        if not (isinstance(self.max_wait_s, int | float) and 0 <= self.max_wait_s <= 60):
            raise ConfigError(f"max_wait_s must lie in [0, 60] s, got {self.max_wait_s!r}",
                              field="max_wait_s")
        if not (isinstance(self.max_queue_samples, int) and self.max_queue_samples >= 1):
            raise ConfigError(f"max_queue_samples must be an int >= 1, got {self.max_queue_samples!r}",
                              field="max_queue_samples")
        if not (isinstance(self.wait_fraction, int | float) and 0 <= self.wait_fraction <= 1):
            raise ConfigError(f"wait_fraction must lie in [0, 1], got {self.wait_fraction!r}",
                              field="wait_fraction")
        if not (isinstance(self.active_window_s, int | float) and 0 <= self.active_window_s <= 3600):
            raise ConfigError(f"active_window_s must lie in [0, 3600] s, got {self.active_window_s!r}",
                              field="active_window_s")
        if self.latency_budget_s is not None and not (
                isinstance(self.latency_budget_s, int | float) and 0 < self.latency_budget_s <= 3600):
            raise ConfigError(f"latency_budget_s must lie in (0, 3600] s, got {self.latency_budget_s!r}",
                              field="latency_budget_s")
        if self.latency_budget_batches is not None and not (
                isinstance(self.latency_budget_batches, int | float) and 1 <= self.latency_budget_batches <= 1000):
            raise ConfigError(f"latency_budget_batches must lie in [1, 1000], got {self.latency_budget_batches!r}",
                              field="latency_budget_batches")
        if self.latency_budget_s is not None and self.latency_budget_batches is not None:
            raise ConfigError("give latency_budget_s or latency_budget_batches, not both",
                              field="latency_budget_s")

    @property
    def has_budget(self) -> bool:
        return self.latency_budget_s is not None or self.latency_budget_batches is not None
