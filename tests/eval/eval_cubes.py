"""Hand-made cubes for the eval tests: a corridor with two-voxel walls, a floor and a hidden far end."""

from __future__ import annotations

import numpy as np

from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN

NZ, NX, NY = 23, 64, 64
FLOOR = (2, 3)          # truth floor layers (3 is the surface the sensor sees)
WALLS = (10, 11, 52, 53)  # x of the wall voxels; 11 and 52 face the corridor
SEEN_Y = 40             # the robot has seen y < SEEN_Y only


def corridor_truth() -> np.ndarray:
    """Ternary truth (23, 64, 64): floor z 2-3 everywhere, walls x 10-11 and 52-53 up to the top, free elsewhere."""
    t = np.full((NZ, NX, NY), FREE, dtype=np.uint8)
    t[:FLOOR[0]] = FREE
    t[list(FLOOR)] = OCCUPIED
    t[FLOOR[1] + 1:, list(WALLS), :] = OCCUPIED
    return t


def corridor_observed(truth: np.ndarray) -> np.ndarray:
    """What a robot in the corridor saw: the corridor and the faces of its walls for y < SEEN_Y.

    The floor's lower layer, the walls' back voxels, the far end and the rooms beyond stay unknown.
    """
    o = np.full(truth.shape, UNKNOWN, dtype=np.uint8)
    o[FLOOR[1]:, 11:53, :SEEN_Y] = truth[FLOOR[1]:, 11:53, :SEEN_Y]
    return o
