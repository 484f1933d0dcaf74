"""GBPlanner-style frontiers: graph, shortest paths, volumetric gain, Eq. 1, selection rules."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occdiff.client.frontiers import FrontierConfig, GainSensor, find_frontiers, select_frontiers
from occdiff.client.mapping import OccupancyMap
from occdiff.client.mapping.synthetic import office_floor
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import ConfigError, GeometryError

ROBOT = np.array([20.0, 7.5, 1.0])


@pytest.fixture(scope="module")
def floor_map() -> OccupancyMap:
    """The 40 m x 15 m office floor seen from three corridor poses around x = 20 m."""
    scene = office_floor()
    m = OccupancyMap(0.1)
    for x in (18.0, 20.0, 22.0):
        o = np.array([x, 7.5, 1.0])
        m.insert_scan(scene.scan(o, n_beams=32, n_azimuth=512), o, max_range=7.0)
    return m


@pytest.fixture(scope="module")
def result(floor_map):
    return select_frontiers(floor_map, ROBOT)


def test_selection_rules_hold(result):
    cfg = FrontierConfig()
    fr = result.frontiers
    assert 1 <= len(fr) <= cfg.n_max
    gains = [f.exploration_gain for f in fr]
    assert gains == sorted(gains, reverse=True)
    for i, f in enumerate(fr):
        assert np.hypot(*(f.position[:2] - ROBOT[:2])) <= cfg.max_distance
        assert f.unknown_fraction >= cfg.min_unknown_fraction and result.is_frontier[f.vertex]
        assert f.exploration_gain == result.exploration_gain[f.vertex]
        for g in fr[:i]:
            assert np.hypot(*(f.position[:2] - g.position[:2])) >= cfg.min_separation
    # a skipped candidate was either worse than the last kept one or too close to a kept one
    kept = {f.vertex for f in fr}
    for v in np.flatnonzero(result.is_frontier):
        if v in kept or len(fr) < cfg.n_max:
            if v not in kept:
                assert min(np.hypot(*(result.vertices[v, :2] - f.position[:2])) for f in fr) < cfg.min_separation
            continue
        better_than_last = result.exploration_gain[v] > fr[-1].exploration_gain
        assert not better_than_last or min(np.hypot(*(result.vertices[v, :2] - f.position[:2]))
                                           for f in fr) < cfg.min_separation


def test_graph_is_collision_free_in_known_free_space(floor_map, result):
    cfg = FrontierConfig()
    res = floor_map.resolution
    hx = round(cfg.robot_half_extent[0] / res)
    hz = round(cfg.robot_half_extent[2] / res)
    assert np.array_equal(result.vertices[0], ROBOT) and len(result.vertices) <= cfg.max_vertices
    for v in result.vertices[1:]:
        i, j, k = floor_map.voxel_index(v)[0]
        box = floor_map.cut_box((i - hx, j - hx, k - hz), (2 * hz + 1, 2 * hx + 1, 2 * hx + 1))
        assert box[hz, hx, hx] == FREE and not (box == OCCUPIED).any()
    a, b = result.vertices[result.edges[:, 0]], result.vertices[result.edges[:, 1]]
    assert (np.hypot(*(a - b)[:, :2].T) <= cfg.edge_max + 1e-9).all()
    t = np.linspace(0, 1, 25)[None, :, None]
    along = (a[:, None] + t * (b - a)[:, None]).reshape(-1, 3)
    states = floor_map.cut_box((0, 0, 10), (1, 400, 150))[0]
    idx = floor_map.voxel_index(along)
    interior = ~np.all((idx[:, :2] == floor_map.voxel_index(ROBOT)[0, :2]), axis=1)
    assert (states[idx[interior, 0], idx[interior, 1]] == FREE).all()


def test_paths_and_eq1_exploration_gain(result):
    cfg = FrontierConfig()
    dist, pred, vg = result.path_length, result.predecessor, result.volumetric_gain
    reach = np.isfinite(dist)
    assert dist[0] == 0 and reach.sum() > 50
    for v in np.flatnonzero(reach)[1:]:
        u = pred[v]
        assert u >= 0 and math.isclose(dist[v], dist[u] + np.hypot(*(result.vertices[v, :2] - result.vertices[u, :2])))
        # Eq. 1 without a direction: sum over the path's vertices of gain * exp(-lambda * distance)
        total, w = 0.0, v
        while w >= 0:
            total += vg[w] * math.exp(-cfg.lambda_distance * dist[w])
            w = pred[w]
        assert math.isclose(result.exploration_gain[v], total, rel_tol=1e-9)
    assert (vg[reach] == 60 * np.round(vg[reach] / 60)).all()  # 60 per unknown voxel, 0 otherwise
    assert (result.exploration_gain[~reach] == 0).all()


def test_exploration_direction_steers_the_best_frontier(floor_map):
    # rooms open off both sides of the corridor: the direction term picks the side
    left = select_frontiers(floor_map, ROBOT, exploration_direction=math.pi / 2).frontiers[0]
    right = select_frontiers(floor_map, ROBOT, exploration_direction=-math.pi / 2).frontiers[0]
    assert left.position[1] > ROBOT[1] + 2 and right.position[1] < ROBOT[1] - 2
    # a vector works like a yaw
    same = select_frontiers(floor_map, ROBOT, exploration_direction=(0.0, 2.0, 0.3)).frontiers[0]
    assert same.vertex == left.vertex


def test_deterministic_for_a_seed(floor_map, result):
    again = select_frontiers(floor_map, ROBOT)
    assert np.array_equal(again.vertices, result.vertices)
    assert [f.vertex for f in again.frontiers] == [f.vertex for f in result.frontiers]
    other = select_frontiers(floor_map, ROBOT, FrontierConfig(seed=1))
    assert not np.array_equal(other.vertices, result.vertices)
    assert {"cut", "vertices", "paths", "gain", "rank", "total"} <= result.timings_ms.keys()


def _disc_block(radius_vox: int = 30):
    """A standalone block: known free inside a disc at the sensor's height (with a floor), unknown
    outside; one obstacle pillar."""
    nz, nx, ny = 9, 121, 121
    block = np.zeros((nz, nx, ny), np.uint8)
    x, y = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    disc = np.hypot(x - 60, y - 60) <= radius_vox
    block[1:, disc] = FREE
    block[0, disc] = OCCUPIED
    block[:, 75:78, 55:58] = OCCUPIED
    return block


def test_find_frontiers_on_a_standalone_block():
    block = _disc_block()
    cfg = FrontierConfig(max_distance=5.0, n_max=4, min_separation=2.0, robot_half_extent=(0.2, 0.2, 0.2),
                         gain=GainSensor(range_m=3.0))
    robot = np.array([6.05, 6.05, 0.45])  # voxel (60, 60, 4) of a block at lattice (0, 0, 0)
    r = find_frontiers(block, (0, 0, 0), 0.1, robot, cfg)
    assert len(r.frontiers) == 4
    root_uf = r.unknown_fraction[0]
    for f in r.frontiers:
        # the best views into the unknown are out near the disc's rim, and see more unknown than the robot
        assert np.hypot(*(f.position[:2] - robot[:2])) > 1.5 and f.unknown_fraction > root_uf
    pillar = (r.vertices[:, 0] > 7.3) & (r.vertices[:, 0] < 7.9) & (r.vertices[:, 1] > 5.3) & (r.vertices[:, 1] < 5.9)
    assert not pillar.any()
    # unknown as obstacle: nothing within the clearance of the disc's rim
    strict = find_frontiers(block, (0, 0, 0), 0.1, robot, FrontierConfig(max_distance=5.0, unknown_as_occupied=True,
                                                                        robot_half_extent=(0.2, 0.2, 0.2)))
    rim = np.hypot(strict.vertices[1:, 0] / 0.1 - 60, strict.vertices[1:, 1] / 0.1 - 60)
    assert len(rim) > 0 and rim.max() <= 30 - 2 + 0.8


def test_no_graph_when_boxed_in():
    block = np.full((5, 11, 11), OCCUPIED, np.uint8)
    block[2, 5, 5] = FREE
    r = find_frontiers(block, (0, 0, 0), 0.1, [0.55, 0.55, 0.25])
    assert r.frontiers == [] and len(r.vertices) == 1 and r.unknown_fraction[0] == 0
    assert r.volumetric_gain[0] == 0 and not (block == UNKNOWN).any()


def test_bad_input_raises_precise_errors(floor_map):
    with pytest.raises(GeometryError, match="outside"):
        find_frontiers(_disc_block(), (0, 0, 0), 0.1, [60.0, 6.0, 0.4])
    with pytest.raises(GeometryError, match="block"):
        find_frontiers(np.zeros((3, 3)), (0, 0, 0), 0.1, [0.1, 0.1, 0.1])
    with pytest.raises(GeometryError, match="exploration_direction"):
        select_frontiers(floor_map, ROBOT, exploration_direction=(0.0, 0.0, 1.0))
    for bad in ({"max_distance": 0}, {"n_max": 0}, {"max_vertices": 40000}, {"min_unknown_fraction": 2},
                {"robot_half_extent": (0.1, 0.1)}, {"lambda_distance": -1}, {"gain": "lidar"}):
        with pytest.raises(ConfigError):
            FrontierConfig(**bad)
    with pytest.raises(ConfigError):
        GainSensor(n_azimuth=0)
