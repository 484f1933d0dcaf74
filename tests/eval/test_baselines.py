"""The two baselines on a hand-made corridor: what they fill, what they never touch."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from eval_cubes import FLOOR, SEEN_Y, corridor_observed, corridor_truth

from occdiff.eval.baselines import GeoParams, geometric_completion, sensor_only, tune_geometric
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import DataError, GeometryError
from occdiff.shared.metrics import occupancy_metrics

# everything off but the vertical wall fill: the simplest completion
PLAIN = GeoParams(floor_grow=0, floor_thickness=1, ceiling=False, wall_extend=0, wall_thicken=0)


def test_sensor_only_is_the_observed_occupied_voxels(corridor):
    _, observed = corridor
    assert np.array_equal(sensor_only(observed), observed == OCCUPIED)
    batch = np.stack([observed, observed])
    assert sensor_only(batch).shape == batch.shape


def test_completion_keeps_every_observation(corridor):
    _, observed = corridor
    for params in (PLAIN, GeoParams(floor_grow=64, floor_thickness=2, wall_extend=32, wall_thicken=1)):
        pred = geometric_completion(observed, params)
        assert pred.dtype == np.bool_ and pred.shape == observed.shape
        assert pred[observed == OCCUPIED].all()
        assert not pred[observed == FREE].any()


def test_floor_grows_into_unknown_cells_up_to_the_distance(corridor):
    _, observed = corridor
    z = FLOOR[1]
    pred = geometric_completion(observed, replace(PLAIN, floor_grow=5))
    # observed floor spans y < SEEN_Y: grown 5 voxels further, not 6
    assert pred[z, 30, SEEN_Y + 4] and not pred[z, 30, SEEN_Y + 5]
    # the observed walls (x = 11, 52) stop it; beyond them there may be no building
    assert not pred[z, 9, 10] and not pred[z, 55, 10]
    # unless told to cross: x = 7 is 5 steps from the observed floor at x = 12, x = 6 is 6
    through = geometric_completion(observed, replace(PLAIN, floor_grow=5, floor_through_walls=True))
    assert through[z, 7, 10] and not through[z, 6, 10]
    thick = geometric_completion(observed, replace(PLAIN, floor_grow=5, floor_thickness=2))
    assert thick[z - 1, 30, 10] and not pred[z - 1, 30, 10]
    assert thick[z - 1, 11, 10]  # the wall stands on the slab: its column is filled down to the bottom


def test_floor_does_not_grow_across_an_observed_hole(corridor):
    _, observed = corridor
    hole = observed.copy()
    hole[FLOOR[1], 12:52, SEEN_Y - 1] = 1  # a stairwell edge seen free at floor level across the corridor
    hole[FLOOR[1] + 1, 12:52, SEEN_Y - 1] = 0
    pred = geometric_completion(hole, replace(PLAIN, floor_grow=5))
    assert not pred[FLOOR[1], 30, SEEN_Y:].any()


def test_wall_columns_are_filled_to_floor_and_top():
    truth = corridor_truth()
    observed = corridor_observed(truth)
    # the wall face at x = 11, y = 5 was only seen between z 9 and 17 (up to 1.4 m above the floor)
    observed[FLOOR[1] + 1:9, 11, 5] = UNKNOWN
    observed[18:, 11, 5] = UNKNOWN
    pred = geometric_completion(observed, PLAIN)
    assert pred[FLOOR[1] + 1:, 11, 5].all()
    assert not pred[: FLOOR[1], 11, 5].any()


def test_low_boxes_are_not_walls():
    truth = corridor_truth()
    observed = corridor_observed(truth)
    # a box 5 voxels tall in the corridor: its top surface seen, its sides partly
    observed[FLOOR[1] + 1:FLOOR[1] + 6, 30, 20] = OCCUPIED
    observed[FLOOR[1] + 6:, 30, 20] = UNKNOWN
    pred = geometric_completion(observed, GeoParams(wall_min_top=12))
    assert not pred[FLOOR[1] + 6:, 30, 20].any()
    # a lower threshold takes it for a wall
    assert geometric_completion(observed, GeoParams(wall_min_top=4))[FLOOR[1] + 6:, 30, 20].all()


def test_walls_extend_along_their_line_until_an_observed_opening(corridor):
    _, observed = corridor
    params = GeoParams(floor_grow=0, ceiling=False, wall_extend=8)
    pred = geometric_completion(observed, params)
    top = FLOOR[1] + 1
    assert pred[top:, 11, SEEN_Y:SEEN_Y + 8].all() and not pred[top:, 11, SEEN_Y + 8].any()
    assert pred[top:, 52, SEEN_Y:SEEN_Y + 8].all()
    # across the wall (x direction) the two-voxel thickness is not a line to extend
    assert not pred[top:, 13:51, :].any()
    # an observed door (free column) right past the seen part stops the extension there
    door = observed.copy()
    door[top:top + 10, 11, SEEN_Y + 2] = FREE
    pred = geometric_completion(door, params)
    assert pred[top:, 11, SEEN_Y:SEEN_Y + 2].all() and not pred[top:, 11, SEEN_Y + 3:].any()


def test_thicken_fills_the_hidden_back_of_the_wall(corridor):
    truth, observed = corridor
    pred = geometric_completion(observed, GeoParams(floor_grow=0, ceiling=False, wall_thicken=1))
    top = FLOOR[1] + 1
    assert pred[top:, 10, :SEEN_Y].all() and pred[top:, 53, :SEEN_Y].all()
    assert not pred[top:, 12, :].any()  # observed free: untouched


def test_ceiling_is_found_and_grown():
    truth = corridor_truth()
    truth[20:] = FREE
    truth[20, :, :] = OCCUPIED
    truth[21:] = FREE
    observed = corridor_observed(truth)
    observed[20, :, 30:] = UNKNOWN  # ceiling seen over y < 30 only
    observed[21:] = UNKNOWN
    on = geometric_completion(observed, GeoParams(floor_grow=4, floor_thickness=1, ceiling=True))
    off = geometric_completion(observed, GeoParams(floor_grow=4, floor_thickness=1, ceiling=False))
    assert on[20, 30, 33] and not off[20, 30, 33]
    # walls stop at the ceiling slab when there is one
    assert not on[21:, 11, :].any() and not on[21:].any()


def test_completion_beats_sensor_only_on_the_corridor(corridor):
    truth, observed = corridor
    true = truth == OCCUPIED
    base = occupancy_metrics(sensor_only(observed), true)["iou"]
    geo = occupancy_metrics(geometric_completion(observed, GeoParams(floor_grow=32, floor_thickness=2,
                                                                      wall_extend=32, wall_thicken=1)), true)
    assert geo["iou"] > base + 0.3
    assert geo["precision"] > 0.9  # thickening also widens the unseen wall stretch into the corridor


def test_batch_equals_cube_by_cube(corridor):
    truth, observed = corridor
    other = observed.copy()
    other[:, :, :20] = UNKNOWN
    batch = geometric_completion(np.stack([observed, other]))
    assert np.array_equal(batch[0], geometric_completion(observed))
    assert np.array_equal(batch[1], geometric_completion(other))
    assert geometric_completion(np.zeros((0, 23, 64, 64), np.uint8)).shape == (0, 23, 64, 64)


def test_tune_finds_the_settings_the_corridor_needs(corridor):
    truth, observed = corridor
    data = {"observed": np.stack([observed, observed[:, :, ::-1]]), "truth": np.stack([truth, truth[:, :, ::-1]]),
            "kind": np.array([0, 1], np.uint8)}
    grid = {"wall_extend": (0, 32), "floor_thickness": (1, 2)}
    best, history = tune_geometric(data, grid=grid, start=PLAIN)
    assert best.wall_extend == 32 and best.floor_thickness == 2
    assert max(h["score"] for h in history) == pytest.approx(next(
        h["score"] for h in history if h["params"]["wall_extend"] == 32 and h["params"]["floor_thickness"] == 2))
    full, _ = tune_geometric(data, grid=grid, start=PLAIN, method="full")
    assert full == best


def test_bad_inputs_raise_precise_errors(corridor):
    truth, observed = corridor
    with pytest.raises(GeometryError, match="uint8"):
        geometric_completion(observed.astype(np.int64))
    with pytest.raises(GeometryError, match="0 \\(unknown\\)"):
        sensor_only(np.full((2, 2, 2), 3, np.uint8))
    with pytest.raises(GeometryError, match="shape"):
        sensor_only(np.zeros((2, 2), np.uint8))
    with pytest.raises(GeometryError, match="floor_grow"):
        GeoParams(floor_grow=-1)
    with pytest.raises(GeometryError, match="ceiling"):
        GeoParams(ceiling=1)  # type: ignore[arg-type]
    with pytest.raises(DataError):
        tune_geometric({"observed": observed[None]})
    with pytest.raises(GeometryError, match="unknown GeoParams"):
        tune_geometric({"observed": observed[None], "truth": truth[None]}, grid={"nope": (1,)})


def test_noisy_returns_beside_a_wall_are_not_a_wall(corridor):
    _, observed = corridor
    noisy = observed.copy()
    top = FLOOR[1] + 1
    noisy[[top + 2, top + 6, top + 9, top + 14], 30, 20] = OCCUPIED  # 4 stray hits in a column seen free
    noisy[top + 17, 30, 20] = UNKNOWN
    strict = geometric_completion(noisy, replace(PLAIN, wall_min_voxels=3, wall_min_top=6, wall_min_share=0.5))
    loose = geometric_completion(noisy, replace(PLAIN, wall_min_voxels=3, wall_min_top=6, wall_min_share=0.0))
    assert not strict[top + 17, 30, 20] and loose[top + 17, 30, 20]


def test_geo_params_validation():
    with pytest.raises(GeometryError, match="wall_min_share"):
        GeoParams(wall_min_share=1.5)
    with pytest.raises(GeometryError, match="floor_through_walls"):
        GeoParams(floor_through_walls="yes")  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="floor_thickness"):
        GeoParams(floor_thickness=0)
    assert GeoParams(wall_min_share=1).wall_min_share == 1
