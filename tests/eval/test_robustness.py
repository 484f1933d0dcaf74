"""Robustness / diversity / calibration scoring: the pure functions on hand-made cubes, then the command on a
real (tiny, untrained) model over a small dataset."""

from __future__ import annotations

import json

import numpy as np
import pytest
from eval_cubes import corridor_observed, corridor_truth
from test_heldout import _write_dataset

from occdiff.cli import main
from occdiff.eval.robustness import (
    Calibration,
    expected_disagreement,
    interval,
    pmm_vote,
    score_calibrated,
    score_cube,
)
from occdiff.shared.calibration import CalibrationMap
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN


def test_pmm_vote_is_a_majority_on_unobserved_voxels_and_keeps_observations():
    observed = np.array([UNKNOWN, UNKNOWN, UNKNOWN, OCCUPIED, FREE], dtype=np.uint8)
    samples = np.array([[1, 1, 0, 0, 1], [1, 0, 0, 0, 1], [1, 1, 0, 0, 1], [0, 0, 1, 0, 1], [1, 0, 0, 0, 1]],
                       dtype=bool)
    assert pmm_vote(observed, samples).tolist() == [True, False, False, True, False]
    assert pmm_vote(observed[:3], samples[:2, :3]).tolist() == [True, False, False]  # a tie stays free


def test_calibration_of_a_perfect_and_an_overconfident_predictor():
    rng = np.random.default_rng(0)
    p = rng.random(200_000)
    y = rng.random(200_000) < p  # outcomes drawn at the predicted rate: calibrated
    good = Calibration()
    good.add(p, y)
    assert good.result()["ece"] < 0.01
    bad = Calibration()
    bad.add(np.where(p > 0.5, 1.0, 0.0), y)  # always sure: off by about a quarter on average
    r = bad.result()
    assert r["ece"] > 0.2 and r["brier"] > good.result()["brier"]
    assert Calibration().result()["ece"] is None


def test_score_cube_diversity_and_iou():
    truth = corridor_truth()
    observed = corridor_observed(truth)
    occ = truth == OCCUPIED
    same = np.stack([occ] * 3)
    s = score_cube(truth, observed, same, occ)
    assert s["iou_sample"] == s["iou_pmm"] == s["iou_geometric"] == 1.0
    assert s["disagree"] == 0.0 and s["pairwise_iou"] == [1.0, 1.0, 1.0]
    unobserved = (truth != UNKNOWN) & (observed == UNKNOWN)
    flipped = occ.copy()
    flipped[unobserved] = ~flipped[unobserved]
    s2 = score_cube(truth, observed, np.stack([occ, flipped]), occ)
    assert s2["disagree"] == 1.0 and s2["iou_sample"] == 1.0 and s2["iou_sensor"] < 1.0
    assert interval([0.5, 0.5])["lo"] == 0.5 and interval([])["n"] == 0
    cal = Calibration()
    s3 = score_cube(truth, observed, same, occ, probability=occ.astype(np.float32), probability_cal=cal)
    assert s3["iou_pmm_probability"] == 1.0 and cal.result()["brier"] == 0.0


def test_expected_disagreement_of_calibrated_draws():
    assert expected_disagreement([0.0, 1.0], 5) == 0.0  # sure voxels: draws agree
    assert expected_disagreement([0.5], 5) == pytest.approx(1 - 2 / 32)
    assert expected_disagreement([0.5], 1) == 0.0 and expected_disagreement([], 5) == 0.0
    rng = np.random.default_rng(1)  # against draws: the share of voxels on which 5 draws are not unanimous
    p = rng.random(20_000)
    draws = rng.random((5, p.size)) < p
    votes = draws.sum(axis=0)
    assert expected_disagreement(p, 5) == pytest.approx(np.mean((votes > 0) & (votes < 5)), abs=0.01)


def test_score_calibrated_reports_the_spread_of_calibrated_draws():
    truth = corridor_truth()
    observed = corridor_observed(truth)
    unobserved = (truth != UNKNOWN) & (observed == UNKNOWN)
    samples = np.stack([truth == OCCUPIED] * 5)
    half = np.full(truth.shape, 0.5, dtype=np.float32)
    identity = CalibrationMap(x=[0.0, 1.0], y=[0.0, 1.0])
    out = score_calibrated(truth, observed, samples, half, {"probability": identity}, {})
    assert unobserved.any() and out["disagree_expected_probability"] == pytest.approx(1 - 2 / 32)


@pytest.mark.slow
def test_cli_scores_a_real_model_on_variant_datasets(tmp_path):
    pytest.importorskip("torch")
    from occdiff.testing import save_untrained_model

    model = save_untrained_model(tmp_path / "tiny", model_id="tiny-robust", default_steps=2)
    data = _write_dataset(tmp_path / "data")
    out = tmp_path / "r.json"
    assert main(["eval", "robustness", "--data", f"base={data}", "--data", f"again={data}", "--model", str(model),
                 "--samples", "2", "--limit", "1", "--threads", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    entry = res["models"][str(model)]
    fc = entry["variants"]["base"]["fc"]
    assert fc["cubes"] == 1 and fc["iou_pmm"]["n"] == 1 and 0.0 <= fc["disagree"]["mean"] <= 1.0
    assert fc["iou_pmm_probability"]["n"] == 1 and 0.0 <= fc["calibration_probability"]["ece"] <= 1.0
    assert entry["variants"]["base"] == entry["variants"]["again"] | {
        "rc": {**entry["variants"]["again"]["rc"], "seconds": entry["variants"]["base"]["rc"]["seconds"]},
        "fc": {**entry["variants"]["again"]["fc"], "seconds": fc["seconds"]}}  # seeded: the same numbers
    assert (tmp_path / "r-reliability.png").stat().st_size > 0 and (tmp_path / "r-pairwise.png").exists()
    assert main(["eval", "robustness", "--data", "nodir", "--model", str(model), "--json", str(out)]) == 2
    # --split val scores the validation buildings (for choosing a checkpoint); a set without them is an error
    val = _write_dataset(tmp_path / "val-only", split="val")
    out_val = tmp_path / "v.json"
    assert main(["eval", "robustness", "--data", f"base={val}", "--split", "val", "--model", str(model),
                 "--samples", "2", "--limit", "1", "--threads", "1", "--json", str(out_val)]) == 0
    res_val = json.loads(out_val.read_text())
    assert res_val["split"] == "val" and res["split"] == "test"
    assert res_val["models"][str(model)]["variants"]["base"]["fc"]["iou_pmm"] == fc["iou_pmm"]  # the same cubes
    assert main(["eval", "robustness", "--data", f"base={val}", "--model", str(model), "--samples", "2",
                 "--json", str(out_val)]) == 2  # no test split there
