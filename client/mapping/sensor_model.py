"""The two inverse sensor models of the map: the LiDAR's and the diffusion model's (Eq. 2).

:class:`SensorModel` holds OctoMap's parameters (defaults are OctoMap's: hit 0.7, miss 0.4, clamping
0.1192 / 0.971, threshold 0.5). :class:`PredictionModel` holds ``P(m | d)`` for a voxel a predicted
sample calls occupied or free, the prior ``P(m)`` and the bounds a prediction may push an unobserved
voxel to. Both keep probabilities as the saved configuration and expose float32 log-odds getters,
like OctoMap does.

Default prediction values, and why (the paper leaves them to the user, asking only that
``P(m | d) < P(m | z)`` for occupied):

- ``p_occupied = 0.55`` and ``p_free = 0.45``: +/-0.20 in log-odds, a quarter of a sensor hit
  (+0.85) and half a sensor miss (-0.41), so the LiDAR always outweighs a sample. Equal magnitudes
  make several samples of one pose a majority vote (occupied iff more samples say occupied than free),
  which is what "the merged map filters out unlikely voxel predictions" (paper, Fig. 4) needs: the
  models here predict occupied voxels at low precision (docs/training.md, "Earlier model-type
  comparison"), and a one-in-three vote would keep their speckle.
- ``clamp = (0.3, 0.7)``: a voxel only predictions have touched never gets surer than one sensor hit
  would make it, so repeated predictions cannot build up a belief the sensor then needs many scans
  to undo: one hit turns a fully predicted-free voxel occupied, three misses turn a fully
  predicted-occupied voxel free (paper, III-C: an observed voxel "will more quickly be updated to
  reflect the occupancy observed by sensor").
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, overload

import numpy as np

from occdiff.client.checks import check_fields, positive, setting
from occdiff.client.mapping.log_odds import log_odds
from occdiff.shared.errors import ConfigError

__all__ = ["PredictionModel", "SensorModel"]


def _probability(default: float) -> Any:
    """A field that must be a probability strictly between 0 and 1 (:func:`log_odds` raises with the
    field's name)."""
    def check(name: str, value: Any) -> None:
        log_odds(value, field=name)

    return setting(default, check=check)


class _LogOddsOf:
    """A read-only attribute of a model: the float32 log-odds (:func:`log_odds`) of its probability
    field ``name``, computed on each access."""

    def __init__(self, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, obj: None, owner: type | None = None) -> _LogOddsOf: ...

    @overload
    def __get__(self, obj: object, owner: type | None = None) -> np.float32: ...

    def __get__(self, obj: object, owner: type | None = None) -> _LogOddsOf | np.float32:
        if obj is None:
            return self
        p: float = getattr(obj, self.name)
        return log_odds(p)


@dataclass(frozen=True)
class SensorModel:
    """OctoMap's sensor update parameters (probabilities) and the default ray length limit.

    Attributes:
        prob_hit: ``P(m | z)`` for the voxel a beam ends in.
        prob_miss: ``P(m | z)`` for the voxels a beam passes through.
        clamp_min, clamp_max: probability bounds of any voxel's belief.
        occupancy_threshold: a voxel is occupied when its probability is at least this.
        max_range: metres; beams longer than this are cut there and leave no hit (OctoMap's
            ``maxrange``); ``None`` keeps every beam whole.
    """

    prob_hit: float = _probability(0.7)
    prob_miss: float = _probability(0.4)
    clamp_min: float = _probability(0.1192)
    clamp_max: float = _probability(0.971)
    occupancy_threshold: float = _probability(0.5)
    max_range: float | None = positive(None, optional=True)

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.prob_miss < 0.5 < self.prob_hit:
            raise ConfigError(f"need prob_miss < 0.5 < prob_hit, got {self.prob_miss} and {self.prob_hit}",
                                field="prob_hit")
        if not self.clamp_min < self.occupancy_threshold < self.clamp_max:
            raise ConfigError("need clamp_min < occupancy_threshold < clamp_max, got "
                                f"{self.clamp_min}, {self.occupancy_threshold}, {self.clamp_max}", field="clamp_min")

    hit_log = _LogOddsOf("prob_hit")
    miss_log = _LogOddsOf("prob_miss")
    clamp_min_log = _LogOddsOf("clamp_min")
    clamp_max_log = _LogOddsOf("clamp_max")
    threshold_log = _LogOddsOf("occupancy_threshold")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SensorModel:
        return cls(**d)


@dataclass(frozen=True)
class PredictionModel:
    """Eq. 2's prediction branch: what one predicted sample does to a never-observed voxel.

    Each sample adds ``logit(p_occupied) - logit(prior)`` where it predicts occupied and
    ``logit(p_free) - logit(prior)`` where it predicts free, clamped to ``[clamp_min, clamp_max]``
    after every sample. See the module docstring for the defaults.

    Attributes:
        p_occupied: ``P(m | d)`` where a sample predicts occupied.
        p_free: ``P(m | d)`` where a sample predicts free.
        prior: ``P(m)``; 0.5 is OctoMap's (a voxel no one has touched has log-odds 0).
        clamp_min, clamp_max: probability bounds for voxels only predictions have touched; they must
            lie within the sensor's clamping bounds.
    """

    p_occupied: float = _probability(0.55)
    p_free: float = _probability(0.45)
    prior: float = _probability(0.5)
    clamp_min: float = _probability(0.3)
    clamp_max: float = _probability(0.7)

    def __post_init__(self) -> None:
        check_fields(self)
        if not self.p_free < self.prior < self.p_occupied:
            raise ConfigError("need p_free < prior < p_occupied (a predicted free voxel must become less "
                                f"likely occupied), got {self.p_free}, {self.prior}, {self.p_occupied}",
                                field="p_occupied")
        if not self.clamp_min < 0.5 < self.clamp_max:
            raise ConfigError(f"need clamp_min < 0.5 < clamp_max, got {self.clamp_min}, {self.clamp_max}",
                                field="clamp_min")

    @property
    def occupied_increment(self) -> np.float32:
        """Log-odds a sample adds where it predicts occupied: ``logit(p_occupied) - logit(prior)``."""
        return np.float32(log_odds(self.p_occupied) - log_odds(self.prior))

    @property
    def free_increment(self) -> np.float32:
        """Log-odds a sample adds where it predicts free: ``logit(p_free) - logit(prior)``."""
        return np.float32(log_odds(self.p_free) - log_odds(self.prior))

    clamp_min_log = _LogOddsOf("clamp_min")
    clamp_max_log = _LogOddsOf("clamp_max")

    def check_within(self, sensor: SensorModel) -> None:
        """Raise unless the prediction bounds lie inside the sensor's clamping bounds."""
        if self.clamp_min < sensor.clamp_min or self.clamp_max > sensor.clamp_max:
            raise ConfigError(f"prediction clamp [{self.clamp_min}, {self.clamp_max}] must lie inside the "
                                f"sensor clamp [{sensor.clamp_min}, {sensor.clamp_max}]", field="clamp_min")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PredictionModel:
        return cls(**d)
