"""Procedural buildings: determinism, content, memory, cube cutting."""

from __future__ import annotations

import numpy as np
import pytest

from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import DataError, GeometryError
from occdiff.sim.buildings import Plan, make_world
from occdiff.sim.world import CHUNK, ChunkedGrid, World


def test_same_seed_same_world_other_seed_other_world():
    a, b, c = make_world(7), make_world(7), make_world(8)
    assert a.bounds == b.bounds and np.array_equal(a.index, b.index) and np.array_equal(a.pool, b.pool)
    assert a.meta["waypoints"] == b.meta["waypoints"]
    assert not (a.bounds == c.bounds and np.array_equal(a.index, c.index) and np.array_equal(a.pool, c.pool))
    assert make_world("7").name == a.name


@pytest.mark.parametrize("name", ["env1", "env2", 0, 3])
def test_surfaces_not_solids(name):
    w = make_world(name)
    lo, hi = w.bounds
    # a horizontal slice at 1.2 m: walls are thin lines, the plan's free cells are free there
    sl = w.occupied_block((lo[0], lo[1], 12), (hi[0] - lo[0], hi[1] - lo[1], 1))[:, :, 0]
    assert 0.005 < sl.mean() < 0.2
    assert not np.any(sl & w.free_2d)  # nothing stands where the robot may
    # floor under the robot at k=-1 (top face z=0), head room above it, a ceiling 2.4-3.2 m up
    cells = np.argwhere(w.free_2d)[::997] + np.asarray(lo[:2])
    tall = 0
    for i, j in cells:
        col = w.occupied(np.array([[i, j, k] for k in range(lo[2], hi[2])]))
        ks = np.arange(lo[2], hi[2])[col]
        assert -1 in ks, (i, j)
        assert not np.any((ks >= 0) & (ks < 20)), (i, j)  # 2.0 m clear (door lintels start at 2.0 m)
        ceiling = ks[ks >= 20].min()
        assert 20 <= ceiling <= 32, (i, j, ceiling)  # door lintels 2.0-2.2 m, ceilings 2.4-3.2 m
        tall += ceiling >= 24
    assert tall >= 0.9 * len(cells)


def test_wall_thickness_and_corridor_widths():
    for seed in range(4):
        w = make_world(seed)
        assert w.meta["wall"] in (1, 2) and w.meta["slab"] in (1, 2)
        for r in w.meta["regions"]:
            if r["kind"] == "corridor":
                a0, a1, b0, b1 = r["rect"]
                width = min(a1 - a0, b1 - b0) * 0.1
                assert 1.5 <= width <= 3.5 + 1e-9
                assert 2.4 <= r["ceil_h"] <= 3.2


@pytest.mark.slow
def test_variety_across_seeds():
    kinds, open_doors, closed_doors, loops, stairs = set(), 0, 0, 0, 0
    for seed in range(12):
        w = make_world(seed)
        stairs += len(w.meta["stairwells"])
        kinds |= {r["kind"] for r in w.meta["regions"]}
        open_doors += sum(d["open"] for d in w.meta["doors"])
        closed_doors += sum(not d["open"] for d in w.meta["doors"])
        grid = w.meta["params"]["grid"]
        loops += w.meta["params"]["edges"] > grid[0] * grid[1] - 1
    assert {"corridor", "room", "hall", "cutout", "door"} <= kinds
    assert open_doors > 5 and closed_doors > 2 and loops > 0 and stairs > 0


def test_env_layouts():
    e1, e2 = make_world("env1"), make_world("env2")
    assert e1.meta["loop"] is False and e2.meta["loop"] is True
    x1 = np.asarray(e1.meta["waypoints"])
    assert np.ptp(x1[:, 0]) > 40  # a long hallway
    x2 = np.asarray(e2.meta["waypoints"])
    assert np.ptp(x2[:, 0]) > 20 and np.ptp(x2[:, 1]) > 20  # a square
    assert sum(r["kind"] == "cutout" for r in e1.meta["regions"]) >= 5


def test_truth_cube_orientation_and_unknown_outside():
    w = World.from_voxels("one", [[3, 5, 7]], margin=1)
    origin = (0, 0, 0)
    cube = w.cube(origin, DEFAULT_GEOMETRY)
    assert cube.shape == DEFAULT_GEOMETRY.shape and cube.dtype == np.uint8
    assert cube[7, 3, 5] == OCCUPIED
    assert np.count_nonzero(cube == OCCUPIED) == 1
    # bounds [2, 5) x [4, 7) x [6, 9): free inside, unknown elsewhere
    assert cube[6, 2, 4] == FREE and cube[0, 0, 0] == UNKNOWN
    assert np.count_nonzero(cube != UNKNOWN) == 27
    with pytest.raises(GeometryError):
        w.occupied(np.zeros((4, 2), dtype=int))


def test_truth_cubes_inside_buildings_are_unknown_only_under_the_floor_surface():
    w = make_world(2)
    cells = np.argwhere(w.free_2d)
    geo = DEFAULT_GEOMETRY
    for n in np.linspace(0, len(cells) - 1, 6).astype(int):
        c = (cells[n] + np.asarray(w.lo[:2]) + 0.5) * 0.1
        origin = geo.origin_for_center((c[0], c[1], 1.0))
        cube = w.cube(origin)
        under = w.floor_k - 1 - origin[2]  # the cube layer right under the floor's surface layer
        surface = cube[under + 1] == OCCUPIED
        assert np.array_equal(cube[under] == UNKNOWN, surface)
        assert not np.any(np.delete(cube, under, axis=0) == UNKNOWN)
        assert 0.01 < np.mean(cube == OCCUPIED) < 0.5


