"""The map's sensor layer equals OctoMap's (pyoctomap ``insertPointCloud``) voxel for voxel, bit for bit."""

from __future__ import annotations

import numpy as np
import pyoctomap
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from octomap_ref import encode, map_voxels, octomap_insert, octomap_voxels, same

from occdiff.client.mapping import OccupancyMap, SensorModel
from occdiff.client.mapping.synthetic import box_room


@pytest.fixture(scope="module")
def room_scans() -> list[tuple[np.ndarray, np.ndarray]]:
    """Four full OS1-64-like scans (65,536 beams) of a room with a door onto a corridor: ranges up to
    ~18 m, so a 7 m max range cuts about 2% of the beams."""
    scene = box_room()
    origins = [np.array([4.3, 3.6, 1.0]), np.array([4.71, 3.39, 1.05]), np.array([6.02, 4.0, 0.95]),
               np.array([8.9, 4.05, 1.1])]
    return [(scene.scan(o, noise_m=0.01, seed=i), o) for i, o in enumerate(origins)]


@pytest.mark.slow
def test_real_scans_match_octomap_voxel_for_voxel(room_scans):
    m = OccupancyMap(0.1)
    tree = pyoctomap.OcTree(0.1)
    for pts, o in room_scans:
        m.insert_scan(pts, o, max_range=7.0)
        octomap_insert(tree, pts, o, 7.0)
    ours, ref = map_voxels(m), octomap_voxels(tree)
    assert len(ref[0]) > 150_000
    assert same(ours, ref)  # same voxels, bit-identical float32 log-odds
    # the merged layer equals the sensor layer while nothing was merged
    assert same(map_voxels(m, "merged"), ours)
    # and so do the occupied / free sets at OctoMap's threshold
    occ_ref = ref[0][ref[1] >= tree.getOccupancyThresLog()]
    free_ref = ref[0][ref[1] < tree.getOccupancyThresLog()]
    assert np.array_equal(np.sort(encode(m.occupied_voxels())), occ_ref)
    assert np.array_equal(np.sort(encode(m.free_voxels())), free_ref)


@pytest.mark.slow
def test_unlimited_range_and_discretize_match_octomap(room_scans):
    """Whole beams (``max_range=None``): the ones through the door run 18 m down the corridor; then a
    discretized scan (OctoMap's ``discretize=True``) on top."""
    (pts, o), (pts2, o2) = room_scans[:2]
    m = OccupancyMap(0.1)
    m.insert_scan(pts, o)
    m.insert_scan(pts2, o2, max_range=7.0, discretize=True)
    tree = pyoctomap.OcTree(0.1)
    octomap_insert(tree, pts, o, None)
    octomap_insert(tree, pts2, o2, 7.0, discretize=True)
    assert same(map_voxels(m), octomap_voxels(tree))


@pytest.mark.slow
def test_non_default_sensor_model_matches_octomap(room_scans):
    sensor = SensorModel(prob_hit=0.9, prob_miss=0.2, clamp_min=0.2, clamp_max=0.9)
    m = OccupancyMap(0.1, sensor=sensor)
    tree = pyoctomap.OcTree(0.1)
    tree.setProbHit(0.9)
    tree.setProbMiss(0.2)
    tree.setClampingThresMin(0.2)
    tree.setClampingThresMax(0.9)
    for pts, o in room_scans[:3]:
        m.insert_scan(pts[::7], o, max_range=5.0)
        octomap_insert(tree, pts[::7], o, 5.0)
    assert same(map_voxels(m), octomap_voxels(tree))


coords = st.one_of(
    st.floats(-3.0, 3.0, allow_nan=False, width=32),
    st.integers(-30, 30).map(lambda i: i * 0.1),  # exactly on voxel faces
    st.integers(-60, 60).map(lambda i: i * 0.05),  # faces and centres
)
point = st.tuples(coords, coords, coords)


@settings(max_examples=120, deadline=None)
# a subnormal origin coordinate next to 0: the cells differ, the squared float32 difference underflows
@example(origin=(0.0, 0.0, -1.401298464324817e-45), pts=[(0.0, 0.0, 0.0)], max_range=None, resolution=0.1,
         discretize=False, lazy_eval=False)
@given(origin=point, pts=st.lists(point, min_size=1, max_size=40),
       max_range=st.sampled_from([None, 0.35, 1.0, 2.5]), resolution=st.sampled_from([0.1, 0.05, 0.25]),
       discretize=st.booleans(), lazy_eval=st.booleans())
def test_random_rays_match_octomap(origin, pts, max_range, resolution, discretize, lazy_eval):
    """Edge cases: end points and origins on voxel faces, axis-aligned beams, beams inside one voxel,
    repeated points, max-range cuts, other resolutions; OctoMap's discretize and lazy_eval options
    (lazy_eval only defers inner nodes, so leaves must not change)."""
    o = np.asarray(origin, dtype=np.float64)
    p = np.asarray(pts, dtype=np.float64)
    m = OccupancyMap(resolution)
    m.insert_scan(p, o, max_range=max_range, discretize=discretize)
    m.insert_scan(p[::-1], o + 0.013, max_range=max_range, discretize=discretize)
    tree = pyoctomap.OcTree(resolution)
    octomap_insert(tree, p, o, max_range, discretize=discretize, lazy_eval=lazy_eval)
    octomap_insert(tree, p[::-1], o + 0.013, max_range, discretize=discretize, lazy_eval=lazy_eval)
    assert same(map_voxels(m), octomap_voxels(tree))
