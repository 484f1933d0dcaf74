"""Exploration with the robot's map: goal choice, paths on observed free space, prediction-aware gain.

- :mod:`~occdiff.client.explore.navigation`: the plan grid at the robot's height, shortest paths, frontier cells.
- :mod:`~occdiff.client.explore.gain`: gain variants, the layer of predicted cubes, the tapping client.
- :mod:`~occdiff.client.explore.planner`: one planner step (goal and path), :class:`ExploreConfig`.
- :mod:`~occdiff.client.explore.loop`: the exploration loop around :class:`~occdiff.client.robot.RobotLoop`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from occdiff.client.explore.gain import GAIN_VARIANTS, GainVariant, PredictionLayer, PredictionTap

if TYPE_CHECKING:
    from occdiff.client.explore.loop import Explorer, ExploreRecord
    from occdiff.client.explore.planner import ExploreConfig, Planner, PlanStep

__all__ = ["GAIN_VARIANTS", "ExploreConfig", "ExploreRecord", "Explorer", "GainVariant", "PlanStep", "Planner",
           "PredictionLayer", "PredictionTap"]

# the planner and the loop import numba and scipy: loaded on first use, so that the command line's parser
# (which lists the gain variants) stays light
_LAZY = {"Explorer": "loop", "ExploreRecord": "loop", "ExploreConfig": "planner", "Planner": "planner",
         "PlanStep": "planner"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
