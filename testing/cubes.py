"""Small hand-made boolean cubes for tests with answers worked out by hand."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["voxel_cube"]


def voxel_cube(*voxels: tuple[int, int, int], shape: tuple[int, int, int] = (4, 5, 6)) -> npt.NDArray[np.bool_]:
    """A ``shape`` bool array ``[z, x, y]`` that is True at the given voxel indices only."""
    c = np.zeros(shape, dtype=bool)
    for v in voxels:
        c[v] = True
    return c
