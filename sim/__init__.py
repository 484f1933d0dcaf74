"""occdiff.sim: procedural worlds, map loaders, simulated LiDAR, trajectories and datasets.

Modules (each documents its frames and shapes):

- :mod:`~occdiff.sim.world`: ``World``, surface occupancy on the 0.1 m lattice in sparse chunks;
  ``world.occupied(ijk)``, ``world.cube(origin, geometry)`` (truth ternary), ``world.bounds``.
- :mod:`~occdiff.sim.buildings`: ``make_world("env1" | "env2" | seed)``, procedural buildings.
- :mod:`~occdiff.sim.loaders`: ``load_world(path)`` for OctoMap ``.bt``/``.ot``, PCD, PLY.
- :mod:`~occdiff.sim.lidar`: ``Lidar(...).scan(world, pose) -> (points, origin)``, OS1-64-like.
- :mod:`~occdiff.sim.raycast`: the exact numba voxel traversal behind it.
- :mod:`~occdiff.sim.trajectory`: ``trajectory(world) -> (N, 4)`` poses ``x, y, z, yaw``.
- :mod:`~occdiff.sim.observe`: ``Observer``, the simulator's ray-carving map for datasets.
- :mod:`~occdiff.sim.dataset`: shards, ``load_split``, ``iter_shards``, ``augment``, ``generate``;
  ``occdiff data generate`` (:mod:`~occdiff.sim.data_cli`).

The names above are importable from ``occdiff.sim`` directly; they load on first use, so importing the
package costs nothing.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["Lidar", "Observer", "World", "augment", "iter_shards", "load_split", "load_world", "make_world",
           "trajectory"]

_WHERE = {"Lidar": "lidar", "Observer": "observe", "World": "world", "augment": "dataset",
          "iter_shards": "shards", "load_split": "dataset", "load_world": "loaders", "make_world": "buildings",
          "trajectory": "trajectory"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"occdiff.sim.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'occdiff.sim' has no attribute {name!r}")
