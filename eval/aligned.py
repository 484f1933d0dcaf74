"""Cubes cut along the walls: estimate a cube's dominant wall direction and turn the cube to it.

The model was trained on cubes whose walls mostly run along the cube's axes (buildings turned by multiples of
90 degrees, plus a share at any yaw). A map whose walls run at another angle can be met by turning the
observation before the prediction and the prediction back afterwards, about the cube's vertical centre
axis. This module holds the pure parts (numpy and scipy):

- :func:`dominant_yaw`: the direction of the walls in an observed ternary cube ``[z, x, y]``, modulo 90
  degrees, from the gradient of its wall image (the columns with occupied voxels in several layers) with the
  four-fold angle average (an angle and the angle plus 90 degrees count as one direction);
- :func:`turn`: a cube (or a stack of cubes) turned about its centre axis by nearest-neighbour resampling,
  with a fill value where the turned cube reaches outside the original.

:mod:`occdiff.eval.robustness` (``--align``) predicts on the turned observation and scores the turned-back
prediction, with the unturned prediction where the turned cube does not reach (its corners).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import OCCUPIED

__all__ = ["dominant_yaw", "turn"]


def dominant_yaw(observed: npt.NDArray[np.uint8], *, min_layers: int = 3, min_pixels: int = 20) -> float:
    """The walls' direction in ``observed`` ``(nz, nx, ny)`` in radians, in [-pi/4, pi/4): the angle by
    which the x axis must turn (counter-clockwise, x towards y) to run along a wall. 0 when fewer than
    ``min_pixels`` columns hold ``min_layers`` or more occupied voxels (no walls to go by)."""
    from scipy import ndimage

    walls = (np.asarray(observed) == OCCUPIED).sum(axis=0) >= min_layers
    if np.count_nonzero(walls) < min_pixels:
        return 0.0
    img = ndimage.gaussian_filter(walls.astype(np.float64), 1.0)
    gx = ndimage.sobel(img, axis=0)
    gy = ndimage.sobel(img, axis=1)
    w = gx * gx + gy * gy
    phi = np.arctan2(gy, gx)  # the gradient's direction; walls run across it, which mod 90 degrees is the same
    s, c = float(np.sum(w * np.sin(4 * phi))), float(np.sum(w * np.cos(4 * phi)))
    if s == 0.0 and c == 0.0:
        return 0.0
    yaw = math.atan2(s, c) / 4.0
    return (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4


def turn(cube: npt.NDArray[Any], yaw: float, fill: Any) -> npt.NDArray[Any]:
    """``cube`` ``(..., nx, ny)`` turned by ``yaw`` radians about the centre of its x-y plane: output voxel
    ``(i, j)`` takes the input voxel at the centre plus ``R(-yaw)`` times its offset (nearest), or ``fill``
    where that lies outside. ``turn(turn(c, a, f), -a, f)`` is ``c`` up to resampling."""
    arr = np.asarray(cube)
    nx, ny = arr.shape[-2:]
    if yaw == 0.0:
        return arr.copy()
    cx, cy = (nx - 1) / 2.0, (ny - 1) / 2.0
    i, j = np.meshgrid(np.arange(nx) - cx, np.arange(ny) - cy, indexing="ij")
    cos, sin = math.cos(yaw), math.sin(yaw)
    si = np.rint(cos * i + sin * j + cx).astype(np.int64)
    sj = np.rint(-sin * i + cos * j + cy).astype(np.int64)
    inside = (si >= 0) & (si < nx) & (sj >= 0) & (sj < ny)
    out = np.full(arr.shape, fill, dtype=arr.dtype)
    out[..., inside] = arr[..., si[inside], sj[inside]]
    return out


def reached(shape: tuple[int, int], yaw: float) -> npt.NDArray[np.bool_]:
    """Which voxels of an ``(nx, ny)`` plane a cube turned by ``yaw`` and turned back covers."""
    there = turn(np.ones(shape, dtype=bool), yaw, False)
    return np.asarray(turn(there, -yaw, False), dtype=bool)
