"""The ray-carving accumulator: free along beams, occupied at returns, unknown elsewhere."""

from __future__ import annotations

import numpy as np
import pytest

from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import GeometryError
from occdiff.sim.buildings import make_world
from occdiff.sim.lidar import Lidar
from occdiff.sim.observe import Observer
from occdiff.sim.trajectory import trajectory


def _state(obs: Observer, ijk: tuple[int, int, int]) -> int:
    return int(obs.ternary_block(ijk, (1, 1, 1))[0, 0, 0])


def test_single_beam():
    obs = Observer(lo=(-5, -5, -5), hi=(30, 5, 5))
    obs.integrate([[2.05, 0.05, 0.05]], [0.05, 0.05, 0.05])
    assert [_state(obs, (i, 0, 0)) for i in range(0, 22)] == [FREE] * 20 + [OCCUPIED, UNKNOWN]
    assert _state(obs, (5, 1, 0)) == UNKNOWN
    # a beam without a return carves through to its end voxel, occupied nothing
    obs.integrate([[0.05, 0.45, 0.05]], [0.05, 0.05, 0.05], hit=[False])
    assert [_state(obs, (0, j, 0)) for j in range(0, 6)] == [FREE] * 5 + [UNKNOWN]


def test_hit_wins_within_a_scan_and_logodds_accumulate():
    obs = Observer(lo=(-5, -5, -5), hi=(30, 5, 5))
    # beam 1 passes through voxel 10 and returns at 20; beam 2 returns at 10: voxel 10 is occupied
    obs.integrate([[2.05, 0.05, 0.05], [1.05, 0.05, 0.05]], [0.05, 0.05, 0.05])
    assert _state(obs, (10, 0, 0)) == OCCUPIED
    # three scans that carve through voxel 10 turn it free again (OctoMap: 0.85 - 3 x 0.41 < 0)
    for _ in range(3):
        obs.integrate([[2.05, 0.05, 0.05]], [0.05, 0.05, 0.05])
    assert _state(obs, (10, 0, 0)) == FREE


def test_cube_orientation():
    obs = Observer(lo=(-40, -40, -20), hi=(40, 40, 20))
    obs.integrate([[0.35, 0.05, 0.05]], [0.05, 0.05, 0.05])  # x axis: voxels 0..2 free, 3 occupied
    cube = obs.cube((0, 0, 0), DEFAULT_GEOMETRY)
    assert cube.shape == DEFAULT_GEOMETRY.shape
    assert cube[0, 3, 0] == OCCUPIED and list(cube[0, :3, 0]) == [FREE] * 3
    assert np.count_nonzero(cube) == 4
    # outside the observer's box: unknown
    assert np.all(obs.cube((100, 100, 100)) == UNKNOWN)


def test_map_of_a_run_agrees_with_truth():
    w = make_world("env1")
    lidar = Lidar(columns=512, range_noise=0.0)
    obs = Observer(w)
    poses = trajectory(w)[:20]
    for p in poses:
        s = lidar.cast(w, p)
        obs.integrate(s.endpoints, s.origin, hit=s.hit)
    origin = DEFAULT_GEOMETRY.origin_for_center(lidar.cast(w, poses[-1]).origin)
    seen, truth = obs.cube(origin), w.cube(origin)
    assert 0.3 < np.mean(seen == UNKNOWN) < 0.8
    assert np.mean(truth[seen == OCCUPIED] == OCCUPIED) > 0.9
    assert np.mean(truth[seen == FREE] == FREE) > 0.98


def test_bad_input():
    obs = Observer(lo=(0, 0, 0), hi=(4, 4, 4))
    with pytest.raises(GeometryError):
        obs.integrate([[0.0, 0.0, 0.0]], [0.0, 0.0])
    with pytest.raises(GeometryError):
        obs.integrate([[np.nan, 0.0, 0.0]], [0.0, 0.0, 0.0])
    with pytest.raises(GeometryError):
        obs.integrate([[0.1, 0.0, 0.0]], [0.0, 0.0, 0.0], hit=[True, False])
    with pytest.raises(GeometryError):
        Observer(lo=(0, 0, 0), hi=(0, 4, 4))
