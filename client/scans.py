"""Where the robot loop's scans come from: one :class:`Frame` per LiDAR revolution, from a simulated
robot driving through a world (:class:`SimulatedSource`) or from recorded data
(:mod:`occdiff.client.recordings`).

Frames: every position is metres in the map frame; ``points`` are the scan's returns already
transformed into the map frame, ``origin`` the sensor position the beams start from.

The simulator (:mod:`occdiff.sim`) is imported only when a :class:`SimulatedSource` is built, so a
robot that replays recordings or runs on real scans never loads it.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from occdiff.client.checks import check_fields, check_positive, number_in, positive
from occdiff.shared.errors import GeometryError

if TYPE_CHECKING:
    from occdiff.sim.world import World

__all__ = ["Frame", "LidarSettings", "ScanSource", "SimulatedSource", "yaw_of_quaternion"]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Frame:
    """One scan.

    Attributes:
        index: position in the source, from 0.
        stamp: seconds (simulated: pose index / rate; recorded: the message time).
        points: ``(N, 3)`` float32 returns, metres, map frame (NaN rows are skipped by the map).
        origin: ``(3,)`` float64 sensor position, metres, map frame.
        yaw: heading of the sensor about the map's z axis, radians (the frontier search's
            exploration direction).
    """

    index: int
    stamp: float
    points: F32
    origin: F64
    yaw: float

    def __post_init__(self) -> None:
        o = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise GeometryError(f"frame {self.index}: origin must be three finite numbers, got {self.origin!r}",
                                field="origin")
        object.__setattr__(self, "origin", o)
        p = np.asarray(self.points)
        if p.ndim != 2 or p.shape[1] != 3:
            raise GeometryError(f"frame {self.index}: points must have shape (N, 3), got {p.shape}", field="points")
        if p.dtype != np.float32:
            object.__setattr__(self, "points", p.astype(np.float32))
        if not math.isfinite(self.yaw):
            raise GeometryError(f"frame {self.index}: yaw must be finite, got {self.yaw!r}", field="yaw")


@runtime_checkable
class ScanSource(Protocol):
    """Anything the robot loop can drive: a finite, re-iterable sequence of frames."""

    #: a short name for reports (``"env2"``, a recording's file name).
    name: str

    def __len__(self) -> int:
        """Frames the source yields."""
        ...

    def __iter__(self) -> Iterator[Frame]:
        ...


@dataclass(frozen=True)
class LidarSettings:
    """The simulated LiDAR (:class:`occdiff.sim.lidar.Lidar`, OS1-64-like) and how the robot drives.

    Attributes:
        beams, columns: rays per revolution ``beams * columns`` (64 x 1024: the OS1-64's 1024x10 mode).
        max_range: metres; the paper caps beams at 7 m.
        mount_height: sensor above the floor, metres.
        range_noise: standard deviation of the range noise, metres.
        spacing: metres between consecutive poses along the trajectory.
        rate_hz: simulated scans per second (stamps only; the loop is not paced by it).
        seed: seeds the range noise and the trajectory's tie-breaks.
    """

    beams: int = positive(64, integer=True)
    columns: int = positive(1024, integer=True)
    max_range: float = positive(7.0)
    mount_height: float = positive(1.0)
    range_noise: float = number_in(0.02, 0, 1, high_open=True, unit=" m")
    spacing: float = positive(0.5)
    rate_hz: float = positive(1.0)
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self)


class SimulatedSource:
    """A robot driving ``world``'s canonical tour (:func:`occdiff.sim.trajectory.trajectory`) with the
    simulated LiDAR; the world is also the ground truth of the run.

    Args:
        world: an :class:`occdiff.sim.world.World` (e.g. ``make_world("env2")``).
        lidar: sensor and driving settings.
        max_frames: stop after this many poses (None: the whole tour).
        poses: ``(N, 4)`` ``(x, y, z, yaw)`` robot poses (floor contact, metres, radians) to drive
            instead of the world's tour.
    """

    def __init__(self, world: World, lidar: LidarSettings | None = None, *, max_frames: int | None = None,
                 poses: Any = None) -> None:
        from occdiff.sim.lidar import Lidar
        from occdiff.sim.trajectory import trajectory

        self.world = world
        self.name = world.name
        self.settings = lidar if lidar is not None else LidarSettings()
        s = self.settings
        self.lidar = Lidar(beams=s.beams, columns=s.columns, mount_height=s.mount_height, max_range=s.max_range,
                           range_noise=s.range_noise, seed=s.seed)
        if poses is None:
            p = trajectory(world, spacing=s.spacing, seed=s.seed)
        else:
            p = np.asarray(poses, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != 4 or not np.all(np.isfinite(p)):
                raise GeometryError(f"poses must be an (N, 4) array of finite (x, y, z, yaw), got {p.shape}",
                                    field="poses")
        if max_frames is not None:
            check_positive("max_frames", max_frames, integer=True)
            p = p[:max_frames]
        self.poses: F64 = p

    def __len__(self) -> int:
        return len(self.poses)

    def __iter__(self) -> Iterator[Frame]:
        for i, pose in enumerate(self.poses):
            points, origin = self.lidar.scan(self.world, pose)
            yield Frame(i, i / self.settings.rate_hz, points, origin, float(pose[3]))


def yaw_of_quaternion(q: Any) -> float:
    """Heading (radians about z) of a unit quaternion ``(x, y, z, w)``."""
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64).reshape(4))
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
