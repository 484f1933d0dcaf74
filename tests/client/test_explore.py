"""Exploration: the plan grid, gain variants, the prediction layer, the planner and the loop, on a tiny
hand-built building (a 12 m x 4 m corridor split by a wall with a door) and a fake predictor."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occdiff.client.explore import ExploreConfig, Explorer, PredictionLayer, PredictionTap
from occdiff.client.explore.gain import gain_inputs, predicted_walls
from occdiff.client.explore.navigation import frontier_cells, grid_distances, nav_grid, trace_path
from occdiff.client.frontiers import FrontierConfig, find_frontiers
from occdiff.client.robot import RobotConfig
from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import ConfigError

# ------------------------------------------------------------------------------------ a tiny building


def tiny_world():
    """Interior x in [0, 12) m, y in [0, 4) m, ceiling 2.5 m; a wall at x = 6 m with a door at y 1.5-2.5 m."""
    from occdiff.sim.world import ChunkedGrid, World

    lo, hi = (-40, -40, -22), (160, 80, 32)
    g = ChunkedGrid(lo, tuple(b - a for a, b in zip(lo, hi, strict=True)))
    g.paint_box(-2, 122, -2, 42, -1, 0)  # floor
    g.paint_box(-2, 122, -2, 42, 25, 26)  # ceiling
    for box in ((-2, 0, -2, 42), (120, 122, -2, 42), (-2, 122, -2, 0), (-2, 122, 40, 42)):
        g.paint_box(*box, 0, 25)
    g.paint_box(60, 62, 0, 15, 0, 25)
    g.paint_box(60, 62, 25 - 0, 40, 0, 25)
    free = np.zeros((hi[0] - lo[0], hi[1] - lo[1]), dtype=bool)
    free[40:160, 40:80] = True
    free[100:102, 40:55] = False
    free[100:102, 65:80] = False
    return World.from_grid("tiny", g, free_2d=free, floor_z=0.0)


@pytest.fixture(scope="module")
def tiny():
    from occdiff.eval.explore.world import ExploreWorld
    from occdiff.sim.lidar import Lidar

    w = tiny_world()
    return ExploreWorld(w, np.array([1.5, 2.0, 0.0, 0.0]), Lidar(beams=64, columns=256, seed=0))


class OracleClient:
    """A prediction client that answers at once from the truth (samples: the truth with some voxels flipped)."""

    def __init__(self, world, seed: int = 0) -> None:
        from occdiff.client.transports.base import ModelInfo

        self.world = world
        self.rng = np.random.default_rng(seed)
        self.info = ModelInfo(model_id="oracle", geometry=DEFAULT_GEOMETRY, max_samples=8)
        self._done: list = []
        self._ids = 0

        class _Cfg:
            robot_id = "oracle-robot"

        self.config = _Cfg()

    def model_info(self, *, timeout_s: float = 5.0, refresh: bool = False):
        return self.info

    def new_request_id(self) -> str:
        self._ids += 1
        return f"oracle-{self._ids}"

    def submit(self, request, *, deadline_s=None, callback=None, tag=None):
        from occdiff.client.transports.client import PredictionResult
        from occdiff.shared.protocol import PredictResponse, Timings

        truth = self.world.cube(request.origin, request.geometry) == OCCUPIED
        obs = request.cube()
        samples = np.stack([np.where(obs == UNKNOWN, truth ^ (self.rng.random(truth.shape) < 0.05), obs == OCCUPIED)
                            for _ in range(request.n_samples)])
        resp = PredictResponse.from_masks(samples, request_id=request.request_id, robot_id=request.robot_id,
                                          model_id="oracle", geometry=request.geometry, origin=request.origin,
                                          timings=Timings(0.0, 0.0, 1, 1))
        res = PredictionResult(request, resp, None, "fake", "oracle", 1, 0.0, tag)
        self._done.append(res)
        if callback is not None:
            callback(res)

    def poll(self, max_results=None):
        out, self._done = self._done[::-1], []  # answers come back out of order
        return out


# ------------------------------------------------------------------------------------ the plan grid

def _slab(nx=30, ny=30, nz=16):
    """A [z, x, y] slab, floor top at layer 0 (occupied), the sensor at layer 10, all free above the floor."""
    s = np.full((nz, nx, ny), FREE, dtype=np.uint8)
    s[0] = OCCUPIED
    return s


def test_nav_grid_keeps_clear_of_obstacles_unknown_space_and_holes():
    s = _slab()
    s[3, 15, 15] = OCCUPIED  # a low box
    s[:, 0:3, :] = UNKNOWN  # unseen strip
    s[0, 25, 25] = FREE  # a hole in the floor
    g = nav_grid(s, (0, 0, -1), 0.1, 9, -1, 0.3)
    assert not g.passable[15, 15] and not g.passable[15, 17] and g.passable[15, 20]
    assert not g.passable[3, 10] and not g.passable[4, 10] and g.passable[6, 10]  # 0.3 m from the unseen strip
    assert not g.passable[25, 25]
    assert g.unknown_at_sensor[1, 5] and not g.unknown_at_sensor[10, 10]


def test_a_column_between_two_beams_counts_as_seen_but_a_gap_in_a_wall_does_not():
    s = _slab()
    s[:, 10, 10] = UNKNOWN  # one column missed by a sparse scan
    g = nav_grid(s, (0, 0, -1), 0.1, 9, -1, 0.2)
    assert g.free_at_sensor[10, 10] and g.passable[10, 10]


def test_grid_distances_and_paths():
    s = _slab()
    s[1:, 14:16, 0:25] = OCCUPIED  # a wall with a gap at y >= 25
    g = nav_grid(s, (0, 0, -1), 0.1, 9, -1, 0.15)
    dist, pred = grid_distances(g, (5, 5))
    assert dist[5, 10] == pytest.approx(0.5)
    assert math.isfinite(dist[25, 5]) and dist[25, 5] > 2.0  # around the wall
    path = trace_path(pred, (25, 5))
    assert tuple(path[0]) == (5, 5) and tuple(path[-1]) == (25, 5)
    assert all(g.passable[tuple(c)] for c in path[1:])
    assert len(trace_path(pred, (15, 5))) == 0  # inside the wall: not reached


def test_frontier_cells_skip_predicted_walls():
    s = _slab()
    s[:, :, 20:] = UNKNOWN
    g = nav_grid(s, (0, 0, -1), 0.1, 9, -1, 0.2)
    cells = frontier_cells(g)
    assert cells[:, 19].all() and not cells[:, 18].any()
    wall = np.zeros_like(cells)
    wall[:, 20] = True
    assert not frontier_cells(g, wall).any()


# ------------------------------------------------------------------------------------ gain

def test_gain_inputs_per_variant():
    sensor = np.array([[[UNKNOWN, UNKNOWN, FREE, UNKNOWN]]], dtype=np.uint8)
    merged = np.array([[[OCCUPIED, FREE, FREE, UNKNOWN]]], dtype=np.uint8)
    freq = np.array([[[0.9, 0.5, 0.0, 0.0]]], dtype=np.float32)
    covered = np.array([[[True, True, True, False]]])
    kw = dict(prior_free=0.8, disagreement_weight=1.0)
    b, w = gain_inputs("sensor", sensor, merged, freq, covered, **kw)
    assert b is sensor and w is None
    b, w = gain_inputs("blocked", sensor, merged, freq, covered, **kw)
    assert b.tolist() == [[[OCCUPIED, UNKNOWN, FREE, UNKNOWN]]] and w is None  # predicted free stays unknown
    _, w = gain_inputs("expected", sensor, merged, freq, covered, **kw)
    assert w.ravel() == pytest.approx([0.1, 0.5, 1.0, 0.8])
    _, w = gain_inputs("information", sensor, merged, freq, covered, **kw)
    assert w.ravel() == pytest.approx([0.1 + 0.36, 0.5 + 1.0, 1.0, 0.8])


def test_predicted_walls_by_sample_agreement():
    sensor = np.full((1, 1, 5), UNKNOWN, dtype=np.uint8)
    sensor[0, 0, 4] = FREE
    merged = np.array([[[OCCUPIED, FREE, OCCUPIED, OCCUPIED, OCCUPIED]]], dtype=np.uint8)
    freq = np.array([[[0.8, 0.8, 0.6, 1.0, 1.0]]], dtype=np.float16).astype(np.float32)  # as the layer keeps them
    covered = np.array([[[True, True, True, False, True]]])
    kw = dict(prior_free=0.8, disagreement_weight=1.0)
    b, _ = gain_inputs("blocked", sensor, merged, freq, covered, agreement=0.8, **kw)
    # 4 of 5 samples block even where PMM says free; 3 of 5 do not; uncovered and observed voxels never do
    assert b.tolist() == [[[OCCUPIED, OCCUPIED, UNKNOWN, UNKNOWN, FREE]]]
    b, _ = gain_inputs("blocked", sensor, None, freq, covered, agreement=0.6, **kw)
    assert b.tolist() == [[[OCCUPIED, OCCUPIED, OCCUPIED, UNKNOWN, FREE]]]
    b, w = gain_inputs("information", sensor, merged, freq, covered, agreement=1.0, **kw)
    assert b.tolist() == [[[UNKNOWN] * 4 + [FREE]]] and w is not None  # no voxel has every sample's vote
    with pytest.raises(ValueError, match="frequency"):
        predicted_walls(sensor == UNKNOWN, merged, None, None, 0.8)


def test_unit_weights_give_the_unweighted_gain():
    rng = np.random.default_rng(0)
    block = rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], dtype=np.uint8), size=(20, 60, 60), p=[0.3, 0.68, 0.02])
    block[8:12, 20:40, 20:40] = FREE
    cfg = FrontierConfig(max_distance=2.0, max_vertices=40)
    robot = np.array([3.05, 3.05, 1.05])
    a = find_frontiers(block, (0, 0, 0), 0.1, robot, cfg)
    b = find_frontiers(block, (0, 0, 0), 0.1, robot, cfg, unknown_weights=np.ones(block.shape, np.float32))
    assert np.allclose(a.volumetric_gain, b.volumetric_gain)
    c = find_frontiers(block, (0, 0, 0), 0.1, robot, cfg, unknown_weights=np.zeros(block.shape, np.float32))
    assert np.allclose(c.volumetric_gain, 0.0) and np.allclose(c.unknown_fraction, a.unknown_fraction)


def test_prediction_layer_pastes_the_newest_cube_on_top():
    layer = PredictionLayer()
    layer.add((0, 0, 0), np.ones((2, 2, 4, 4), dtype=bool))  # [S, z, x, y]
    two = np.zeros((2, 2, 4, 4), dtype=bool)
    two[0] = True
    layer.add((2, 0, 0), two)  # shifted 2 voxels in x: frequency 0.5
    freq, covered = layer.paste((1, 0, 0), (2, 6, 4))
    assert covered[:, :5].all() and not covered[:, 5].any()
    assert freq[0, 0, 0] == 1.0 and freq[0, 1, 0] == 0.5 and freq[0, 4, 0] == 0.5


def test_the_tap_hands_results_over_in_submission_order_and_fills_the_layer(tiny):
    from occdiff.shared.protocol import PredictRequest

    client = OracleClient(tiny.world)
    tap = PredictionTap(client, PredictionLayer())
    cube = np.full(DEFAULT_GEOMETRY.shape, UNKNOWN, dtype=np.uint8)
    for i in range(3):
        tap.submit(PredictRequest.from_cube(cube, request_id=f"r{i}", robot_id="x", geometry=DEFAULT_GEOMETRY,
                                            origin=(i, 0, 0), n_samples=2))
    assert [r.request_id for r in tap.poll()] == ["r0", "r1", "r2"]
    assert len(tap.layer) == 3 and tap.submitted == 3 and tap.succeeded == 3


# ------------------------------------------------------------------------------------ planner and loop

def test_explore_config_is_validated():
    with pytest.raises(ConfigError) as e:
        ExploreConfig(variant="psychic")
    assert e.value.field == "variant"
    with pytest.raises(ConfigError):
        ExploreConfig(clearance=0)
    for bad in (0, 1.5, "all"):
        with pytest.raises(ConfigError) as e:
            ExploreConfig(block_agreement=bad)
        assert e.value.field == "block_agreement"
    with pytest.raises(ConfigError) as e:
        Explorer("x", [0, 0, 0, 0], lambda p: (np.zeros((0, 3), np.float32), p[:3]), ExploreConfig(variant="blocked"))
    assert e.value.field == "variant"


def _run(tiny, variant="sensor", client=None, budget=40.0, **config):
    from occdiff.eval.explore.runs import RunSettings, run_one

    cfg = ExploreConfig(variant=variant, path_budget_m=budget, coverage_target=0.9, seed=1, **config)
    return run_one(tiny, cfg, RunSettings(predict_every=4, rc_samples=3, fc_samples=3), client)


@pytest.mark.slow
def test_sensor_only_exploration_covers_the_building_without_collisions_and_repeats(tiny):
    res, ex = _run(tiny)
    assert res["collisions"] == 0 and res["coverage_final"] >= 0.8
    assert res["path_to"]["50"] is not None and res["path_to"]["50"] <= res["path_to"]["80"]
    assert tiny.world.plan_free(np.asarray(res["trajectory"])[:, :2]).all()
    again, _ = _run(tiny)
    assert again["trajectory"] == res["trajectory"]  # deterministic for a seed


@pytest.mark.slow
def test_prediction_aware_exploration_asks_merges_and_plans_on_observed_space_only(tiny):
    client = OracleClient(tiny.world)
    res, ex = _run(tiny, "information", client, budget=15.0)
    assert res["prediction_requests"] > 0 and res["predictions_merged"] == res["prediction_requests"]
    assert len(ex.layer) == res["predictions_merged"] and res["collisions"] == 0
    assert len(ex.map.predicted_voxels()) > 0
    # a plan from where the run ended: every cell of its path is passable on the sensor view alone
    step = ex.planner.plan(ex.map, ex.pose, ex.layer)
    if step.goal is not None:
        grid = ex.planner.grid(ex.map, ex.pose)
        cells = [grid.cell(xy) for xy in step.path[1:]]
        assert all(grid.passable[c] for c in cells)


def test_the_planner_blocks_only_walls_enough_samples_agree_on(tiny):
    from occdiff.client.explore import Planner

    ex = Explorer("tiny", tiny.start, tiny.sense, ExploreConfig(), RobotConfig(predict_every=0))
    ex.scan()
    rv = ex.map.voxel_index(np.array([ex.pose[0], ex.pose[1], ex.pose[2] + 1.0]))[0]
    origin = (int(rv[0]) - 40, int(rv[1]) - 40, int(rv[2]) - 20)

    def gains(agreement, votes):
        layer = PredictionLayer()
        samples = np.zeros((5, 41, 81, 81), dtype=bool)
        samples[:votes] = True  # every voxel around the robot predicted occupied by ``votes`` of 5 samples
        layer.add(origin, samples)
        cfg = ExploreConfig(variant="blocked", block_agreement=agreement)
        return sum(f.exploration_gain for f in Planner(cfg).plan(ex.map, ex.pose, layer).frontiers.frontiers)

    sensor = sum(f.exploration_gain for f in Planner(ExploreConfig()).plan(ex.map, ex.pose).frontiers.frontiers)
    assert sensor > 0
    assert gains(1.0, 4) == pytest.approx(sensor)  # 4 of 5 is not every sample: nothing blocks
    assert gains(0.8, 4) < 0.5 * sensor and gains(1.0, 5) < 0.5 * sensor
    assert gains(None, 5) == pytest.approx(sensor)  # by PMM: the merged map holds no prediction here


@pytest.mark.slow
def test_exploration_with_walls_by_sample_agreement_runs_on_real_predictions(tiny):
    client = OracleClient(tiny.world)
    res, ex = _run(tiny, "information", client, budget=10.0, block_agreement=0.8)
    assert res["predictions_merged"] == res["prediction_requests"] > 0 and res["collisions"] == 0
    assert len(ex.layer) == res["predictions_merged"] and res["path_m"] > 0


def test_planner_step_times_are_reported(tiny):
    ex = Explorer("tiny", tiny.start, tiny.sense, ExploreConfig(), RobotConfig(predict_every=0))
    ex.scan()
    step = ex.planner.plan(ex.map, ex.pose)
    assert step.kind in ("local", "global") and step.goal is not None and len(step.path) >= 2
    assert {"grid", "paths", "frontiers", "global", "total"} <= set(step.timings_ms)
    assert step.path_length == pytest.approx(float(np.hypot(*np.diff(step.path, axis=0).T).sum()), abs=0.2)
