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
        def number(v: object) -> bool:
            return isinstance(v, int | float)

        def budget(v: float | None, lo: float, hi: float, lo_open: bool) -> bool:
            return v is None or (number(v) and (lo < v if lo_open else lo <= v) and v <= hi)

        rules = [
            ("max_batch_samples", isinstance(self.max_batch_samples, int) and self.max_batch_samples >= 1,
             "must be an int >= 1"),
            ("max_wait_s", number(self.max_wait_s) and 0 <= self.max_wait_s <= 60, "must lie in [0, 60] s"),
            ("max_queue_samples", isinstance(self.max_queue_samples, int) and self.max_queue_samples >= 1,
             "must be an int >= 1"),
            ("wait_fraction", number(self.wait_fraction) and 0 <= self.wait_fraction <= 1, "must lie in [0, 1]"),
            ("active_window_s", number(self.active_window_s) and 0 <= self.active_window_s <= 3600,
             "must lie in [0, 3600] s"),
            ("latency_budget_s", budget(self.latency_budget_s, 0, 3600, True), "must lie in (0, 3600] s"),
            ("latency_budget_batches", budget(self.latency_budget_batches, 1, 1000, False), "must lie in [1, 1000]"),
        ]
        for name, ok, rule in rules:
            if not ok:
                raise ConfigError(f"{name} {rule}, got {getattr(self, name)!r}", field=name)
        if self.latency_budget_s is not None and self.latency_budget_batches is not None:
            raise ConfigError("give latency_budget_s or latency_budget_batches, not both", field="latency_budget_s")

    @property
    def has_budget(self) -> bool:
        return self.latency_budget_s is not None or self.latency_budget_batches is not None
