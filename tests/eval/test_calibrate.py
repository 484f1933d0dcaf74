"""``occdiff eval calibrate``: fits the maps on a real (tiny, untrained) model's predictions over a small
dataset, writes them to its card; the server's engine and ``occdiff eval robustness`` then use them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from eval_cubes import corridor_observed, corridor_truth
from test_heldout import _write_dataset

from occdiff.cli import main
from occdiff.eval.robustness import Calibration, score_calibrated
from occdiff.shared.calibration import CalibrationMap
from occdiff.shared.cube import OCCUPIED, UNKNOWN


def test_score_calibrated_merges_and_scores_the_mapped_probability():
    truth = corridor_truth()
    observed = corridor_observed(truth)
    occ = truth == OCCUPIED
    unobserved = (truth != UNKNOWN) & (observed == UNKNOWN)
    samples = np.stack([occ, occ, ~occ])  # 2 of 3 right: frequency 2/3 on occupied, 1/3 on free voxels
    prob = np.full(truth.shape, 0.4, np.float32)
    up = CalibrationMap((0.0, 1.0), (0.0, 1.0))  # identity: 2/3 > 0.5 -> the truth back
    strict = CalibrationMap((0.0, 0.7, 1.0), (0.0, 0.45, 1.0))  # 2/3 -> below 0.5: nothing unobserved occupied
    cals = {"frequency": Calibration(), "probability": Calibration()}
    s = score_calibrated(truth, observed, samples, prob, {"frequency": up, "probability": up}, cals)
    assert s["iou_pmm_frequency_calibrated"] == 1.0 and s["iou_pmm_probability_calibrated"] < 1.0
    assert cals["frequency"].result()["voxels"] == np.count_nonzero(unobserved)
    s2 = score_calibrated(truth, observed, samples, prob, {"frequency": strict}, {})
    assert s2["iou_pmm_frequency_calibrated"] < 1.0
    assert set(s2) == {"iou_pmm_frequency_calibrated", "disagree_expected_frequency"}
    # 3 draws at the identity-mapped 0.4: not unanimous with probability 1 - 0.4^3 - 0.6^3
    assert s["disagree_expected_probability"] == pytest.approx(1 - 0.4 ** 3 - 0.6 ** 3)


@pytest.mark.slow
def test_cli_fits_writes_and_is_used(tmp_path, capsys):
    pytest.importorskip("torch")
    from occdiff.model.unet import read_card
    from occdiff.server.engine import Engine
    from occdiff.testing import save_untrained_model

    model = save_untrained_model(tmp_path / "tiny", model_id="tiny-cal", default_steps=2)
    data = _write_dataset(tmp_path / "data", split="val")
    out = tmp_path / "cal.json"
    args = ["eval", "calibrate", "--model", str(model), "--data", str(data), "--samples", "2", "--threads", "1",
            "--min-voxels", "1", "--json", str(out)]
    assert main(args) == 0
    assert read_card(model).calibration == {}  # no --write: the card is untouched
    res = json.loads(out.read_text())
    assert res["fit"]["cubes"] == 5 and res["fit"]["samples"] == 2 and res["fit"]["split"] == "val"
    freq = CalibrationMap.from_dict(res["maps"]["frequency"])
    assert set(freq.x) <= {0.0, 0.5, 1.0}  # 2 samples: fractions 0, 1/2, 1
    for kind in ("rc", "fc"):
        after = res["in_sample"][kind]["probability"]["after"]
        assert 0.0 <= after["ece"] <= 1.0 and after["voxels"] > 0
    assert (tmp_path / "cal-reliability.png").stat().st_size > 0
    assert "(in-sample)" in capsys.readouterr().out

    assert main(args + ["--write"]) == 0
    card = read_card(model)
    assert card.calibration["frequency"] == res["maps"]["frequency"] and card.calibration["fit"]["cubes"] == 5
    engine = Engine.from_dir(model, device="cpu", threads=1)
    assert engine.calibration == CalibrationMap.from_dict(res["maps"]["probability"])

    _write_dataset(data, split="test")
    rob = tmp_path / "r.json"
    assert main(["eval", "robustness", "--data", f"base={data}", "--model", str(model), "--samples", "2",
                 "--limit", "1", "--threads", "1", "--json", str(rob)]) == 0
    entry = json.loads(rob.read_text())["models"][str(model)]
    assert entry["calibration"]["cubes"] == 5
    fc = entry["variants"]["base"]["fc"]
    for kind in ("frequency", "probability"):
        assert fc[f"iou_pmm_{kind}_calibrated"]["n"] == 1 and fc[f"calibration_{kind}_calibrated"]["voxels"] > 0
    assert fc["calibration_probability"]["voxels"] == fc["calibration_probability_calibrated"]["voxels"]


def test_cli_refuses_what_cannot_be_fitted(tmp_path, capsys):
    model = tmp_path / "none"
    base = ["eval", "calibrate", "--model", str(model), "--data", str(tmp_path), "--json", str(tmp_path / "c.json")]
    assert main(base + ["--samples", "1"]) == 2
    assert "--samples must be >= 2" in capsys.readouterr().err
    assert main(base + ["--bins", "1"]) == 2
    assert "--bins must be in [2, 1000]" in capsys.readouterr().err
    assert main(base + ["--min-occupied-only", "-1"]) == 2
    assert "--min-occupied-only must be >= 0" in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()


@pytest.mark.slow
def test_cli_fits_occupied_only_maps_that_the_server_and_the_robustness_run_use(tmp_path, capsys):
    """Cubes with no observed free voxel get maps of their own (fitted on them alone) when there are at
    least ``--min-occupied-only`` of them; the card keeps them, the engine applies them to such cubes and
    ``occdiff eval robustness`` scores a card that has them."""
    pytest.importorskip("torch")
    from occdiff.model.unet import read_card
    from occdiff.server.engine import Engine
    from occdiff.shared.cube import FREE
    from occdiff.testing import save_untrained_model

    model = save_untrained_model(tmp_path / "tiny", model_id="tiny-cal", default_steps=2)
    data = _write_dataset(tmp_path / "data", split="val")
    truth = corridor_truth()
    occ_only = corridor_observed(truth)
    occ_only[occ_only == FREE] = UNKNOWN
    np.savez_compressed(data / "val" / "shard-00002.npz", origin=np.zeros((3, 3), np.int64),
                        world=np.zeros(3, np.int32), truth=np.stack([truth] * 3), observed=np.stack([occ_only] * 3),
                        kind=np.array([0, 1, 1], np.uint8))
    out = tmp_path / "cal.json"
    args = ["eval", "calibrate", "--model", str(model), "--data", str(data), "--samples", "2", "--threads", "1",
            "--min-voxels", "1", "--json", str(out)]
    assert main(args + ["--min-occupied-only", "4"]) == 0  # 3 such cubes: too few
    res = json.loads(out.read_text())
    assert "occupied_only" not in res["maps"] and res["fit"]["occupied_only_cubes"] == 3
    assert "no occupied-only maps: 3 cube(s)" in capsys.readouterr().out

    assert main(args + ["--min-occupied-only", "3", "--write"]) == 0
    res = json.loads(out.read_text())
    assert res["fit"]["occupied_only_maps"] is True and res["fit"]["cubes"] == 8
    regime = res["in_sample"]["occupied_only"]["probability"]
    assert regime["after"]["voxels"] == regime["before"]["voxels"] > 0
    assert regime["after"]["ece"] <= regime["general_map"]["ece"] + 1e-9  # fitted on them: no worse in-sample
    card = read_card(model)
    assert card.calibration["occupied_only"] == res["maps"]["occupied_only"]
    engine = Engine.from_dir(model, device="cpu", threads=1)
    assert engine.calibration_occupied_only == CalibrationMap.from_dict(res["maps"]["occupied_only"]["probability"])

    _write_dataset(data, split="test")
    rob = tmp_path / "r.json"
    assert main(["eval", "robustness", "--data", f"base={data}", "--model", str(model), "--samples", "2",
                 "--limit", "2", "--threads", "1", "--json", str(rob)]) == 0
    rc = json.loads(rob.read_text())["models"][str(model)]["variants"]["base"]["rc"]
    assert rc["iou_pmm_probability_calibrated"]["n"] == 2 and "occupied_only" not in rc  # the test split has none

    assert main(["eval", "robustness", "--data", f"val={data}", "--split", "val", "--model", str(model), "--samples",
                 "2", "--threads", "1", "--json", str(rob)]) == 0
    fc = json.loads(rob.read_text())["models"][str(model)]["variants"]["val"]["fc"]
    oo = fc["occupied_only"]
    assert oo["cubes"] == 2 and oo["calibration_probability_calibrated"]["voxels"] == oo["calibration_frequency"]["voxels"]
    assert 0 < oo["calibration_probability"]["voxels"] < fc["calibration_probability"]["voxels"]
