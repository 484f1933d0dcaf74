"""Cubes turned to their walls: the wall-direction estimate, the turn and its inverse, the corners."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occdiff.eval.aligned import dominant_yaw, reached, turn
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN


def _room(yaw_deg: float, n: int = 64, nz: int = 8) -> np.ndarray:
    """A cube with two perpendicular walls through its centre, turned by ``yaw_deg``, free elsewhere."""
    cube = np.full((nz, n, n), FREE, np.uint8)
    c = (n - 1) / 2
    t = np.linspace(-25, 25, 400)
    a = math.radians(yaw_deg)
    for dx, dy in ((math.cos(a), math.sin(a)), (-math.sin(a), math.cos(a))):
        i = np.rint(c + t * dx).astype(int)
        j = np.rint(c + t * dy).astype(int)
        cube[1:6, i, j] = OCCUPIED
    return cube


@pytest.mark.parametrize("yaw", [0.0, 12.0, 30.0, -20.0, 44.0, 75.0])
def test_dominant_yaw_finds_the_walls_modulo_90_degrees(yaw):
    got = math.degrees(dominant_yaw(_room(yaw)))
    want = (yaw + 45) % 90 - 45
    assert abs((got - want + 45) % 90 - 45) < 2.0
    assert -45 <= got < 45


def test_no_walls_no_turn():
    cube = np.full((8, 64, 64), UNKNOWN, np.uint8)
    cube[0] = OCCUPIED  # a floor: one layer per column, no wall
    assert dominant_yaw(cube) == 0.0


def test_turning_to_the_walls_aligns_them_and_back_restores_the_middle():
    cube = _room(30.0)
    yaw = dominant_yaw(cube)
    aligned = turn(cube, -yaw, UNKNOWN)
    assert abs(math.degrees(dominant_yaw(aligned))) < 2.0
    back = turn(aligned, yaw, UNKNOWN)
    cover = reached(cube.shape[-2:], yaw)
    assert cover[32, 32] and not cover[0, 0] and not cover[63, 63]  # the corners are lost, the middle is not
    agree = np.mean(back[:, cover] == cube[:, cover])
    assert agree > 0.93  # nearest-neighbour twice: voxels along the one-voxel diagonal walls move by one
    assert np.array_equal(turn(cube, 0.0, UNKNOWN), cube)
    assert turn(cube[None].repeat(2, 0), -yaw, UNKNOWN).shape == (2, *cube.shape)
