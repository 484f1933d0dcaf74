"""Metrics on small hand-made cubes with answers worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occdiff.eval.metrics import chamfer_distance, height_slice_images, occupancy_features, polynomial_mmd
from occdiff.shared.errors import GeometryError
from occdiff.testing.cubes import voxel_cube as _cube


def test_chamfer_known_distances():
    # one voxel each, 3 voxels apart along z: 0.3 m both ways
    assert chamfer_distance(_cube((0, 0, 0)), _cube((3, 0, 0))) == pytest.approx(0.3)
    # pred {p0, p1}, true {p0}: pred->true mean (0 + 0.2) / 2 = 0.1, true->pred 0 -> (0.1 + 0) / 2
    assert chamfer_distance(_cube((0, 0, 0), (0, 0, 2)), _cube((0, 0, 0))) == pytest.approx(0.05)
    # identical sets: 0; a diagonal step of (1, 1, 1) voxels: sqrt(3) * voxel
    same = _cube((1, 2, 3), (2, 3, 4))
    assert chamfer_distance(same, same) == 0.0
    assert chamfer_distance(_cube((0, 0, 0)), _cube((1, 1, 1)), voxel_size=0.2) == pytest.approx(0.2 * math.sqrt(3))


def test_chamfer_empty_cases_and_region():
    empty, one = _cube(), _cube((1, 1, 1))
    assert chamfer_distance(empty, empty) == 0.0
    diagonal = 0.1 * math.sqrt(4 ** 2 + 5 ** 2 + 6 ** 2)
    assert chamfer_distance(one, empty) == pytest.approx(diagonal)
    assert chamfer_distance(empty, one) == pytest.approx(diagonal)
    # the far voxel lies outside the region: only the matching pair counts
    pred, true = _cube((0, 0, 0)), _cube((0, 0, 0), (3, 4, 5))
    assert chamfer_distance(pred, true) > 0
    assert chamfer_distance(pred, true, region=~_cube((3, 4, 5))) == 0.0


def test_kernel_distance_identical_sets_near_zero_and_grows_apart():
    rng = np.random.default_rng(0)
    walls = np.zeros((40, 23, 64, 64), dtype=bool)
    walls[:, :, 10, :] = True
    walls |= rng.random(walls.shape) < 0.02
    floors = np.zeros_like(walls)
    floors[:, 3] = True
    floors |= rng.random(walls.shape) < 0.02
    fw, ff = occupancy_features(walls), occupancy_features(floors)
    same = polynomial_mmd(fw, fw, n_subsets=20, subset_size=30)
    apart = polynomial_mmd(fw, ff, n_subsets=20, subset_size=30)
    assert abs(same) < 1e-3
    assert apart > 100 * max(abs(same), 1e-6)
    assert polynomial_mmd(fw, ff, n_subsets=5, seed=7) == polynomial_mmd(fw, ff, n_subsets=5, seed=7)
    with pytest.raises(GeometryError):
        polynomial_mmd(fw[:1], ff)
    with pytest.raises(GeometryError):
        polynomial_mmd(fw, ff[:, :5])


def test_polynomial_mmd_matches_the_kid_formula_on_full_sets():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(6, 3)), rng.normal(1.0, size=(6, 3))

    def k(u, v):
        return (u @ v / 3 + 1) ** 3

    m = 6
    kxx = sum(k(x[i], x[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    kyy = sum(k(y[i], y[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    kxy = sum(k(x[i], y[j]) for i in range(m) for j in range(m)) / (m * m)
    # with subset_size = m every subset is the whole set, only reordered
    assert polynomial_mmd(x, y, n_subsets=3) == pytest.approx(kxx + kyy - 2 * kxy)


def test_occupancy_features_layout():
    occ = np.zeros((2, 23, 64, 64), dtype=bool)
    occ[1, :, :8, :8] = True  # cube 1: the first 8x8 tile full at every height
    f = occupancy_features(occ)
    assert f.shape == (2, 4 * 8 * 8 + 23)
    assert np.all(f[0] == 0)
    assert f[1, 0] == 1.0 and f[1, 1] == 0.0
    assert f[1, -23:] == pytest.approx(np.full(23, 1 / 64))
    with pytest.raises(GeometryError):
        occupancy_features(np.zeros((2, 23, 60, 64), dtype=bool))


def test_height_slice_images():
    occ = np.zeros((2, 3, 4, 5), dtype=bool)
    occ[1, 2, 0, 0] = True
    img = height_slice_images(occ)
    assert img.shape == (6, 4, 5) and img.dtype == np.uint8
    assert img[5, 0, 0] == 255 and img.sum() == 255
    assert height_slice_images(occ[1]).shape == (3, 4, 5)


def test_bad_inputs_raise_precise_errors():
    with pytest.raises(GeometryError, match="one cube"):
        chamfer_distance(np.zeros((1, 2, 2, 2), bool), np.zeros((1, 2, 2, 2), bool))


def test_polynomial_mmd_shared_kernel_matrix_equals_per_subset_kernels(monkeypatch):
    import occdiff.eval.metrics as metrics

    rng = np.random.default_rng(2)
    a, b = rng.random((30, 7)), rng.random((25, 7)) * 1.2
    fast = polynomial_mmd(a, b, n_subsets=10, subset_size=20)
    monkeypatch.setattr(metrics, "_MAX_GRAM", 0)
    assert polynomial_mmd(a, b, n_subsets=10, subset_size=20) == pytest.approx(fast, rel=1e-9)
