"""Robustness variants: rotated and resampled worlds, lost returns, occupied-only observations, and the
dataset parameters that draw them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import DataError
from occdiff.sim.buildings import make_world
from occdiff.sim.dataset import DatasetParams, world_cubes
from occdiff.sim.lidar import Lidar, Scan
from occdiff.sim.observe import Observer
from occdiff.sim.raycast import cast
from occdiff.sim.trajectory import is_collision_free, trajectory
from occdiff.sim.variants import (
    drop_returns,
    glass_panes,
    glass_returns,
    mislocalise,
    occupied_only,
    pose_error,
    resample_world,
    rotate_world,
    shear_world,
)
from occdiff.sim.world import World


def wall_world() -> World:
    """A 1-voxel-thick wall along y at x = 0 (i = 0), 4 m long, 2 m high, with a floor plan beside it."""
    ijk = np.array([(0, j, k) for j in range(-20, 20) for k in range(0, 20)])
    w = World.from_voxels("wall", ijk, margin=30)
    plan = np.zeros((w.hi[0] - w.lo[0], w.hi[1] - w.lo[1]), dtype=bool)
    plan[-w.lo[0] + 5:-w.lo[0] + 25, 5:-5] = True  # x in [0.5, 2.5) m
    return World(name=w.name, lo=w.lo, hi=w.hi, index=w.index, pool=w.pool, free_2d=plan, meta={})


def test_quarter_turn_moves_the_wall_exactly():
    w = wall_world()
    r = rotate_world(w, 90.0)
    occ = r.occupied_voxels()
    # x = 0 becomes y = const about the box centre: a wall along x, one voxel thick
    assert len(np.unique(occ[:, 1])) == 1 and np.ptp(occ[:, 0]) == 39 and r.n_occupied == w.n_occupied
    assert r.meta["yaw_deg"] == 90.0


@pytest.mark.parametrize("yaw", [10.0, 30.0, 45.0, 67.0])
def test_a_thin_wall_at_any_angle_stops_every_ray(yaw):
    w = wall_world()
    r = rotate_world(w, yaw)
    centre = (np.asarray(w.lo[:2]) + np.asarray(w.hi[:2])) / 2 * w.voxel_size
    th = math.radians(yaw)
    normal = np.array([math.cos(th), math.sin(th), 0.0])  # the wall's normal after rotation
    along = np.array([-math.sin(th), math.cos(th), 0.0])
    hits = 0
    for t in np.linspace(-1.5, 1.5, 61):  # rays through the wall's middle, 1 m in front of it
        wall_pt = np.array([*centre, 0.0]) + along * t + np.array([0.0, 0.0, 1.0])
        origin = wall_pt - normal * 1.0
        r_hit = cast(r, origin, normal[None, :], 3.0)[0, 1]
        hits += bool(np.isfinite(r_hit))
    assert hits == 61
    # surfaces grow by the supersampling only a little
    assert w.n_occupied <= r.n_occupied <= 2.5 * w.n_occupied


@pytest.mark.slow
def test_a_rotated_building_keeps_a_collision_free_tour():
    w = make_world(3)
    r = rotate_world(w, 30.0)
    poses = trajectory(r, seed=3)
    assert len(poses) > 50 and is_collision_free(r, poses)
    assert rotate_world(w, 0.0) is w and rotate_world(w, 360.0) is w
    with pytest.raises(DataError, match="yaw"):
        rotate_world(w, float("nan"))


@pytest.mark.parametrize("shear", [15.0, -30.0])
def test_a_sheared_wall_leans_and_stops_every_ray(shear):
    w = wall_world()  # a wall along y at x = 0
    r = shear_world(w, shear)
    occ = r.occupied_voxels()
    # the wall now runs at `shear` degrees to the y axis: a line fit of x against y has slope tan(shear)
    slope = np.polyfit(occ[:, 1].astype(float), occ[:, 0].astype(float), 1)[0]
    assert slope == pytest.approx(math.tan(math.radians(shear)), abs=0.03)
    assert r.meta["shear_deg"] == shear
    centre = (np.asarray(w.lo[:2]) + np.asarray(w.hi[:2])) / 2 * w.voxel_size
    t = math.tan(math.radians(shear))
    hits = 0
    for y in np.linspace(-1.5, 1.5, 61):  # rays along +x through the leaning wall, 1 m in front of it
        origin = np.array([centre[0] + t * y - 1.0, centre[1] + y, 1.0])
        hits += bool(np.isfinite(cast(r, origin, np.array([[1.0, 0.0, 0.0]]), 3.0)[0, 1]))
    assert hits == 61


def test_a_sheared_building_keeps_a_collision_free_tour_and_bad_shears_are_refused():
    w = make_world(3)
    r = shear_world(w, 20.0)
    poses = trajectory(r, seed=3)
    assert len(poses) > 50 and is_collision_free(r, poses)
    assert shear_world(w, 0.0) is w
    for bad in (40.0, float("nan")):
        with pytest.raises(DataError, match="shear"):
            shear_world(w, bad)
    with pytest.raises(DataError, match="shear_deg"):
        DatasetParams(shear_deg=(0.0, 50.0))


def test_resampling_a_coarse_source_thickens_surfaces_in_the_same_box():
    w = wall_world()
    assert resample_world(w, 0.1) is w
    assert resample_world(w, 0.05).n_occupied == w.n_occupied  # a finer source holds the same lattice
    coarse = resample_world(w, 0.2)
    assert (coarse.lo, coarse.hi) == (w.lo, w.hi) and coarse.free_2d is w.free_2d
    xs = np.unique(coarse.occupied_voxels()[:, 0])
    assert len(xs) == 2 and 0 in xs  # 0.2 m cells: the wall is two voxels thick now
    assert coarse.meta["source_voxel"] == 0.2
    with pytest.raises(DataError, match="source_voxel"):
        resample_world(w, 1.0)


def test_dropped_returns_and_occupied_only():
    rng = np.random.default_rng(0)
    scan = Scan(endpoints=np.zeros((10_000, 3), np.float32), hit=np.ones(10_000, bool), origin=np.zeros(3))
    kept = drop_returns(scan, 0.3, rng)
    assert 6_700 < len(kept.hit) < 7_300 and drop_returns(scan, 0.0, rng) is scan
    with pytest.raises(DataError, match="dropout"):
        drop_returns(scan, 1.0, rng)
    cube = np.array([[[UNKNOWN, FREE, OCCUPIED]]], dtype=np.uint8)
    assert occupied_only(cube).tolist() == [[[UNKNOWN, UNKNOWN, OCCUPIED]]] and cube[0, 0, 1] == FREE


def test_glass_loses_the_returns_of_window_panes_only():
    w = wall_world()  # the wall at x = 0-0.1 m, 4 m long, 2 m high; floor_z 0
    desk = World.from_voxels("desk", np.array([(5, j, k) for j in range(-20, 20) for k in range(0, 12)]), margin=30)
    assert glass_panes(desk, 1.0, np.random.default_rng(0)).share == 0.0  # 1.2 m high: not through the band
    none, every = (glass_panes(w, f, np.random.default_rng(0)) for f in (0.0, 1.0))
    assert not none.columns.any() and np.count_nonzero(every.columns) == 40 and (every.k0, every.k1) == (9, 20)
    half = glass_panes(w, 0.5, np.random.default_rng(3))
    assert 0 < np.count_nonzero(half.columns) < 40 and np.count_nonzero(half.columns) % 10 == 0  # 1 m panes
    scan = Lidar(columns=256, mount_height=1.0, max_range=5.0).cast(w, (1.0, 0.0, 0.0, math.pi),
                                                                     rng=np.random.default_rng(1))
    assert glass_returns(scan, w, none) is scan
    kept = glass_returns(scan, w, every)
    z_all, z_kept = scan.points[:, 2], kept.points[:, 2]
    assert np.count_nonzero((z_all > 0.95) & (z_all < 1.95)) > 1000
    # every window return is lost (but a few grazing the wall's ends, where noise carries them past it)
    assert not np.any((z_kept > 0.95) & (z_kept < 1.95) & (np.abs(kept.points[:, 1]) < 1.9))
    assert np.count_nonzero(z_kept < 0.85) == np.count_nonzero(z_all < 0.85)  # the wall below the sill stays
    assert len(kept.hit) < len(scan.hit) and kept.origin is scan.origin
    with pytest.raises(DataError, match="glass fraction"):
        glass_panes(w, 1.5, np.random.default_rng(0))


def test_a_mislocalised_scan_turns_about_the_sensor_and_moves_with_it():
    ends = np.array([[3.0, 1.0, 1.0], [1.0, 3.0, 0.5]], np.float32)
    scan = Scan(endpoints=ends, hit=np.array([True, False]), origin=np.array([1.0, 1.0, 1.0]))
    assert mislocalise(scan, (0, 0, 0), (0, 0, 0)) is scan
    turned = mislocalise(scan, (0.1, -0.2, 0.05), (0.0, 0.0, math.pi / 2))
    assert turned.origin == pytest.approx([1.1, 0.8, 1.05])
    # the ray along +x now runs along +y from the moved sensor, and the one along +y along -x; ranges kept
    assert turned.endpoints[0] == pytest.approx([1.1, 2.8, 1.05], abs=1e-6)
    assert turned.endpoints[1] == pytest.approx([-0.9, 0.8, 0.55], abs=1e-6)
    assert turned.hit.tolist() == [True, False]
    tilted = mislocalise(scan, (0, 0, 0), (0.0, math.radians(-10), 0.0))  # pitch: +x rays climb
    assert tilted.endpoints[0, 2] == pytest.approx(1.0 + 2.0 * math.sin(math.radians(10)), abs=1e-6)
    with pytest.raises(DataError, match="pose error"):
        mislocalise(scan, (0, 0), (0, 0, 0))
    shift, angles = pose_error(np.random.default_rng(0), 0.0, 0.0)
    assert not shift.any() and not angles.any()
    draws = [pose_error(np.random.default_rng(s), 0.05, 2.0) for s in range(400)]
    assert np.std([d[0] for d in draws]) == pytest.approx(0.05, rel=0.15)
    yaw, roll = np.degrees([d[1][2] for d in draws]), np.degrees([d[1][0] for d in draws])
    assert np.std(yaw) == pytest.approx(2.0, rel=0.15) and np.std(roll) == pytest.approx(1.0, rel=0.15)
    for bad in ((-0.01, 1.0), (0.6, 1.0), (0.05, 11.0), (float("nan"), 1.0)):
        with pytest.raises(DataError, match="noise"):
            pose_error(np.random.default_rng(0), *bad)


def test_localisation_error_smears_the_wall_of_the_map():
    """A wall scanned from 8 poses: with a perfect pose its map is one voxel thick; with localisation error per
    scan, returns land in the voxels either side of it, and the map's wall thickens with the error."""
    w = wall_world()
    lidar = Lidar(columns=256, mount_height=1.0, max_range=5.0, range_noise=0.0)

    def wall_columns(sigma_m: float, sigma_deg: float) -> int:
        obs, rng = Observer(w), np.random.default_rng(4)
        for x in np.linspace(0.8, 2.2, 8):
            scan = mislocalise(lidar.cast(w, (float(x), 0.0, 0.0, math.pi), rng=rng),
                               *pose_error(rng, sigma_m, sigma_deg))
            obs.integrate(scan.endpoints, scan.origin, hit=scan.hit)
        seen = obs.cube((-10, -10, 5), CubeGeometry(shape=(5, 20, 20), voxel_size=0.1, z_below=0.0))
        return len(np.unique(np.nonzero(seen == OCCUPIED)[1]))  # x layers holding an occupied voxel

    assert wall_columns(0.0, 0.0) == 1 and wall_columns(0.05, 1.0) >= 2 and wall_columns(0.1, 2.0) >= 3


