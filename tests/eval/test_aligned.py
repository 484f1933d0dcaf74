"""Cubes turned to their walls: the wall-direction estimate, the turn and its inverse, the corners."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occdiff.eval.aligned import dominant_yaw, reached, turn
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN


def _room(yaw_deg: float, n: int = 64, nz: int = 8) -> np.ndarray:
    """A cube with two perpendicular walls through its centre, turned by ``yaw_deg``, free elsewhere."""
    cube = np.full((nz, n, n), FREE, np.uint8)
    c = (n - 1) / 2
    t = np.linspace(-25, 25, 400)
    a = math.radians(yaw_deg)
    for dx, dy in ((math.cos(a), math.sin(a)), (-math.sin(a), math.cos(a))):
        i = np.rint(c + t * dx).astype(int)
        j = np.rint(c + t * dy).astype(int)
        cube[1:6, i, j] = OCCUPIED
    return cube


@pytest.mark.parametrize("yaw", [0.0, 12.0, 30.0, -20.0, 44.0, 75.0])
def test_dominant_yaw_finds_the_walls_modulo_90_degrees(yaw):
    got = math.degrees(dominant_yaw(_room(yaw)))
    want = (yaw + 45) % 90 - 45
    assert abs((got - want + 45) % 90 - 45) < 2.0
    assert -45 <= got < 45


def test_no_walls_no_turn():
    cube = np.full((8, 64, 64), UNKNOWN, np.uint8)
    cube[0] = OCCUPIED  # a floor: one layer per column, no wall
    assert dominant_yaw(cube) == 0.0


def test_turning_to_the_walls_aligns_them_and_back_restores_the_middle():
    cube = _room(30.0)
    yaw = dominant_yaw(cube)
    aligned = turn(cube, -yaw, UNKNOWN)
    assert abs(math.degrees(dominant_yaw(aligned))) < 2.0
    back = turn(aligned, yaw, UNKNOWN)
    cover = reached(cube.shape[-2:], yaw)
    assert cover[32, 32] and not cover[0, 0] and not cover[63, 63]  # the corners are lost, the middle is not
    agree = np.mean(back[:, cover] == cube[:, cover])
    assert agree > 0.93  # nearest-neighbour twice: voxels along the one-voxel diagonal walls move by one
    assert np.array_equal(turn(cube, 0.0, UNKNOWN), cube)
    assert turn(cube[None].repeat(2, 0), -yaw, UNKNOWN).shape == (2, *cube.shape)


@pytest.mark.slow
def test_robustness_align_turns_a_turned_cube_and_keeps_its_observation(tmp_path):
    """``occdiff eval robustness --align`` with a real (tiny, untrained) model on a cube whose walls run at
    30 degrees: the yaw is found and recorded, and the turned-back samples keep every observed voxel."""
    pytest.importorskip("torch")
    import json

    from occdiff.cli import main
    from occdiff.eval.robustness import aligned_predictions
    from occdiff.server.engine import Engine
    from occdiff.shared.cube import DEFAULT_GEOMETRY
    from occdiff.testing import save_untrained_model

    nz, nx, ny = DEFAULT_GEOMETRY.shape
    truth = _room(30.0, n=nx, nz=nz)
    observed = truth.copy()
    observed[:, :, ny // 2:] = UNKNOWN  # half seen
    root = tmp_path / "data"
    (root / "test").mkdir(parents=True)
    np.savez_compressed(root / "test" / "shard-00000.npz", truth=np.stack([truth] * 2),
                        observed=np.stack([observed] * 2), kind=np.array([0, 1], np.uint8),
                        origin=np.zeros((2, 3), np.int64), world=np.zeros(2, np.int32))
    (root / "manifest.json").write_text(json.dumps({"format": "occdiff-dataset/1",
                                                    "geometry": DEFAULT_GEOMETRY.to_dict()}))
    model = save_untrained_model(tmp_path / "tiny", model_id="tiny-align", default_steps=1)
    out = tmp_path / "r.json"
    assert main(["eval", "robustness", "--data", f"rot={root}", "--model", str(model), "--samples", "2",
                 "--threads", "1", "--align", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["align"] is True
    (yaw,) = res["models"][str(model)]["variants"]["rot"]["fc"]["align_yaw_deg"]
    assert abs(yaw - 30.0) < 2.0
    engine = Engine.from_dir(model, device="cpu", threads=1)
    ((i, masks, prob, y),) = list(aligned_predictions(engine, observed[None], samples=2, steps=1, sampler="ddpm"))
    assert i == 0 and abs(y - 30.0) < 2.0 and masks.shape == (2, *truth.shape)
    assert masks[:, observed == OCCUPIED].all() and not masks[:, observed == FREE].any()
    assert np.all(prob[observed == OCCUPIED] == 1.0) and np.all(prob[observed == FREE] == 0.0)
