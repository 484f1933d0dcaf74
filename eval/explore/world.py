"""A simulated building for exploration: where the robot starts, its LiDAR, and the ground truth used for
collisions and scoring only (the planner never sees it).

Coverage: the *explorable volume* is every free truth voxel from just above the floor up to
``coverage_top`` metres over the plan cells of the building the robot can reach (the connected part of
``world.free_2d`` around the start: rooms behind closed doors are not counted) that connects to the
robot's own space (not the inside of a cabinet); coverage is the share of it the map has observed (free
or occupied in the sensor view). Collisions: an occupied truth voxel inside the robot's body (a
disc of ``robot_radius`` from just above the floor to the top of the body), anywhere along a move, or no
floor under the robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from occdiff.client.mapping import OccupancyMap
from occdiff.shared.cube import UNKNOWN
from occdiff.shared.errors import ConfigError
from occdiff.sim.lidar import Lidar
from occdiff.sim.world import World

__all__ = ["HELDOUT_SEEDS", "VALIDATION_SEEDS", "ExploreWorld", "explore_world", "world_names"]

F64 = npt.NDArray[np.float64]

# procedural buildings of this evaluation: seeds no dataset of the project trains on (data sets use
# world_seed(0 | 1, w); the paper's held-out buildings 990_000_000 + 0..99)
HELDOUT_SEEDS = tuple(990_001_000 + i for i in range(8))
# buildings to choose exploration settings on, so that the held-out ones are run only to report
VALIDATION_SEEDS = tuple(990_002_000 + i for i in range(16))


def world_names(spec: str) -> list[str]:
    """``"heldout8,env1,env2"`` style lists: ``heldoutN`` expands to the first N :data:`HELDOUT_SEEDS`,
    ``valN`` to the first N :data:`VALIDATION_SEEDS`."""
    out: list[str] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        for prefix, seeds in (("heldout", HELDOUT_SEEDS), ("val", VALIDATION_SEEDS)):
            if part.startswith(prefix):
                count = part[len(prefix):] or str(len(seeds))
                if not count.isdigit() or not 1 <= int(count) <= len(seeds):
                    raise ConfigError(f"{part!r}: {prefix}N takes N from 1 to {len(seeds)}", field="worlds")
                out += [str(s) for s in seeds[:int(count)]]
                break
        else:
            out.append(part)
    return out


@dataclass
class ExploreWorld:
    """One building set up for exploration (see the module docstring)."""

    world: World
    start: F64  # (x, y, z, yaw)
    lidar: Lidar
    robot_radius: float = 0.3
    body_top: float = 1.3  # metres above the floor
    coverage_top: float = 2.0
    region: npt.NDArray[np.bool_] = field(init=False)  # (nx, ny) plan cells counted
    _box: tuple[tuple[int, int, int], tuple[int, int, int]] = field(init=False)
    _mask: npt.NDArray[np.bool_] = field(init=False)

    def __post_init__(self) -> None:
        w = self.world
        assert w.free_2d is not None
        labels, _ = ndimage.label(w.free_2d)
        c = np.floor(self.start[:2] / w.voxel_size).astype(np.int64) - np.asarray(w.lo[:2])
        lab = labels[c[0], c[1]]
        self.region = labels == lab if lab > 0 else w.free_2d.copy()
        ii, jj = np.nonzero(self.region)
        k0, k1 = self._layer(0.0) + 1, self._layer(self.coverage_top)
        lo = (int(ii.min() + w.lo[0]), int(jj.min() + w.lo[1]), k0)
        shape = (k1 - k0, int(ii.max() - ii.min() + 1), int(jj.max() - jj.min() + 1))
        self._box = (lo, shape)
        # truth-free voxels over the region that connect to the robot's space (not the inside of a cabinet)
        occ = w.occupied_block(lo, (shape[1], shape[2], shape[0]))  # [i, j, k]
        free = ~occ & self.region[ii.min():ii.max() + 1, jj.min():jj.max() + 1, None]
        labels3, _ = ndimage.label(free)
        s = labels3[c[0] - ii.min(), c[1] - jj.min(), self._layer(1.0) - k0]
        self._mask = np.ascontiguousarray((labels3 == s).transpose(2, 0, 1)) if s > 0 else free.transpose(2, 0, 1)

    def _layer(self, z: float) -> int:
        return int(math.floor((float(self.start[2]) + z) / self.world.voxel_size + 1e-9))

    @property
    def explorable_m3(self) -> float:
        return float(self._mask.sum()) * self.world.voxel_size ** 3

    def sense(self, pose: F64) -> tuple[npt.NDArray[np.float32], F64]:
        return self.lidar.scan(self.world, pose)

    def coverage(self, occupancy_map: OccupancyMap) -> tuple[float, float]:
        """``(fraction, observed m^3)`` of the explorable volume the map has observed."""
        lo, shape = self._box
        cut = occupancy_map.cut_box(lo, shape, "sensor")
        seen = int(np.count_nonzero((cut != UNKNOWN) & self._mask))
        total = int(self._mask.sum())
        return seen / max(total, 1), seen * self.world.voxel_size ** 3

    def collides(self, a: F64, b: F64) -> bool:
        """Whether the move from pose ``a`` to pose ``b`` (``(x, y, ...)``) touches an obstacle or leaves the floor."""
        w = self.world
        vs = w.voxel_size
        k0, k1 = self._layer(0.0) + 1, self._layer(self.body_top) + 1
        n = max(2, int(math.ceil(np.hypot(*(b[:2] - a[:2])) / vs)) + 1)
        r = int(math.ceil(self.robot_radius / vs))
        for t in np.linspace(0.0, 1.0, n):
            xy = a[:2] + t * (b[:2] - a[:2])
            c = np.floor(xy / vs).astype(np.int64)
            block = w.occupied_block((int(c[0]) - r, int(c[1]) - r, k0), (2 * r + 1, 2 * r + 1, k1 - k0))
            gi, gj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
            cx = (c[0] + gi + 0.5) * vs - xy[0]
            cy = (c[1] + gj + 0.5) * vs - xy[1]
            disc = np.hypot(cx, cy) <= self.robot_radius
            if (block.any(axis=2) & disc).any():
                return True
            if not w.occupied(np.array([c[0], c[1], self._layer(0.0) - 1])):
                return True
        return False


def explore_world(name: str, *, columns: int = 256, seed: int = 0, mount_height: float = 1.0) -> ExploreWorld:
    """``env1``, ``env2`` or a procedural seed, with its start (the first pose of the world's tour) and a
    64-beam LiDAR of ``columns`` columns whose noise is seeded by ``seed``."""
    from occdiff.sim.buildings import make_world
    from occdiff.sim.trajectory import trajectory

    key: Any = int(name) if name.lstrip("-").isdigit() else name
    world = make_world(key)
    start = trajectory(world, seed=seed)[0].copy()
    lidar = Lidar(beams=64, columns=columns, mount_height=mount_height, max_range=7.0, seed=seed)
    return ExploreWorld(world, start, lidar)
