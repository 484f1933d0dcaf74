"""Log-odds math as free functions, with OctoMap's float32 semantics.

OctoMap keeps every voxel's occupancy as a float32 log-odds ``l = log(p / (1 - p))``; a measurement
adds its own log-odds and the result is clamped to ``[l_min, l_max]`` (an update that would push a
voxel already at a bound further out is a no-op, which is the same thing). A voxel is occupied when
``lo >= l_threshold``. These functions are the reference the numba kernels must agree with bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import ConfigError

__all__ = ["clamped_add", "is_occupied", "log_odds", "probability"]

F32 = npt.NDArray[np.float32]


def log_odds(p: float, *, field: str = "p") -> np.float32:
    """``log(p / (1 - p))`` rounded to float32 the way OctoMap's ``logodds()`` does.

    Raises :class:`ConfigError` (a ``ValueError``) unless ``0 < p < 1``.
    """
    if not (isinstance(p, float | int) and not isinstance(p, bool) and math.isfinite(p) and 0.0 < p < 1.0):
        raise ConfigError(f"{field} must be a probability strictly between 0 and 1, got {p!r}", field=field)
    return np.float32(math.log(p / (1.0 - p)))


def probability(lo: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Inverse of :func:`log_odds`: ``1 - 1 / (1 + exp(lo))``, elementwise, float64."""
    x = np.asarray(lo, dtype=np.float64)
    return 1.0 - 1.0 / (1.0 + np.exp(x))


def clamped_add(lo: npt.ArrayLike, update: float | np.float32, l_min: float | np.float32,
                l_max: float | np.float32) -> F32:
    """One OctoMap update: ``clip(lo + update, l_min, l_max)`` in float32, elementwise."""
    x = np.asarray(lo, dtype=np.float32) + np.float32(update)
    return np.minimum(np.maximum(x, np.float32(l_min)), np.float32(l_max)).astype(np.float32, copy=False)


def is_occupied(lo: npt.ArrayLike, l_threshold: float | np.float32) -> npt.NDArray[np.bool_]:
    """OctoMap's ``isNodeOccupied``: ``lo >= l_threshold``."""
    return np.asarray(lo, dtype=np.float32) >= np.float32(l_threshold)
