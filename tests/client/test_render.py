"""Fig.-1-like pictures: the colour rules of the top-down view, the oblique raster, PNGs on disk."""

from __future__ import annotations

import numpy as np
import pytest

from occdiff.client import render
from occdiff.client.mapping import OccupancyMap
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN, CubeGeometry


def _snapshot() -> render.MapSnapshot:
    """A 10 x 8 x 6 box ([z, x, y]): floor at z=1 observed under x<5, a wall column at x=2,y=3,
    a predicted wall at x=7,y=5, predicted floor at x=8,y=1, observed free air at x=4,y=6."""
    nz, nx, ny = 10, 8, 6
    sensor = np.full((nz, nx, ny), UNKNOWN, dtype=np.uint8)
    sensor[1, :5, :] = OCCUPIED
    sensor[1:9, 2, 3] = OCCUPIED
    sensor[3, 4, 5] = FREE
    merged = sensor.copy()
    merged[2:8, 7, 5] = OCCUPIED
    merged[1, 7, 1] = OCCUPIED
    return render.MapSnapshot((0, 0, 0), 0.1, sensor, merged, robot=np.array([0.25, 0.25, 0.5]),
                              trajectory=np.array([[0.05, 0.05, 0.5], [0.25, 0.25, 0.5]]),
                              frontiers=np.array([[0.6, 0.4, 0.5]]), vertices=np.array([[0.3, 0.3, 0.5]]),
                              cubes=[((0, 0, 0), (10, 8, 6), "rc")], title="unit")


def test_topdown_colours():
    snap = _snapshot()
    img = render.topdown_image(snap)  # rows y, columns x
    np.testing.assert_array_equal(img[3, 2], render.GREEN)
    np.testing.assert_array_equal(img[0, 0], render.LIGHT_GREEN)
    np.testing.assert_array_equal(img[5, 7], render.RED)
    np.testing.assert_array_equal(img[1, 7], render.LIGHT_RED)
    np.testing.assert_array_equal(img[5, 4], render.LIGHT_GREEN)  # floor below the free voxel wins
    np.testing.assert_array_equal(img[0, 6], render.UNKNOWN_WHITE)
    bl = render.topdown_image(snap, predicted=False)
    np.testing.assert_array_equal(bl[5, 7], render.UNKNOWN_WHITE)  # sensor only: no predictions


def test_oblique_raster_keeps_the_nearest_point():
    u = np.array([0.0, 0.0, 1.0])
    v = np.array([0.0, 0.0, 1.0])
    depth = np.array([5.0, 1.0, 3.0])
    col = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    img = render._splat(u, v, depth, col, (1.2, 1.2), 0.1)
    assert img.shape[2] == 4
    np.testing.assert_array_equal(img[0, 0, :3], [0, 1.0, 0])  # the nearer of the two at the origin
    hit = np.argwhere(img[..., 3] > 0)
    assert len(hit) == 8  # two squares of 2 x 2 pixels
    assert render._splat(u[:0], v[:0], depth[:0], col[:0], (1.0, 1.0), 0.1)[..., 3].sum() == 0


@pytest.mark.slow
def test_pictures_are_written(tmp_path):
    snap = _snapshot()
    a = render.render_snapshot(snap, tmp_path / "s.png")
    b = render.render_overview(snap, tmp_path / "o.png", truth=snap.sensor)
    history = [{"pose": 0, "explored": {"bl": {"iou": 0.5, "precision": 0.9, "recall": 0.5},
                                        "pmm": {"iou": 0.6, "precision": 0.8, "recall": None}}},
               {"pose": 5, "explored": {"bl": {"iou": 0.55, "precision": 0.9, "recall": 0.6},
                                        "pmm": {"iou": 0.65, "precision": 0.8, "recall": 0.7}}}]
    c = render.plot_metrics(history, tmp_path / "m.png")
    for p in (a, b, c):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 5000


def test_take_snapshot_cuts_both_views():
    m = OccupancyMap()
    pts = np.array([[1.05, 0.05, 0.05]], dtype=np.float32)
    m.insert_scan(pts, np.array([0.05, 0.05, 0.05]))
    geo = CubeGeometry(shape=(1, 4, 1), z_below=0.0)
    pred = np.zeros(geo.shape, dtype=bool)
    pred[0, 3, 0] = True
    m.merge((11, 0, 0), geo, pred)
    snap = render.take_snapshot(m, (0, 0, 0), (1, 16, 1))
    assert snap.sensor[0, 10, 0] == OCCUPIED and snap.sensor[0, 5, 0] == FREE and snap.sensor[0, 14, 0] == UNKNOWN
    assert snap.merged[0, 14, 0] == OCCUPIED
