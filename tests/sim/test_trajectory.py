"""Trajectories: collision-free, evenly spaced, canonical loops."""

from __future__ import annotations

import numpy as np
import pytest

from occdiff.sim.buildings import make_world
from occdiff.sim.trajectory import clearance_map, is_collision_free, trajectory


@pytest.mark.parametrize("name", ["env1", "env2", 0, 1, 4, 9])
def test_collision_free_and_spaced(name):
    w = make_world(name)
    poses = trajectory(w)
    assert poses.shape[1] == 4 and len(poses) > 50
    assert is_collision_free(w, poses, robot_radius=0.3)
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert np.median(step) == pytest.approx(0.5, abs=1e-6)
    assert step.max() < 0.9  # a nudged pose moves at most a few cells
    # independently of the planner: nothing of the world within 0.25 m of the robot body from 0.1-1.5 m
    for x, y, _z, _ in poses[::10]:
        i0, j0 = int(np.floor(x / 0.1)), int(np.floor(y / 0.1))
        ijk = np.array([[i, j, k] for i in range(i0 - 2, i0 + 3) for j in range(j0 - 2, j0 + 3)
                        for k in range(1, 15)])
        assert not w.occupied(ijk).any(), (x, y)
    assert np.all(poses[:, 2] == w.floor_z)
    # yaw follows the direction of travel
    d = np.diff(poses[:, :2], axis=0)
    ang = np.arctan2(d[:, 1], d[:, 0])
    err = np.angle(np.exp(1j * (ang - poses[:-1, 3])))
    assert np.median(np.abs(err)) < 0.1


def test_canonical_paths():
    p1 = trajectory(make_world("env1"))
    # out along the hallway, around the right turn, and back: ends near where it started
    assert np.hypot(*(p1[0, :2] - p1[-1, :2])) < 1.0
    assert p1[:, 0].max() - p1[:, 0].min() > 40 and p1[:, 1].max() - p1[:, 1].min() > 14
    p2 = trajectory(make_world("env2"))
    assert np.hypot(*(p2[0, :2] - p2[-1, :2])) < 1.0  # a closed loop
    assert p2[:, 0].max() - p2[:, 0].min() > 20 and p2[:, 1].max() - p2[:, 1].min() > 20


def test_visits_rooms_through_open_doors():
    w = make_world("env2")
    poses = trajectory(w)
    inside = 0
    for d in w.meta["doors"]:
        near = np.hypot(poses[:, 0] - d["inside"][0], poses[:, 1] - d["inside"][1]).min()
        if d["open"]:
            inside += near < 0.6
        else:
            assert near > 0.5  # a closed door is never passed
    assert inside == sum(d["open"] for d in w.meta["doors"])


@pytest.mark.slow
def test_loaded_world_without_waypoints():
    w = make_world(3)
    w.meta = {k: v for k, v in w.meta.items() if k != "waypoints"}
    poses = trajectory(w, seed=1)
    assert len(poses) > 20 and is_collision_free(w, poses)
    assert clearance_map(w).max() > 0.5


@pytest.mark.slow
def test_trajectory_on_a_loaded_map(tmp_path):
    from occdiff.sim.loaders import load_world, write_ply

    w = make_world("env2")
    write_ply(tmp_path / "env2.ply", (w.occupied_voxels() + 0.5) * 0.1)
    loaded = load_world(tmp_path / "env2.ply")
    assert loaded.meta["plan"] == "derived" and loaded.floor_z == pytest.approx(0.0)
    # the derived plan is the generator's plan up to the cells under furniture tops
    assert abs(int(loaded.free_2d.sum()) - int(w.free_2d.sum())) < 0.01 * w.free_2d.sum()
    poses = trajectory(loaded, seed=0)
    assert len(poses) > 100 and is_collision_free(loaded, poses) and is_collision_free(w, poses)
