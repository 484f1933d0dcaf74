"""Synthetic LiDAR scans of box scenes, for tests, benchmarks and examples (numpy only).

A scene is a set of solid axis-aligned boxes (walls, floor, ceiling, furniture). :meth:`BoxScene.scan`
casts an OS1-64-like pattern (64 beams over a 33.2 degree vertical field of view, 1024 azimuth steps:
65,536 beams) from a sensor origin and returns the first hit of each beam, metres, map frame; beams
that hit nothing within ``max_return`` give NaN ("no return"), as LiDAR drivers do.

This is a fixture, not the simulator: :mod:`occdiff.sim` builds the real worlds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["BoxScene", "box_room", "office_floor", "os1_directions"]

F64 = npt.NDArray[np.float64]


def os1_directions(n_beams: int = 64, n_azimuth: int = 1024, vfov_deg: float = 33.2) -> F64:
    """Unit beam directions ``(n_beams * n_azimuth, 3)``, beams evenly spread over ``+/- vfov/2``."""
    elev = np.deg2rad(np.linspace(-vfov_deg / 2, vfov_deg / 2, n_beams))
    az = np.arange(n_azimuth) * (2 * np.pi / n_azimuth)
    e, a = np.meshgrid(elev, az, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)


@dataclass(frozen=True)
class BoxScene:
    """Solid boxes ``(B, 2, 3)``: ``boxes[b, 0]`` min corner, ``boxes[b, 1]`` max corner, metres."""

    boxes: F64

    def first_hit(self, origin: npt.ArrayLike, dirs: F64, max_return: float = 120.0, batch: int = 8192) -> F64:
        """Distance (metres) along each unit direction to the first box surface, ``inf`` if none."""
        o = np.asarray(origin, dtype=np.float64).reshape(1, 1, 3)
        lo, hi = self.boxes[None, :, 0], self.boxes[None, :, 1]
        out = np.full(len(dirs), np.inf)
        # a zero direction component becomes a tiny one: the slab test then needs no special case
        safe = np.where(dirs == 0.0, 1e-300, dirs)
        with np.errstate(over="ignore", invalid="ignore"):
            for s in range(0, len(dirs), batch):
                inv = (1.0 / safe[s:s + batch])[:, None, :]
                t1 = (lo - o) * inv
                t2 = (hi - o) * inv
                near = np.minimum(t1, t2).max(axis=2)
                far = np.maximum(t1, t2).min(axis=2)
                t = np.where((near <= far) & (far > 0), np.maximum(near, 0.0), np.inf)
                out[s:s + batch] = t.min(axis=1)
        out[out > max_return] = np.inf
        return out

    def scan(self, origin: npt.ArrayLike, *, n_beams: int = 64, n_azimuth: int = 1024, vfov_deg: float = 33.2,
             max_return: float = 120.0, noise_m: float = 0.0, seed: int = 0) -> F64:
        """End points ``(n_beams * n_azimuth, 3)`` of an OS1-like scan from ``origin``; NaN rows for no
        return. ``noise_m``: std-dev of Gaussian range noise, metres."""
        dirs = os1_directions(n_beams, n_azimuth, vfov_deg)
        t = self.first_hit(origin, dirs, max_return)
        if noise_m > 0:
            t = t + np.random.default_rng(seed).normal(0.0, noise_m, len(t))
        pts = np.asarray(origin, dtype=np.float64)[None] + dirs * t[:, None]
        pts[~np.isfinite(t)] = np.nan
        return pts


def _box(x0: float, y0: float, z0: float, x1: float, y1: float, z1: float) -> list[list[float]]:
    return [[x0, y0, z0], [x1, y1, z1]]


def box_room(length: float = 10.0, width: float = 8.0, height: float = 2.8, wall: float = 0.2) -> BoxScene:
    """A room ``[0, length] x [0, width] x [0, height]`` with a door in the +x wall onto a 12 m corridor
    (so some beams run past 7 m), a table, a cabinet and a pillar."""
    L, W, H, t = length, width, height, wall
    dy0, dy1 = W / 2 - 0.6, W / 2 + 0.6  # the door, 1.2 m wide, 2.1 m high
    boxes = [
        _box(-t, -t, -t, L + t, W + t, 0.0),  # floor
        _box(-t, -t, H, L + t, W + t, H + t),  # ceiling
        _box(-t, -t, 0, 0, W + t, H),  # -x wall
        _box(-t, -t, 0, L + t, 0, H),  # -y wall
        _box(-t, W, 0, L + t, W + t, H),  # +y wall
        _box(L, -t, 0, L + t, dy0, H),  # +x wall, below the door
        _box(L, dy1, 0, L + t, W + t, H),  # +x wall, above the door
        _box(L, dy0, 2.1, L + t, dy1, H),  # lintel
        # corridor beyond the door
        _box(L + t, dy0 - 0.2, -t, L + 12, dy1 + 0.2, 0.0),
        _box(L + t, dy0 - 0.2, H, L + 12, dy1 + 0.2, H + t),
        _box(L + t, dy0 - 0.4, 0, L + 12, dy0 - 0.2, H),
        _box(L + t, dy1 + 0.2, 0, L + 12, dy1 + 0.4, H),
        _box(L + 12, dy0 - 0.4, -t, L + 12 + t, dy1 + 0.4, H + t),
        # furniture
        _box(1.0, 1.0, 0.0, 2.6, 1.8, 0.75),  # table
        _box(L - 1.2, W - 0.7, 0.0, L - 0.2, W - 0.1, 1.9),  # cabinet
        _box(3.2, 5.4, 0.0, 3.6, 5.8, H),  # pillar
    ]
    return BoxScene(np.asarray(boxes, dtype=np.float64))


def office_floor(length: float = 40.0, width: float = 15.0, height: float = 2.8, room: float = 5.0,
                 corridor: float = 2.0, wall: float = 0.15, door: float = 1.0) -> BoxScene:
    """An office floor ``[0, length] x [0, width]``: a corridor along x through the middle, rooms of
    ``room`` metres on both sides, each with a door onto the corridor, a few boxes inside."""
    L, W, H, t = length, width, height, wall
    c0, c1 = W / 2 - corridor / 2, W / 2 + corridor / 2
    boxes = [
        _box(-t, -t, -t, L + t, W + t, 0.0),
        _box(-t, -t, H, L + t, W + t, H + t),
        _box(-t, -t, 0, 0, W + t, H),
        _box(L, -t, 0, L + t, W + t, H),
        _box(-t, -t, 0, L + t, 0, H),
        _box(-t, W, 0, L + t, W + t, H),
    ]
    n_rooms = int(L // room)
    for side, (y0, y1) in enumerate(((c0 - t, c0), (c1, c1 + t))):
        x = 0.0
        for r in range(n_rooms):
            d0 = r * room + room / 2 - door / 2
            boxes.append(_box(x, y0, 0, d0, y1, H))
            boxes.append(_box(d0, y0, 2.1, d0 + door, y1, H))
            x = d0 + door
            if r > 0:  # divider between rooms
                ya, yb = (0.0, c0 - t) if side == 0 else (c1 + t, W)
                boxes.append(_box(r * room - t / 2, ya, 0, r * room + t / 2, yb, H))
            # a desk in every room, away from the door
            ya, yb = (0.8, 1.6) if side == 0 else (W - 1.6, W - 0.8)
            boxes.append(_box(r * room + 1.0, ya, 0, r * room + 2.4, yb, 0.75))
        boxes.append(_box(x, y0, 0, L, y1, H))
    return BoxScene(np.asarray(boxes, dtype=np.float64))
