"""OccupancyMap: cubes, views, point queries, growth, persistence, exports, bad input, lightness."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pyoctomap
import pytest
from octomap_ref import encode, map_voxels, octomap_insert, octomap_voxels, same

from occdiff.client.mapping import OccupancyMap, PredictionModel, SensorModel
from occdiff.client.mapping.synthetic import box_room
from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import ConfigError, DataError, GeometryError

ORIGIN = np.array([4.3, 3.6, 1.0])


@pytest.fixture(scope="module")
def scan() -> np.ndarray:
    return box_room().scan(ORIGIN, n_beams=32, n_azimuth=512, noise_m=0.01)


@pytest.fixture()
def room(scan) -> OccupancyMap:
    m = OccupancyMap(0.1)
    m.insert_scan(scan, ORIGIN, max_range=7.0)
    return m


def _box_lattice(origin, shape):
    nz, nx, ny = shape
    z, x, y = np.meshgrid(np.arange(nz), np.arange(nx), np.arange(ny), indexing="ij")
    return np.stack([x + origin[0], y + origin[1], z + origin[2]], axis=-1).reshape(-1, 3)


def _reference_cube(m: OccupancyMap, origin, shape, view):
    """The ternary cube from point queries (numpy lookups), to check the numba cut against."""
    ijk = _box_lattice(origin, shape)
    centers = m.voxel_center(ijk)
    p = m.probability(centers, view)
    known = m.is_observed(centers) if view == "sensor" else m.log_odds(ijk, "merged")[1] | (p == 1.0)
    cube = np.where(known, np.where(p >= 0.5, OCCUPIED, FREE), UNKNOWN).astype(np.uint8)
    return cube.reshape(shape)


def test_extract_cube_is_the_lattice_aligned_cube_nearest_the_center(room):
    cube, origin = room.extract_cube(ORIGIN, DEFAULT_GEOMETRY)
    assert origin == DEFAULT_GEOMETRY.origin_for_center(ORIGIN)
    assert cube.shape == DEFAULT_GEOMETRY.shape and cube.dtype == np.uint8
    assert np.array_equal(cube, _reference_cube(room, origin, cube.shape, "sensor"))
    counts = np.bincount(cube.ravel(), minlength=3)
    assert counts[UNKNOWN] > 0 and counts[FREE] > 0 and counts[OCCUPIED] > 0
    # the sensor's own voxel is free; the floor's top layer (z in [-0.1, 0)) is seen from 3.35 m out
    # (the lowest beam points 16.6 degrees down) and unknown right under the sensor
    sx, sy, sz = room.voxel_index(ORIGIN)[0] - np.array(origin)
    floor = cube[sz - 10]
    assert cube[sz, sx, sy] == FREE
    assert floor[sx, sy] == UNKNOWN and (floor == OCCUPIED).sum() > 100


def test_cut_crossing_chunks_and_the_unknown_outside_matches_point_queries(room):
    # a box that straddles chunk borders, negative indices and space no scan reached
    lo, shape = (-20, -7, -3), (21, 37, 19)
    for view in ("sensor", "merged"):
        assert np.array_equal(room.cut_box(lo, shape, view), _reference_cube(room, lo, shape, view))
    far = room.cut_box((900, 900, 900), (3, 4, 5))
    assert far.shape == (3, 4, 5) and not far.any()


def test_probability_and_is_observed(room, scan):
    # the map sees float32 points, as OctoMap does: query the same numbers
    ends = scan.astype(np.float32)[np.linalg.norm(scan - ORIGIN, axis=1) <= 6.99]
    # one scan: every end point's voxel got its hit (hits win over misses within a scan)
    assert room.is_observed(ends).all()
    assert np.allclose(room.probability(ends, "sensor"), 0.7)
    free_point = ORIGIN[None] + [[0.5, 0.0, 0.0]]
    unknown_point = np.array([[40.0, 40.0, 40.0]])
    pts = np.concatenate([free_point, unknown_point])
    assert room.is_observed(pts).tolist() == [True, False]
    p = room.probability(pts, "sensor")
    assert np.isclose(p[0], 0.4) and p[1] == 0.5
    assert np.array_equal(room.probability(pts, "merged"), p)  # nothing merged yet
    assert room.probability(ORIGIN).shape == (1,)


def test_scans_far_apart_grow_the_map_without_touching_what_was_there(scan):
    a = OccupancyMap(0.1)
    a.insert_scan(scan, ORIGIN, max_range=7.0)
    ref = map_voxels(a)
    shift = np.array([-61.3, 47.9, -3.0])  # other chunks, negative indices: the table grows twice
    a.insert_scan(scan + shift, ORIGIN + shift, max_range=7.0)
    b = OccupancyMap(0.1)
    b.insert_scan(scan + shift, ORIGIN + shift, max_range=7.0)
    keys, vals = map_voxels(a)
    first = np.isin(keys, ref[0])
    assert same((keys[first], vals[first]), ref)
    assert same((keys[~first], vals[~first]), map_voxels(b))
    lo, hi = a.bounds()
    assert lo[0] < -500 and hi[1] > 500


def test_kernel_restarts_when_table_or_pools_run_out(scan, monkeypatch):
    """With no pre-growing and a one-chunk pool the kernel stops hundreds of times to let the store
    grow; the result must not change."""
    ref = OccupancyMap(0.1)
    ref.insert_scan(scan, ORIGIN, max_range=7.0)
    monkeypatch.setattr(OccupancyMap, "_pregrow", lambda *a, **k: None)
    m = OccupancyMap(0.1, initial_chunks=1)
    stats = m.insert_scan(scan, ORIGIN, max_range=7.0)
    assert same(map_voxels(m), map_voxels(ref))
    assert stats.hits + stats.misses == ref.n_observed


def test_more_than_255_scans_wrap_the_stamp_safely():
    rng = np.random.default_rng(3)
    m = OccupancyMap(0.1)
    tree = pyoctomap.OcTree(0.1)
    o = np.array([0.05, 0.05, 0.05])
    for _ in range(300):
        pts = o + rng.normal(0, 0.6, (6, 3))
        m.insert_scan(pts, o)
        octomap_insert(tree, pts, o, None)
    assert m.scans == 300
    assert same(map_voxels(m), octomap_voxels(tree))


def test_nan_points_are_skipped(scan):
    a = OccupancyMap(0.1)
    b = OccupancyMap(0.1)
    noisy = scan.copy()
    noisy[::5] = np.nan
    noisy[1::7, 1] = np.inf
    finite = noisy[np.isfinite(noisy).all(axis=1)]
    sa = a.insert_scan(noisy, ORIGIN, max_range=7.0)
    b.insert_scan(finite, ORIGIN, max_range=7.0)
    assert sa.points == len(finite)
    assert same(map_voxels(a), map_voxels(b))
    assert a.insert_scan(np.full((4, 3), np.nan), ORIGIN) == (0, 0, 0)


@pytest.mark.parametrize("points, origin, field", [
    (np.zeros((5, 2)), ORIGIN, "points"),
    (np.zeros(3), ORIGIN, "points"),
    ("not points", ORIGIN, "points"),
    (np.zeros((5, 3)), [np.nan, 0, 0], "origin"),
    (np.zeros((5, 3)), [0, 0], "origin"),
    (np.array([[4000.0, 0, 0]]), ORIGIN, "points"),
])
def test_bad_scans_raise_precise_errors(points, origin, field):
    m = OccupancyMap(0.1)
    with pytest.raises(GeometryError) as err:
        m.insert_scan(points, origin)
    assert err.value.field == field
    assert m.n_observed == 0


def test_bad_arguments_raise_precise_errors(room):
    with pytest.raises(GeometryError, match="max_range"):
        room.insert_scan(np.ones((2, 3)), ORIGIN, max_range=-1.0)
    with pytest.raises(GeometryError, match="voxel size"):
        room.extract_cube(ORIGIN, CubeGeometry(voxel_size=0.2))
    with pytest.raises(GeometryError, match="origin"):
        room.cut((1.5, 2, 3))
    with pytest.raises(ConfigError, match="view"):
        room.cut_box((0, 0, 0), (2, 2, 2), view="both")  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="shape"):
        room.cut_box((0, 0, 0), (0, 2, 2))
    with pytest.raises(GeometryError, match="limit"):
        room.cut_box((0, 0, 0), (1000, 1000, 1000))
    with pytest.raises(GeometryError):
        room.probability([[np.nan, 0, 0]])
    with pytest.raises(ConfigError):
        OccupancyMap(0.0)
    with pytest.raises(ConfigError):
        SensorModel(prob_hit=0.4)
    with pytest.raises(ConfigError):
        SensorModel(clamp_max=1.0)
    with pytest.raises(ConfigError):
        OccupancyMap(0.1, prediction=PredictionModel(clamp_max=0.99))  # outside the sensor clamp


def _state(m: OccupancyMap) -> dict[str, np.ndarray]:
    st = m.store
    return {"sensor": st.sensor[st.used()], "merged": st.merged[st.used()], "flags": st.flags[st.used()],
            "table": st.table}


def test_save_load_is_lossless(tmp_path, room, scan):
    g = CubeGeometry(shape=(8, 16, 16), z_below=0.4)
    origin = g.origin_for_center(ORIGIN + [-3.8, 0.0, -1.0])  # floor and wall corner: seen and unknown
    rng = np.random.default_rng(0)
    assert room.merge(origin, g, rng.random((3, *g.shape)) < 0.3, method="pmm") > 0
    assert room.merge(origin, g, rng.random(g.shape) < 0.3, method="osmm") > 0
    known = {v: int((room.cut(origin, g, v) != UNKNOWN).sum()) for v in ("sensor", "merged")}
    assert 0 < known["sensor"] < known["merged"]
    path = room.save(tmp_path / "map")
    assert path.suffix == ".npz"
    back = OccupancyMap.load(path)
    assert back.resolution == room.resolution and back.sensor == room.sensor and back.prediction == room.prediction
    assert back.scans == room.scans
    for k, v in _state(room).items():
        assert np.array_equal(v, _state(back)[k]), k
    for view in ("sensor", "merged"):
        assert np.array_equal(back.cut(origin, g, view), room.cut(origin, g, view))
    # and it keeps working the same way
    for m in (room, back):
        m.insert_scan(scan + 0.31, ORIGIN + 0.31, max_range=7.0)
    for k, v in _state(room).items():
        assert np.array_equal(v, _state(back)[k]), k


def test_copy_is_independent(room, scan):
    c = room.copy()
    c.insert_scan(scan + 1.0, ORIGIN + 1.0)
    assert c.n_observed > room.n_observed
    assert same(map_voxels(room.copy()), map_voxels(room))


def test_a_copy_allocating_chunks_leaves_the_original_table_alone(room):
    # chunks created in the copy inside the table's current extent (no table growth)
    table = room.store.table
    free = np.argwhere(table < 0)
    assert len(free), "the room's table has no empty entry to allocate"
    lo = (free[0] + room.store.table_lo) * 16
    before = table.copy()
    c = room.copy()
    g = CubeGeometry(shape=(4, 4, 4), z_below=0.0)
    c.merge(tuple(int(v) for v in lo), g, np.ones(g.shape, bool), method="pmm")
    assert c.store.count > room.store.count
    assert np.array_equal(room.store.table, before)
    assert room.store.table.max() < room.store.count


def test_load_rejects_what_is_not_a_map(tmp_path):
    with pytest.raises(DataError):
        OccupancyMap.load(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError):
        OccupancyMap.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", meta=np.array('{"format": "something-else"}'))
    with pytest.raises(DataError, match="format"):
        OccupancyMap.load(tmp_path / "other.npz")
    np.savez(tmp_path / "broken.npz", meta=np.array("{not json"))
    with pytest.raises(DataError):
        OccupancyMap.load(tmp_path / "broken.npz")


@pytest.mark.slow
def test_export_octomap_bt_and_ot_read_back_in_pyoctomap(tmp_path, room):
    before = _state(room)
    bt = room.export_octomap(tmp_path / "map.bt")
    ot = room.export_octomap(tmp_path / "map.ot")
    for k, v in before.items():  # writeBinary mutates only its own throw-away tree
        assert np.array_equal(v, _state(room)[k])
    tree = pyoctomap.OcTree(0.1)
    assert tree.readBinary(str(bt))
    keys, vals = octomap_voxels(tree)
    ours = map_voxels(room)
    assert np.array_equal(keys, ours[0])
    thr = room.sensor.threshold_log
    assert np.array_equal(vals >= thr, ours[1] >= thr)  # .bt keeps occupied / free
    full = pyoctomap.OcTree(0.1).read(str(ot))
    assert same(octomap_voxels(full), ours)  # .ot keeps the exact log-odds
    with pytest.raises(ConfigError):
        room.export_octomap(tmp_path / "map.txt")


def test_export_ply(tmp_path, room):
    g = CubeGeometry(shape=(8, 16, 16), z_below=0.4)
    room.merge(g.origin_for_center(ORIGIN + [0.0, 0.0, 2.1]), g, np.ones(g.shape, dtype=bool), method="pmm")
    path = room.export_ply(tmp_path / "map.ply")
    data = path.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    n = int(header.split(b"element vertex ")[1].split(b"\n")[0])
    occ = room.occupied_voxels("merged")
    assert n == len(occ) and len(body) == n * 15
    rec = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    red = rec["r"] > rec["g"]
    assert red.sum() == len(room.predicted_voxels()) > 0
    assert np.array_equal(np.sort(encode(np.floor(np.stack([rec["x"], rec["y"], rec["z"]], 1) / 0.1))),
                          np.sort(encode(occ)))


def test_import_is_light():
    """``occdiff.client`` and the map, merge and frontier modules import without numba, scipy or torch,
    in well under half a second of CPU time (the kernels compile or load on first use)."""
    code = ("import sys, time; t = time.process_time(); "
            "import occdiff.client, occdiff.client.mapping, occdiff.client.mapping.merge, occdiff.client.frontiers; "
            "dt = time.process_time() - t; "
            "print(dt, *[m in sys.modules for m in ('numba', 'scipy', 'torch', 'occdiff.server', 'pyoctomap')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[1:] == ["False"] * 5
    assert float(out[0]) < 0.5


def test_merges_from_another_thread_while_scanning(scan):
    """Prediction callbacks may merge while the main loop inserts scans (the kernels drop the GIL;
    the map's lock serialises them). Disjoint regions: the result must equal doing it in sequence."""
    import threading

    g = CubeGeometry(shape=(8, 16, 16), z_below=0.4)
    rng = np.random.default_rng(5)
    preds = [(g.origin_for_center((100.0 + 2 * k, -50.0, 1.0)), rng.random((3, *g.shape)) < 0.3) for k in range(30)]
    shifts = [np.array([0.37 * k, 0.11 * k, 0.0]) for k in range(6)]

    def merges(m: OccupancyMap) -> None:
        for origin, p in preds:
            m.merge(origin, g, p)

    def scans(m: OccupancyMap) -> None:
        for d in shifts:
            m.insert_scan(scan + d, ORIGIN + d, max_range=7.0)

    seq = OccupancyMap(0.1, initial_chunks=1)
    scans(seq)
    merges(seq)
    par = OccupancyMap(0.1, initial_chunks=1)
    t = threading.Thread(target=merges, args=(par,))
    t.start()
    scans(par)
    t.join()
    assert same(map_voxels(par), map_voxels(seq))
    for origin, _ in preds:
        assert np.array_equal(par.cut(origin, g, "merged"), seq.cut(origin, g, "merged"))
