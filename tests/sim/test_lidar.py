"""LiDAR and ray traversal against an exact, independent reference (slab test against every voxel)."""

from __future__ import annotations

import numpy as np
import pytest

from occdiff.shared.errors import GeometryError
from occdiff.sim.buildings import make_world
from occdiff.sim.lidar import Lidar
from occdiff.sim.raycast import cast
from occdiff.sim.world import World


def _reference_entry(occ_voxels: np.ndarray, origin: np.ndarray, d: np.ndarray, max_range: float,
                     vs: float) -> float:
    """Smallest entry distance of the ray into any occupied voxel box (pure numpy slab test)."""
    lo = occ_voxels * vs
    hi = lo + vs
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (lo - origin) * inv
        t2 = (hi - origin) * inv
    # an axis the ray does not move along: inside the slab -> (-inf, inf), outside -> empty
    par = d == 0
    inside = (origin >= lo) & (origin < hi)
    t1 = np.where(par, np.where(inside, -np.inf, np.inf), t1)
    t2 = np.where(par, np.where(inside, np.inf, -np.inf), t2)
    tmin = np.max(np.minimum(t1, t2), axis=1)
    tmax = np.min(np.maximum(t1, t2), axis=1)
    ok = (tmax >= np.maximum(tmin, 0.0)) & (tmax > 0) & (np.maximum(tmin, 0.0) <= max_range)
    # grazing a voxel along an edge or corner (tmin == tmax) is measure-zero; random rays avoid it
    if not ok.any():
        return np.inf
    return float(np.min(np.maximum(tmin[ok], 0.0)))


@pytest.fixture(scope="module")
def small_world() -> World:
    rng = np.random.default_rng(5)
    ijk = rng.integers(-12, 12, size=(400, 3))
    ijk = np.vstack([ijk, [[20, 0, 0], [-20, 3, 1]]])
    return World.from_voxels("random", ijk, margin=3)


def test_traversal_matches_exact_reference(small_world):
    rng = np.random.default_rng(0)
    occ = small_world.occupied_voxels()
    checked = hits = 0
    for _ in range(12):
        origin = rng.uniform(-1.0, 1.0, 3)
        if small_world.occupied(np.floor(origin / 0.1).astype(int)[None])[0]:
            continue
        dirs = rng.normal(size=(25, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        got = cast(small_world, origin, dirs, max_range=3.0)
        for d, (t_entry, t_mid) in zip(dirs, got, strict=True):
            want = _reference_entry(occ, origin, d, 3.0, 0.1)
            checked += 1
            if np.isinf(want):
                assert np.isinf(t_entry)
            else:
                hits += 1
                assert t_entry == pytest.approx(want, abs=1e-9)
                # the reported return lies inside the hit voxel or the surface behind it
                assert t_entry <= t_mid <= t_entry + 0.15 + 1e-9
    assert checked >= 250 and hits >= 50  # the test exercised both outcomes


def test_axis_aligned_and_outside_rays():
    w = World.from_voxels("wall", [[10, j, k] for j in range(-5, 5) for k in range(-5, 5)], margin=2)
    t = cast(w, np.array([0.05, 0.05, 0.05]), np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 1.0]]), 5.0)
    assert t[0, 0] == pytest.approx(1.0 - 0.05) and t[0, 1] == pytest.approx(1.0)
    assert np.isinf(t[1, 0]) and np.isinf(t[2, 0])
    # a ray starting outside the world's box that enters it
    t = cast(w, np.array([-3.0, 0.05, 0.05]), np.array([[1.0, 0, 0]]), 10.0)
    assert t[0, 0] == pytest.approx(4.0)
    # too short to reach
    assert np.isinf(cast(w, np.array([0.05, 0.05, 0.05]), np.array([[1.0, 0, 0]]), 0.9)[0, 0])


def test_scan_shapes_frames_and_hits():
    w = make_world("env1")
    lidar = Lidar(range_noise=0.0, seed=1)
    pose = (5.0, 26.3, 0.0, 0.3)
    scan = lidar.cast(w, pose)
    assert scan.endpoints.shape == (64 * 1024, 3) and scan.endpoints.dtype == np.float32
    assert np.allclose(scan.origin, [5.0, 26.3, 1.0])
    pts, origin = lidar.scan(w, pose)
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and np.allclose(origin, scan.origin)
    r = np.linalg.norm(pts - origin, axis=1)
    assert r.max() <= 7.0 + 1e-4 and r.min() >= 0.3 - 1e-4
    # noise-free returns lie in occupied voxels (a few grazing returns sit one voxel on)
    inside = w.occupied(np.floor(pts / 0.1).astype(np.int64))
    assert inside.mean() > 0.98
    # the vertical FOV: elevations span +-22.5 degrees
    el = np.degrees(np.arcsin((scan.endpoints[:, 2] - origin[2]) / np.linalg.norm(scan.endpoints - origin, axis=1)))
    assert el.min() == pytest.approx(-22.5, abs=0.05) and el.max() == pytest.approx(22.5, abs=0.05)
    # the floor near the robot is out of view: no return within 2 m horizontally below 0.1 m
    horiz = np.hypot(pts[:, 0] - origin[0], pts[:, 1] - origin[1])
    assert not np.any((horiz < 2.0) & (pts[:, 2] < 0.1))


def test_noise_is_seeded_and_bounded():
    w = make_world("env2")
    pose = (10.0, 7.2, 0.0, 0.0)
    a = Lidar(range_noise=0.02, seed=3).cast(w, pose)
    b = Lidar(range_noise=0.02, seed=3).cast(w, pose)
    c = Lidar(range_noise=0.0).cast(w, pose)
    assert np.array_equal(a.endpoints, b.endpoints)
    assert len(a.hit) == len(c.hit) == 64 * 1024  # nothing within min_range here
    both = a.hit & c.hit
    dev = np.linalg.norm(a.endpoints[both] - c.endpoints[both], axis=1)
    assert 0.01 < np.median(dev) < 0.02  # median |N(0, 0.02)| = 0.0135
    assert dev.max() < 0.15


def test_bad_parameters():
    with pytest.raises(GeometryError):
        Lidar(vfov_deg=(10.0, -10.0))
    with pytest.raises(GeometryError):
        Lidar(max_range=0.1, min_range=0.3)
    with pytest.raises(GeometryError):
        Lidar().scan(make_world("env1"), (0.0, 0.0, 0.0))