@pytest.mark.slow
def test_dataset_variants_are_drawn_per_world():
    small = {"cubes_per_world": 4, "max_poses": 5, "lidar_columns": 256, "fc_candidates": 8}
    base = world_cubes(0, 5, DatasetParams(**small))
    low = world_cubes(0, 5, DatasetParams(**small, sensor_height=(0.4, 0.4), occupied_only=1.0,
                                          yaw_deg=(30.0, 30.0), dropout=(0.2, 0.2)))
    assert not np.any(low["observed"] == FREE) and np.any(base["observed"] == FREE)
    rc = low["kind"] == 0
    lidar_z = float(low["center"][rc][0, 2])
    assert lidar_z == pytest.approx(0.4, abs=1e-6)  # the sensor 0.4 m above the floor (floor_z = 0)
    assert not np.array_equal(base["truth"], low["truth"])
    blurred = world_cubes(0, 5, DatasetParams(**small, pose_noise=(0.05, 0.05), angle_noise=(1.0, 1.0)))
    assert not np.array_equal(base["observed"], blurred["observed"])

    def precision(cubes):  # the share of observed occupied voxels that are occupied in the truth
        seen = cubes["observed"] == OCCUPIED
        return np.count_nonzero(seen & (cubes["truth"] == OCCUPIED)) / np.count_nonzero(seen)

    assert precision(blurred) < precision(base) - 0.2  # the smeared walls lie off the exact truth
    sheared = world_cubes(0, 5, DatasetParams(**small, shear_deg=(25.0, 25.0)))
    assert not np.array_equal(base["truth"], sheared["truth"])
    assert np.array_equal(base["truth"], world_cubes(0, 5, DatasetParams(**small, shear_deg=(0.0, 0.0)))["truth"])
    glassy = world_cubes(0, 5, DatasetParams(**small, glass=(1.0, 1.0)))  # every window lost: same truth, less seen
    assert np.array_equal(base["truth"][base["kind"] == 0], glassy["truth"][glassy["kind"] == 0])  # same RC cubes
    same = np.all(base["origin"] == glassy["origin"], axis=1)  # frontier cubes follow what was seen

    def hidden_walls(cubes):  # occupied truth the observations do not hold
        return np.count_nonzero((cubes["truth"][same] == OCCUPIED) & (cubes["observed"][same] != OCCUPIED))

    assert same.sum() >= 2 and hidden_walls(glassy) > hidden_walls(base)
    with pytest.raises(DataError, match="sensor_height"):
        DatasetParams(sensor_height=(1.5, 1.0))
    with pytest.raises(DataError, match="occupied_only"):
        DatasetParams(occupied_only=2.0)
    with pytest.raises(DataError, match="pose_noise"):
        DatasetParams(pose_noise=(0.0, 0.8))
    with pytest.raises(DataError, match="angle_noise"):
        DatasetParams(angle_noise=(2.0, 1.0))


