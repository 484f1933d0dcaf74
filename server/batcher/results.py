"""What the batcher hands out: a request's :class:`BatchResult`, and to an observer (metrics) a
:class:`BatchReport` per engine batch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["BatchObserver", "BatchReport", "BatchResult"]


@dataclass(frozen=True)
class BatchResult:
    """One request's answer. ``occupied`` is ``(n_samples, z, x, y)`` bool; times in seconds;
    ``probability`` ``(z, x, y)`` float32 when the job asked for it."""

    occupied: npt.NDArray[np.bool_]
    queued_s: float
    compute_s: float
    batch_samples: int
    batch_requests: int
    steps: int
    sampler: str
    probability: npt.NDArray[np.float32] | None = None


@dataclass(frozen=True)
class BatchReport:
    """What the observer hears after each engine batch (times in seconds)."""

    requests: int
    samples: int
    compute_s: float
    queued_s: tuple[float, ...]
    sampler: str
    steps: int
    failed: bool


class BatchObserver:
    """Hooks for metrics; the default does nothing. Called from the worker thread, outside the lock."""

    def on_batch(self, report: BatchReport) -> None:
        pass

    def on_queue(self, requests: int, samples: int) -> None:
        pass

    def on_batch_start(self, requests: int, samples: int) -> None:
        """A batch of ``requests`` / ``samples`` entered the engine (``on_batch`` follows when it ends)."""

    def on_dropped(self, reason: str, count: int) -> None:
        """``reason``: ``"deadline_exceeded"``, ``"overloaded"`` (evicted) or ``"shutting_down"``."""