def _building(slab: int) -> World:
    plan = Plan(60, 40, wall=2, slab=slab)
    plan.add("room", (10, 50, 10, 30), 2.6)
    return plan.to_world("slab", {"waypoints": []})


def test_truth_is_the_same_for_one_and_two_voxel_floor_slabs():
    """Whether a floor is one voxel thick or two is beyond any sensor: the truth cubes agree."""
    thin, thick = _building(1), _building(2)
    assert thin.n_occupied < thick.n_occupied
    origin = DEFAULT_GEOMETRY.origin_for_center((3.0, 2.0, 1.0))
    thin.hide_unobservable = thick.hide_unobservable = False  # the floor's rule alone
    a, b = thin.cube(origin), thick.cube(origin)
    assert np.array_equal(a, b)
    assert np.count_nonzero(a == UNKNOWN) == np.count_nonzero(a[thin.floor_k - origin[2]] == OCCUPIED) > 0
    thin.hide_under_floor = thick.hide_under_floor = False
    assert not np.array_equal(thin.cube(origin), thick.cube(origin))


def _walled(wall: int) -> World:
    plan = Plan(60, 40, wall=wall, slab=1)
    plan.add("room", (10, 50, 10, 30), 2.6)
    return plan.to_world("walls", {"waypoints": []})


@pytest.mark.parametrize("wall", [1, 2])
def test_truth_holds_the_surfaces_a_sensor_inside_can_see(wall):
    """The inner face of an outer wall is occupied truth; what lies behind it is free (one-voxel wall) or
    unknown (the far face of a two-voxel wall): never occupied, as in a map made from inside."""
    w = _walled(wall)
    origin = DEFAULT_GEOMETRY.origin_for_center((1.5, 2.0, 1.0))  # around the wall at plan x = 10 - wall .. 9
    cube = w.cube(origin)
    k = int(round(1.2 / w.voxel_size)) - origin[2]  # a layer between floor and ceiling
    row = cube[k, :, 20 - origin[1]]  # along x through the wall at plan y = 20 (inside the room's span)
    xs = np.arange(len(row)) + origin[0]
    assert row[xs == 9][0] == OCCUPIED  # the face the room sees
    assert row[xs == 10][0] == FREE  # inside the room
    behind = row[xs == 8][0]
    assert behind == (FREE if wall == 1 else UNKNOWN)
    assert not np.any(row[xs < 9] == OCCUPIED)  # nothing occupied behind the face
    w.hide_unobservable = False
    assert (w.cube(origin)[k, :, 20 - origin[1]][xs == 8][0] == OCCUPIED) == (wall == 2)


def test_map_voxels_leave_out_what_no_sensor_sees():
    thin, thick = _walled(1), _walled(2)
    assert len(thin.map_voxels()) == thin.n_occupied  # one-voxel walls and slabs: every voxel is seen
    got = thick.map_voxels()
    assert 0 < len(got) < thick.n_occupied
    hidden = thick.unobservable_block(thick.lo, tuple(int(h - lo) for h, lo in zip(thick.hi, thick.lo, strict=True)))
    assert len(got) + int(hidden.sum()) == thick.n_occupied
    thick.hide_unobservable = False
    assert len(thick.map_voxels()) == thick.n_occupied


def test_fifty_metre_building_memory():
    plan = Plan(500, 500, wall=2, slab=2)
    for a in range(20, 480, 60):  # a dense grid of corridors: surfaces everywhere
        plan.add("corridor", (a, a + 25, 10, 490), 3.2)
        plan.add("corridor", (10, 490, a, a + 25), 3.2)
    w = plan.to_world("big", {"waypoints": []})
    size = np.subtract(w.bounds_metres[1], w.bounds_metres[0])
    assert size[0] >= 50 and size[1] >= 50
    dense = np.prod(np.subtract(w.hi, w.lo))
    assert w.nbytes < dense / 2  # sparse chunks beat even a 1-byte dense grid by 2x
    assert w.nbytes < 32e6


def test_chunked_grid_painting_matches_dense():
    rng = np.random.default_rng(1)
    g = ChunkedGrid((-7, -3, -20), (40, 37, 33))
    dense = np.zeros((40, 37, 33), bool)
    for _ in range(20):
        a = rng.integers(-10, 40, 3) + np.array([-7, -3, -20])
        b = a + rng.integers(1, 12, 3)
        g.paint_box(*(int(v) for v in (a[0], b[0], a[1], b[1], a[2], b[2])))
        la, lb = np.clip(a - [-7, -3, -20], 0, [40, 37, 33]), np.clip(b - [-7, -3, -20], 0, [40, 37, 33])
        dense[la[0]:lb[0], la[1]:lb[1], la[2]:lb[2]] = True
    mask = rng.random((30, 30)) < 0.3
    k0 = rng.integers(-25, 5, (30, 30))
    k1 = k0 + rng.integers(0, 20, (30, 30))
    g.paint_columns(-10, 0, mask, k0, k1)
    for a in range(30):
        for b in range(30):
            i, j = a - 10 + 7, b + 3
            if mask[a, b] and 0 <= i < 40 and 0 <= j < 37:
                lo, hi = max(k0[a, b] + 20, 0), min(k1[a, b] + 20, 33)
                if hi > lo:
                    dense[i, j, lo:hi] = True
    w = World.from_grid("g", g)
    assert np.array_equal(w.occupied_block(w.lo, (40, 37, 33)), dense)
    assert w.pool.shape[1:] == (CHUNK, CHUNK, CHUNK)


def test_bad_world_names():
    for bad in ("env3", -1, 1.5, None, True):
        with pytest.raises(DataError):
            make_world(bad)  # type: ignore[arg-type]
