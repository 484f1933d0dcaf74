"""IoU, precision, recall and F1 of occupied voxels (occdiff.shared.metrics): counts, both empty-set
conventions, regions, batches, bad inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occdiff.shared.errors import GeometryError
from occdiff.shared.metrics import counts_to_metrics, counts_to_ratios, occupancy_metrics, per_cube_metrics
from occdiff.testing.cubes import voxel_cube as _cube


def test_iou_precision_recall_f1_known_counts():
    # pred: a b c, true: a b d e -> tp 2, fp 1, fn 2
    a, b, c, d, e = (0, 0, 0), (1, 2, 3), (3, 4, 5), (2, 2, 2), (0, 4, 0)
    m = occupancy_metrics(_cube(a, b, c), _cube(a, b, d, e))
    assert (m["tp"], m["fp"], m["fn"]) == (2, 1, 2)
    assert m["iou"] == pytest.approx(2 / 5)
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == pytest.approx(1 / 2)
    assert m["f1"] == pytest.approx(2 * (2 / 3) * (1 / 2) / (2 / 3 + 1 / 2))
    json.dumps(m, allow_nan=False)


def test_region_restricts_to_its_voxels():
    a, b, c = (0, 0, 0), (1, 1, 1), (2, 2, 2)
    pred, true = _cube(a, b), _cube(a, c)
    region = _cube(b, c)  # a lies outside: its agreement must not count
    m = occupancy_metrics(pred, true, region=region)
    assert (m["tp"], m["fp"], m["fn"]) == (0, 1, 1)
    assert m["iou"] == 0.0
    assert occupancy_metrics(pred, true, region=_cube(a))["iou"] == 1.0


def test_empty_sets_are_defined():
    empty = _cube()
    one = _cube((1, 1, 1))
    assert occupancy_metrics(empty, empty) == {"iou": 1.0, "precision": 1.0, "recall": 1.0, "f1": 1.0,
                                               "tp": 0, "fp": 0, "fn": 0}
    nothing_predicted = occupancy_metrics(empty, one)
    assert nothing_predicted["precision"] == 0.0 and nothing_predicted["recall"] == 0.0
    assert nothing_predicted["iou"] == 0.0 and nothing_predicted["f1"] == 0.0
    nothing_true = occupancy_metrics(one, empty)
    assert nothing_true["precision"] == 0.0 and nothing_true["recall"] == 0.0
    assert counts_to_metrics(0, 0, 0)["iou"] == 1.0


def test_batch_is_pooled_and_per_cube_matches_single_cubes():
    rng = np.random.default_rng(3)
    pred = rng.random((5, 4, 5, 6)) < 0.3
    true = rng.random((5, 4, 5, 6)) < 0.3
    pred[4] = False
    true[4] = False  # both empty: IoU 1 by convention
    pooled = occupancy_metrics(pred, true)
    assert pooled["tp"] == sum(occupancy_metrics(p, t)["tp"] for p, t in zip(pred, true, strict=True))
    per = per_cube_metrics(pred, true)
    for i in range(5):
        single = occupancy_metrics(pred[i], true[i])
        for k in ("iou", "precision", "recall", "f1"):
            assert per[k][i] == pytest.approx(single[k])
    assert per["iou"][4] == 1.0


def test_ratios_are_none_where_undefined():
    assert counts_to_ratios(0, 0, 0) == {"iou": None, "precision": None, "recall": None, "f1": None}
    assert counts_to_ratios(0, 3, 0) == {"iou": 0.0, "precision": 0.0, "recall": None, "f1": None}
    r = counts_to_ratios(2, 1, 2)
    assert r["iou"] == pytest.approx(2 / 5) and r["f1"] == pytest.approx(counts_to_metrics(2, 1, 2)["f1"])


def test_bad_inputs_raise_precise_errors():
    with pytest.raises(GeometryError, match="boolean"):
        occupancy_metrics(np.zeros((2, 2, 2), np.uint8), np.zeros((2, 2, 2), bool))
    with pytest.raises(GeometryError, match="differs"):
        occupancy_metrics(np.zeros((2, 2, 2), bool), np.zeros((2, 2, 3), bool))
    with pytest.raises(GeometryError, match="region"):
        occupancy_metrics(np.zeros((2, 2, 2), bool), np.zeros((2, 2, 2), bool), region=np.ones((2, 2), bool))
