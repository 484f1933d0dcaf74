"""A simulated spinning LiDAR modelled on the paper's Ouster OS1-64.

64 beams x 1024 columns per revolution (the OS1's 1024x10 mode; 512 and 2048 also exist). Vertical field
of view: **±22.5°, beams evenly spaced** — the OS1-64 (Rev 6 and later) datasheet's 45° uniform FOV. The
paper does not name its OS1 revision; the older Gen-1 OS1-64 had ±16.6°, which would see even less of the
floor near the robot. With the sensor 1.0 m above the floor, the lowest beam (-22.5°) meets the floor 2.4 m
away: the floor around the robot stays unobserved, as in the paper's Fig. 6(a).

Rays are traced exactly through the world's voxels (:mod:`occdiff.sim.raycast`); a return lies in the ray's first occupied voxel, on the voxel's mid-plane
across the face the ray entered (a surface voxel stands for a surface somewhere inside it; putting the
return at its middle keeps ~99% of noisy returns in the right voxel at 2 cm noise), plus Gaussian range
noise. Returns beyond ``max_range`` (the paper capped beams at 7 m) or closer than
``min_range`` are dropped.

Interface::

    lidar = Lidar(mount_height=1.0, max_range=7.0, range_noise=0.02, seed=0)
    points, origin = lidar.scan(world, pose)   # pose (x, y, z, yaw): robot base on the floor, metres, rad
    # points (N, 3) float32 map frame, origin (3,) float64 = (x, y, z + mount_height)
    scan = lidar.cast(world, pose)             # every ray: endpoints (misses at max_range) and hit flags
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import GeometryError
from occdiff.sim.raycast import cast as cast_rays
from occdiff.sim.world import World

__all__ = ["Lidar", "Scan", "sensor_origin"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Scan:
    """One revolution: ``endpoints`` (M, 3) float32 map frame (returns; misses at ``max_range``),
    ``hit`` (M,) bool, ``origin`` (3,) float64 sensor position."""

    endpoints: npt.NDArray[np.float32]
    hit: npt.NDArray[np.bool_]
    origin: FloatArray

    @property
    def points(self) -> npt.NDArray[np.float32]:
        return self.endpoints[self.hit]


def sensor_origin(pose: npt.ArrayLike, mount_height: float) -> FloatArray:
    """Sensor position (3,) metres for a robot pose ``(x, y, z, yaw)`` (z: floor under the robot)."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1)
    if p.shape != (4,) or not np.all(np.isfinite(p)):
        raise GeometryError(f"pose must be four finite numbers (x, y, z, yaw), got {pose!r}", field="pose")
    return np.array([p[0], p[1], p[2] + mount_height])


@dataclass
class Lidar:
    """OS1-64-like spinning LiDAR (see module docstring).

    Attributes:
        beams: vertical channels. columns: azimuth steps per revolution.
        vfov_deg: (lowest, highest) beam elevation, degrees.
        mount_height: sensor above the robot's floor contact, metres (0.9-1.1 m puts it at the cube centre).
        max_range, min_range: metres. range_noise: std of Gaussian range noise, metres (OS1: ~1.5-5 cm).
        seed: seeds the noise generator, so a fixed sequence of scans is reproducible.
    """

    beams: int = 64
    columns: int = 1024
    vfov_deg: tuple[float, float] = (-22.5, 22.5)
    mount_height: float = 1.0
    max_range: float = 7.0
    min_range: float = 0.3
    range_noise: float = 0.02
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)
    _unit: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.beams < 1 or self.columns < 1:
            raise GeometryError(f"beams and columns must be >= 1, got {self.beams}, {self.columns}", field="beams")
        lo, hi = self.vfov_deg
        if not (-90.0 <= lo <= hi <= 90.0):
            raise GeometryError(f"vfov_deg must satisfy -90 <= low <= high <= 90, got {self.vfov_deg}",
                                field="vfov_deg")
        if not (0.0 <= self.min_range < self.max_range and math.isfinite(self.max_range)):
            raise GeometryError(f"need 0 <= min_range < max_range < inf, got {self.min_range}, {self.max_range}",
                                field="max_range")
        if not (self.range_noise >= 0.0 and math.isfinite(self.range_noise)):
            raise GeometryError(f"range_noise must be >= 0, got {self.range_noise}", field="range_noise")
        self._rng = np.random.default_rng(self.seed)
        elev = np.deg2rad(np.linspace(lo, hi, self.beams)) if self.beams > 1 else np.deg2rad([(lo + hi) / 2])
        azim = 2.0 * np.pi * np.arange(self.columns) / self.columns
        e, a = np.meshgrid(elev, azim)  # (columns, beams): column-major, as the OS1 streams them
        self._unit = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)

    @property
    def n_rays(self) -> int:
        return self.beams * self.columns

    def directions(self, yaw: float) -> FloatArray:
        """Unit ray directions (beams * columns, 3) in the map frame for a robot heading ``yaw`` (rad)."""
        c, s = math.cos(yaw), math.sin(yaw)
        u = self._unit
        return np.stack([c * u[:, 0] - s * u[:, 1], s * u[:, 0] + c * u[:, 1], u[:, 2]], axis=-1)

    def cast(self, world: World, pose: npt.ArrayLike, *, rng: np.random.Generator | None = None) -> Scan:
        """Trace every ray. Noisy returns; rays without a return end at ``max_range`` with ``hit`` False."""
        origin = sensor_origin(pose, self.mount_height)
        d = self.directions(float(np.asarray(pose, dtype=np.float64).reshape(-1)[3]))
        r = cast_rays(world, origin, d, self.max_range)[:, 1]
        hit = np.isfinite(r)
        r = np.where(hit, r, self.max_range)
        if self.range_noise > 0.0:
            g = self._rng if rng is None else rng
            r = r + np.where(hit, g.normal(0.0, self.range_noise, r.shape), 0.0)
        # too near: the sensor reports nothing, so the ray carves nothing either; noise past max_range: a miss
        keep = ~(hit & (r < self.min_range))
        hit &= r <= self.max_range
        r = np.where(hit, r, self.max_range)
        ends = (origin[None, :] + d[keep] * r[keep, None]).astype(np.float32)
        return Scan(endpoints=ends, hit=hit[keep], origin=origin)

    def scan(self, world: World, pose: npt.ArrayLike, *,
             rng: np.random.Generator | None = None) -> tuple[npt.NDArray[np.float32], FloatArray]:
        """``(points, origin)``: returns (N, 3) float32 map frame and the sensor origin (3,) float64."""
        s = self.cast(world, pose, rng=rng)
        return s.points, s.origin
