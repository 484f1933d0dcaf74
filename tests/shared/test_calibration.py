"""Calibration maps: the isotonic fit, the piecewise-linear map, its validation and the card field."""

from __future__ import annotations

import numpy as np
import pytest

from occdiff.shared.calibration import CalibrationMap, bin_counts, check_calibration
from occdiff.shared.errors import ConfigError


def _ece(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    n, ps, ys = bin_counts(p, y, bins)
    nz = n > 0
    return float(np.sum(n[nz] / n.sum() * np.abs(ps[nz] / n[nz] - ys[nz] / n[nz])))


def test_fit_undoes_a_known_overconfidence():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, 200_000)
    true_p = 0.15 + 0.5 * p  # the model says p, the world is occupied with probability 0.15 + 0.5 p
    y = rng.uniform(0, 1, p.size) < true_p
    m = CalibrationMap.fit(p, y, bins=20)
    assert len(m.x) == 20 and all(b > a for a, b in zip(m.x, m.x[1:], strict=False))
    assert all(b >= a for a, b in zip(m.y, m.y[1:], strict=False))
    assert np.allclose(m(np.array([0.1, 0.5, 0.9])), [0.2, 0.4, 0.6], atol=0.02)
    assert _ece(p, y) > 0.1 and _ece(m(p), y) < 0.01
    assert m(np.float32(0.5)).dtype == np.float32


def test_isotonic_fit_pools_a_dip_and_holds_the_ends():
    # bins: 100 voxels at p~0.1 (10 % occupied), 100 at p~0.5 (60 %), 300 at p~0.9 (20 %): not monotone
    p = np.concatenate([np.full(100, 0.1), np.full(100, 0.5), np.full(300, 0.9)])
    y = np.concatenate([np.arange(100) < 10, np.arange(100) < 60, np.arange(300) < 60])
    m = CalibrationMap.fit(p, y, bins=10, min_voxels=1)
    assert m.x == pytest.approx((0.1, 0.5, 0.9))
    assert m.y[0] == pytest.approx(0.1) and m.y[1] == m.y[2] == pytest.approx(120 / 400)
    assert m.voxels == (100, 100, 300)
    assert m(np.array([0.0, 1.0])) == pytest.approx([0.1, 0.3])  # flat beyond the end knots


def test_sparse_bins_are_left_out_and_an_empty_fit_is_refused():
    p = np.concatenate([np.full(500, 0.05), np.full(3, 0.95)])
    y = np.zeros(p.size, bool)
    assert CalibrationMap.fit(p, y, bins=10, min_voxels=50).x == pytest.approx((0.05,))
    with pytest.raises(ConfigError, match="no bin holds 1000 voxels"):
        CalibrationMap.fit(p, y, bins=10, min_voxels=1000)
    with pytest.raises(ConfigError, match="3 probabilities but 2 outcomes"):
        CalibrationMap.fit([0.1, 0.2, 0.3], [True, False])


def test_round_trip_and_precise_errors():
    m = CalibrationMap((0.0, 0.5, 1.0), (0.1, 0.3, 0.8), (10, 20, 30))
    assert CalibrationMap.from_dict(m.to_dict()) == m
    for bad, text in [({"x": [0.0, 0.5], "y": [0.1]}, "as many y as x"),
                      ({"x": [0.5, 0.5], "y": [0.1, 0.2]}, "strictly increasing"),
                      ({"x": [0.1, 0.5], "y": [0.3, 0.2]}, "non-decreasing"),
                      ({"x": [0.1, 1.5], "y": [0.1, 0.2]}, r"in \[0, 1\]"),
                      ({"x": [0.1, float("nan")], "y": [0.1, 0.2]}, r"in \[0, 1\]"),
                      ({"x": [0.1], "y": [0.1], "extra": 1}, "unknown field"),
                      ({"x": "0.1", "y": [0.1]}, "must be lists"),
                      ([0.1, 0.2], "an object with 'x' and 'y'")]:
        with pytest.raises(ConfigError, match=text):
            CalibrationMap.from_dict(bad)
    assert check_calibration({}) == {}
    good = {"probability": m.to_dict(), "frequency": m.to_dict(), "fit": {"data": "d"}}
    assert check_calibration(good) is good
    with pytest.raises(ConfigError, match="unknown field"):
        check_calibration({"probabilities": m.to_dict()})
    with pytest.raises(ConfigError, match="strictly increasing"):
        check_calibration({"frequency": {"x": [0.2, 0.1], "y": [0.1, 0.2]}})


def test_the_card_carries_and_checks_its_calibration():
    pytest.importorskip("torch")
    from occdiff.model.unet import ModelCard, make_card
    from occdiff.shared.errors import ModelError

    maps = {"probability": {"x": [0.1, 0.9], "y": [0.05, 0.7]}, "fit": {"cubes": 3}}
    card = make_card("t", "tiny", calibration=maps)
    assert ModelCard.from_dict(card.to_dict()).calibration == maps
    assert make_card("t", "tiny").calibration == {}
    with pytest.raises(ModelError, match="calibration") as exc:
        make_card("t", "tiny", calibration={"probability": {"x": [0.9, 0.1], "y": [0.1, 0.2]}})
    assert exc.value.field == "calibration"


def test_occupied_only_maps_are_checked_and_chosen_by_the_cubes_free_voxels():
    from occdiff.shared.calibration import OCCUPIED_ONLY, CardCalibration, is_occupied_only

    general = CalibrationMap((0.0, 1.0), (0.1, 0.9))
    regime = CalibrationMap((0.0, 1.0), (0.0, 0.5))
    d = {"probability": general.to_dict(), "frequency": general.to_dict(),
         OCCUPIED_ONLY: {"probability": regime.to_dict()}, "fit": {"cubes": 2}}
    assert check_calibration(d) is d
    cc = CardCalibration.from_dict(d)
    free = np.zeros((2, 3, 3), bool)
    assert is_occupied_only(free) and not is_occupied_only(free | (np.arange(18).reshape(free.shape) == 5))
    assert cc.get("probability", occupied_only=is_occupied_only(free)) == regime  # no free voxel: the regime's
    free[0, 0, 0] = True
    assert cc.get("probability", occupied_only=is_occupied_only(free)) == general
    assert cc.get("frequency", occupied_only=True) == general  # the regime has no frequency map: fall back
    assert CardCalibration.from_dict({}).get("probability", occupied_only=True) is None
    for bad, text in [({OCCUPIED_ONLY: [1]}, "must be an object of maps"),
                      ({OCCUPIED_ONLY: {"probabilty": regime.to_dict()}}, "unknown field"),
                      ({OCCUPIED_ONLY: {"frequency": {"x": [0.5, 0.1], "y": [0.1, 0.2]}}}, "strictly increasing"),
                      ({"occupied": {}}, "unknown field")]:
        with pytest.raises(ConfigError, match=text):
            check_calibration(bad)
        with pytest.raises(ConfigError):
            CardCalibration.from_dict(bad)
