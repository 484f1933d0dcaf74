"""Merging predictions: PMM (Eq. 2 in log-odds) and OSMM, as pure rules and inside the map."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from occdiff.client.mapping import OccupancyMap, PredictionModel
from occdiff.client.mapping.log_odds import log_odds
from occdiff.client.mapping.merge import (
    PROBABILITY_BOUNDS,
    as_samples,
    osmm_layer,
    osmm_update,
    pmm_increment,
    pmm_probability_update,
    pmm_update,
    sample_frequency,
)
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import ConfigError, GeometryError

GEOM = CubeGeometry(shape=(5, 9, 7), z_below=0.2)


def _scene_map(seed: int, prediction: PredictionModel | None = None) -> OccupancyMap:
    """A small map: a few beams from (0.05, 0.05, 0.05), some voxels hit twice, others missed."""
    rng = np.random.default_rng(seed)
    m = OccupancyMap(0.1, prediction=prediction)
    o = np.array([0.05, 0.05, 0.05])
    for _ in range(2):
        m.insert_scan(o + rng.normal(0, 0.5, (25, 3)), o)
    return m


def _box(m: OccupancyMap, origin):
    nz, nx, ny = GEOM.shape
    z, x, y = np.meshgrid(np.arange(nz), np.arange(nx), np.arange(ny), indexing="ij")
    ijk = np.stack([x + origin[0], y + origin[1], z + origin[2]], axis=-1).reshape(-1, 3)
    merged, _ = m.log_odds(ijk, "merged")
    sensor, _ = m.log_odds(ijk, "sensor")
    observed = m.is_observed(m.voxel_center(ijk))
    return merged.reshape(GEOM.shape), sensor.reshape(GEOM.shape), observed.reshape(GEOM.shape)


models = st.builds(
    PredictionModel,
    p_occupied=st.sampled_from([0.55, 0.6, 0.7, 0.9]),
    p_free=st.sampled_from([0.45, 0.4, 0.2]),
    clamp_min=st.sampled_from([0.3, 0.12]),
    clamp_max=st.sampled_from([0.7, 0.97]),
)
origins = st.tuples(st.integers(-12, 4), st.integers(-12, 4), st.integers(-6, 2))


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10), model=models, steps=st.lists(st.tuples(origins, st.integers(1, 5), st.integers(0, 99)),
                                                               min_size=1, max_size=4))
def test_map_merge_equals_the_pure_rule_and_never_touches_observed_voxels(seed, model, steps):
    m = _scene_map(seed, model)
    for origin, n_samples, pseed in steps:
        pred = np.random.default_rng(pseed).random((n_samples, *GEOM.shape)) < 0.4
        merged, sensor, observed = _box(m, origin)
        expected, touched = pmm_update(merged, observed, pred, model)
        changed = m.merge(origin, GEOM, pred, method="pmm")
        merged2, sensor2, observed2 = _box(m, origin)
        assert changed == int((~observed).sum())
        assert np.array_equal(merged2.view(np.int32), expected.view(np.int32))  # bit for bit
        assert np.array_equal(sensor2, sensor) and np.array_equal(observed2, observed)
        assert np.array_equal(merged2[observed], merged[observed])
        assert (merged2[touched] >= model.clamp_min_log).all() and (merged2[touched] <= model.clamp_max_log).all()
        # the merged view shows the merged belief on unobserved voxels, the sensor view does not move
        cube = m.cut(origin, GEOM, "merged")
        assert np.array_equal(cube[~observed] == OCCUPIED, merged2[~observed] >= 0)
        assert (m.cut(origin, GEOM, "sensor")[~observed] == UNKNOWN).all()


@settings(max_examples=40, deadline=None)
@given(n_occ=st.integers(0, 4), n_free=st.integers(0, 4), order_seed=st.integers(0, 1000))
def test_default_samples_vote_by_majority(n_occ, n_free, order_seed):
    """p_occupied 0.55 / p_free 0.45: with up to 4 samples (no clamping yet) the merged voxel is
    occupied iff more samples said occupied than free, in any order."""
    if n_occ + n_free == 0 or n_occ == n_free:
        return
    votes = np.array([True] * n_occ + [False] * n_free)
    np.random.default_rng(order_seed).shuffle(votes)
    lo, _ = pmm_update(np.zeros(1, np.float32), np.zeros(1, bool), votes[:, None], PredictionModel())
    assert bool(lo[0] >= 0) == (n_occ > n_free)


def test_prediction_is_weaker_than_the_sensor_and_the_sensor_overrides_it_quickly():
    model = PredictionModel()
    hit, miss = log_odds(0.7), log_odds(0.4)
    assert 0 < model.occupied_increment < hit and miss < model.free_increment < 0
    # fully predicted free (at the clamp): one sensor hit makes it occupied
    m = OccupancyMap(0.1)
    g = CubeGeometry(shape=(1, 1, 1), z_below=0.0)
    m.merge((5, 0, 0), g, np.zeros((10, 1, 1, 1), bool))
    assert m.log_odds([[5, 0, 0]], "merged")[0][0] == model.clamp_min_log
    m.insert_scan([[0.55, 0.05, 0.05]], [0.05, 0.05, 0.05])  # the beam ends in (5, 0, 0)
    assert m.probability([[0.55, 0.05, 0.05]], "merged")[0] >= 0.5
    assert m.probability([[0.55, 0.05, 0.05]], "sensor")[0] == pytest.approx(0.7)
    # fully predicted occupied: free after three sensor misses, not before
    m.merge((0, 0, 3), g, np.ones((10, 1, 1, 1), bool))
    voxel = [[0.05, 0.05, 0.35]]
    states = []
    for _ in range(3):
        m.insert_scan([[0.05, 0.05, 0.95]], [0.05, 0.05, 0.05])  # passes through (0, 0, 3)
        states.append(m.cut((0, 0, 3), g, "merged")[0, 0, 0])
    assert states == [OCCUPIED, OCCUPIED, FREE]
    assert m.is_observed(voxel)[0]


def test_predicted_then_observed_continues_from_the_merged_value():
    m = OccupancyMap(0.1)
    g = CubeGeometry(shape=(1, 1, 1), z_below=0.0)
    m.merge((0, 0, 4), g, np.array([True, True, False, True]).reshape(4, 1, 1, 1))
    before = m.log_odds([[0, 0, 4]], "merged")[0][0]
    expected, _ = pmm_update(np.zeros(1, np.float32), np.zeros(1, bool),
                             np.array([True, True, False, True])[:, None], PredictionModel())
    assert before == expected[0] > 0
    m.insert_scan([[0.05, 0.05, 0.95]], [0.05, 0.05, 0.05])  # a miss through (0, 0, 4)
    after = m.log_odds([[0, 0, 4]], "merged")[0][0]
    assert after == np.float32(before + m.sensor.miss_log)
    assert m.log_odds([[0, 0, 4]], "sensor")[0][0] == m.sensor.miss_log  # the sensor layer knows only the miss
    # from now on predictions leave it alone
    m.merge((0, 0, 4), g, np.ones((3, 1, 1, 1), bool))
    assert m.log_odds([[0, 0, 4]], "merged")[0][0] == after


def _layer(m: OccupancyMap) -> set[tuple[int, int, int]]:
    """The never-observed voxels of the one-shot layer (nothing was merged with PMM here)."""
    return {tuple(int(c) for c in v) for v in m.predicted_voxels()}


def test_osmm_merges_one_prediction_and_never_observed_voxels():
    m = _scene_map(0)
    a = (-6, -6, -3)
    pa = np.random.default_rng(1).random((3, *GEOM.shape)) < 0.5
    sensor_before = m.occupied_voxels("sensor")
    _, _, obs_a = _box(m, a)
    n_a = m.merge(a, GEOM, pa, method="osmm")
    assert n_a == int(osmm_layer(obs_a, pa).sum()) > 0
    cube_a = m.cut(a, GEOM, "merged")
    assert (cube_a[osmm_layer(obs_a, pa)] == OCCUPIED).all()  # the last sample's unobserved occupied voxels
    assert np.array_equal(cube_a[obs_a], m.cut(a, GEOM, "sensor")[obs_a])  # observed voxels win
    assert np.allclose(m.probability(m.voxel_center(_idx(a, osmm_layer(obs_a, pa)))), 1.0)
    assert np.array_equal(m.occupied_voxels("sensor"), sensor_before)
    m.clear_osmm()
    assert len(m.predicted_voxels()) == 0


def test_osmm_keeps_earlier_predictions_outside_the_newest_cube():
    m = _scene_map(0)
    a, b = (-20, -20, -3), (10, 10, -3)  # boxes 9 x 7 x 5 voxels apart: no overlap
    pa = np.random.default_rng(1).random(GEOM.shape) < 0.5
    pb = np.random.default_rng(2).random(GEOM.shape) < 0.5
    _, _, obs_a = _box(m, a)
    _, _, obs_b = _box(m, b)
    m.merge(a, GEOM, pa, method="osmm")
    m.merge(b, GEOM, pb, method="osmm")
    layer_a = {tuple(v) for v in _idx(a, osmm_layer(obs_a, pa))}
    layer_b = {tuple(v) for v in _idx(b, osmm_layer(obs_b, pb))}
    assert layer_a and layer_b
    assert _layer(m) == layer_a | layer_b  # both predictions survive


def test_osmm_newer_prediction_replaces_the_older_in_the_overlap_only():
    m = _scene_map(0)
    a, b = (-6, -6, -3), (-2, -4, -2)  # overlapping boxes
    pa = np.ones(GEOM.shape, bool)  # everything occupied, then everything free where b overlaps
    pb = np.zeros(GEOM.shape, bool)
    _, _, obs_a = _box(m, a)
    m.merge(a, GEOM, pa, method="osmm")
    m.merge(b, GEOM, pb, method="osmm")
    in_b = {tuple(v) for v in _idx(b, np.ones(GEOM.shape, bool))}
    expected = {tuple(v) for v in _idx(a, osmm_layer(obs_a, pa))} - in_b
    assert expected and _layer(m) == expected
    m.merge(b, GEOM, ~pb, method="osmm")  # and occupied again: b's unobserved voxels join the layer
    _, _, obs_b = _box(m, b)
    assert _layer(m) == expected | {tuple(v) for v in _idx(b, ~obs_b)}


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10), steps=st.lists(st.tuples(origins, st.integers(1, 3), st.integers(0, 99)),
                                               min_size=1, max_size=5))
def test_map_osmm_equals_the_pure_rule(seed, steps):
    m = _scene_map(seed)
    lo = np.array([-12, -12, -6])  # a dense box holding every origin's cube, as (x, y, z)
    nz, nx, ny = GEOM.shape
    layer = np.zeros((8 + nz + 1, 16 + nx + 1, 16 + ny + 1), bool)  # [z, x, y] like a cube
    for origin, n_samples, pseed in steps:
        pred = np.random.default_rng(pseed).random((n_samples, *GEOM.shape)) < 0.4
        _, _, observed = _box(m, origin)
        x0, y0, z0 = np.asarray(origin) - lo
        sub = layer[z0:z0 + nz, x0:x0 + nx, y0:y0 + ny]
        layer[z0:z0 + nz, x0:x0 + nx, y0:y0 + ny] = osmm_update(sub, observed, pred)
        assert m.merge(origin, GEOM, pred, method="osmm") == int(osmm_layer(observed, pred).sum())
    z, x, y = np.nonzero(layer)
    ijk = np.stack([x, y, z], axis=1) + lo
    ijk = ijk[~m.is_observed(m.voxel_center(ijk))] if len(ijk) else ijk
    assert _layer(m) == {tuple(int(c) for c in v) for v in ijk}


def _idx(origin, mask):
    z, x, y = np.nonzero(mask)
    return np.stack([x + origin[0], y + origin[1], z + origin[2]], axis=1)


def test_bad_predictions_raise_precise_errors():
    m = OccupancyMap(0.1)
    with pytest.raises(GeometryError, match="predicted_occupied"):
        m.merge((0, 0, 0), GEOM, np.zeros((2, 5, 9, 6), bool))
    with pytest.raises(GeometryError, match="predicted_occupied"):
        m.merge((0, 0, 0), GEOM, np.full(GEOM.shape, 0.5))
    with pytest.raises(ConfigError, match="method"):
        m.merge((0, 0, 0), GEOM, np.zeros(GEOM.shape, bool), method="max")  # type: ignore[arg-type]
    with pytest.raises(GeometryError, match="origin"):
        m.merge((0, 0), GEOM, np.zeros(GEOM.shape, bool))
    assert as_samples(np.zeros(GEOM.shape, np.uint8), GEOM.shape).shape == (1, *GEOM.shape)
    with pytest.raises(ConfigError):
        PredictionModel(p_occupied=0.4)
    with pytest.raises(ConfigError):
        PredictionModel(p_free=0.6)
    with pytest.raises(ConfigError):
        PredictionModel(clamp_min=0.6)
    with pytest.raises(ConfigError):
        PredictionModel(prior=1.0)


# ------------------------------------------------------------------------------------------ per-voxel P(m | d)

@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10), model=models, steps=st.lists(st.tuples(origins, st.integers(0, 99)),
                                                               min_size=1, max_size=4))
def test_map_merge_with_probability_equals_the_pure_rule(seed, model, steps):
    m = _scene_map(seed, model)
    for origin, pseed in steps:
        rng = np.random.default_rng(pseed)
        prob = rng.random(GEOM.shape).astype(np.float32)
        prob[rng.random(GEOM.shape) < 0.2] = 0.0  # the ends, as observed voxels come
        prob[rng.random(GEOM.shape) < 0.2] = 1.0
        merged, sensor, observed = _box(m, origin)
        expected, _ = pmm_probability_update(merged, observed, prob, model)
        samples = rng.random((2, *GEOM.shape)) < 0.5  # unused when a probability is given
        assert m.merge(origin, GEOM, samples, method="pmm", probability=prob) == int((~observed).sum())
        merged2, sensor2, observed2 = _box(m, origin)
        assert np.array_equal(merged2.view(np.int32), expected.view(np.int32))  # bit for bit
        assert np.array_equal(sensor2, sensor) and np.array_equal(observed2, observed)


def test_probability_is_p_m_given_d_clamped():
    model = PredictionModel(clamp_min=0.12, clamp_max=0.97)  # wide, so the clamp of P(m | d) shows
    lo, hi = PROBABILITY_BOUNDS
    p = np.array([0.0, 0.01, 0.05, 0.3, 0.5, 0.8, 0.95, 0.999, 1.0])
    inc = pmm_increment(p, model)
    assert np.all(np.isfinite(inc)) and inc.dtype == np.float32
    expected = np.log(np.clip(p, lo, hi) / (1 - np.clip(p, lo, hi)))
    assert np.allclose(inc, expected, atol=1e-6)
    assert inc[4] == 0.0  # p = prior: no change
    out, touched = pmm_probability_update(np.zeros(p.shape, np.float32), np.zeros(p.shape, bool), p, model)
    assert np.allclose(out, np.clip(expected, log_odds(0.12), log_odds(0.97)), atol=1e-6) and touched.all()
    # the default prediction clamp keeps the sensor in charge whatever the probability says
    out, _ = pmm_probability_update(np.zeros(3, np.float32), np.zeros(3, bool), np.ones(3), PredictionModel())
    assert np.all(out == PredictionModel().clamp_max_log)


def test_sample_frequency_and_one_update_per_prediction():
    pred = np.zeros((4, *GEOM.shape), bool)
    pred[:3, 0, 0, 0] = True  # 3 of 4 say occupied
    freq = sample_frequency(pred)
    assert freq.dtype == np.float32 and freq[0, 0, 0] == 0.75 and freq[1, 1, 1] == 0.0
    m = OccupancyMap(0.1, prediction=PredictionModel(clamp_min=0.12, clamp_max=0.97))
    m.merge((0, 0, 0), GEOM, pred, probability=freq)
    got = m.log_odds([[0, 0, 0], [1, 1, 1]], "merged")[0]
    assert np.allclose(got, [np.log(3.0), log_odds(0.12)], atol=1e-6)  # logit 0.75; 0 clamped to 0.05, then 0.12


def test_bad_probabilities_raise_precise_errors():
    m = OccupancyMap(0.1)
    pred = np.zeros(GEOM.shape, bool)
    for bad in (np.full(GEOM.shape, 1.2), np.full(GEOM.shape, np.nan), np.zeros((2, 2, 2))):
        with pytest.raises(GeometryError) as info:
            m.merge((0, 0, 0), GEOM, pred, probability=bad)
        assert info.value.field == "probability"
    with pytest.raises(ConfigError, match="OSMM takes no probability"):
        m.merge((0, 0, 0), GEOM, pred, method="osmm", probability=np.zeros(GEOM.shape))