def test_lidar_mount_height_is_what_the_dataset_draws():
    assert Lidar(mount_height=0.35).mount_height == 0.35


def test_paint_voxels_marks_the_voxels_inside_the_box_only():
    from occdiff.sim.world import ChunkedGrid

    grid = ChunkedGrid((-5, -5, 0), (40, 40, 20))
    grid.paint_voxels(np.array([[0, 0, 0], [17, 33, 19], [-5, -5, 0], [40, 0, 0], [0, 0, -1]]))
    w = World.from_grid("g", grid)
    assert sorted(map(tuple, w.occupied_voxels().tolist())) == [(-5, -5, 0), (0, 0, 0), (17, 33, 19)]
    assert World.from_voxels("v", w.occupied_voxels()).n_occupied == 3


@pytest.mark.slow
def test_cube_anchor_height_cuts_from_the_floor_not_the_sensor():
    small = {"cubes_per_world": 4, "max_poses": 5, "lidar_columns": 256, "fc_candidates": 8, "rc_fraction": 0.5,
             "fc_fraction": 0.5, "sensor_height": (1.5, 1.5)}
    around = world_cubes(0, 5, DatasetParams(**small))
    anchored = world_cubes(0, 5, DatasetParams(**small, cube_anchor_height=1.0))
    geo = DatasetParams().cube_geometry
    assert np.allclose(around["center"][:, 2], 1.5)  # the sensor's height (floor_z = 0)
    assert np.allclose(anchored["center"][:, 2], 1.0)  # the floor's surface plus 1.0 m, RC and FC alike
    assert np.array_equal(anchored["origin"][:, :2], around["origin"][:, :2])  # same poses, same frontiers
    assert np.all(anchored["origin"][:, 2] == around["origin"][:, 2] - 5)  # 0.5 m lower: five voxels
    assert np.all(anchored["origin"][:, 2] == int(np.floor((1.0 - geo.z_below) / geo.voxel_size + 0.5)))
    with pytest.raises(DataError, match="cube_anchor_height"):
        DatasetParams(cube_anchor_height=3.0)
