"""Held-out evaluation on a small dataset written in the shard format, and the `occdiff eval` CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from eval_cubes import corridor_observed, corridor_truth

from occdiff.cli import main
from occdiff.eval.baselines import geometric_completion, sensor_only
from occdiff.eval.heldout import evaluate_predictor, iter_cubes, load_cubes
from occdiff.shared.cube import DEFAULT_GEOMETRY, OCCUPIED, UNKNOWN
from occdiff.shared.errors import DataError, GeometryError


def _write_dataset(root, split="test"):
    """Two shards: 3 rc cubes (fully observed but one) and 2 fc cubes (half observed), one random."""
    truth = corridor_truth()
    half = corridor_observed(truth)
    full = truth.copy()
    truth_out = truth.copy()
    truth_out[:, :, 60:] = UNKNOWN  # a strip outside the world: never scored
    shards = [
        {"truth": np.stack([truth, truth_out]), "observed": np.stack([full, half]), "kind": np.array([0, 0], np.uint8)},
        {"truth": np.stack([truth, truth, truth, truth]), "observed": np.stack([full, half, half, half]),
         "kind": np.array([0, 1, 1, 2], np.uint8)},
    ]
    (root / split).mkdir(parents=True)
    for i, s in enumerate(shards):
        n = len(s["kind"])
        np.savez_compressed(root / split / f"shard-{i:05d}.npz", origin=np.zeros((n, 3), np.int64),
                            world=np.zeros(n, np.int32), **s)
    manifest = {"format": "occdiff-dataset/1", "geometry": DEFAULT_GEOMETRY.to_dict()}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


@pytest.fixture
def dataset(tmp_path):
    return _write_dataset(tmp_path / "data")


def test_iter_cubes_kinds_and_limit(dataset):
    got = load_cubes(dataset, "test", kinds=("rc", "fc"))
    assert list(got["kind"]) == [0, 0, 0, 1, 1]
    limited = load_cubes(dataset, "test", kinds=("rc", "fc", "random"), limit=1)
    assert list(limited["kind"]) == [0, 1, 2]
    assert sum(len(s["kind"]) for s in iter_cubes(dataset, "test", kinds=("fc",))) == 2


def test_sensor_only_metrics_on_known_cubes(dataset):
    res = evaluate_predictor(sensor_only, dataset, "test", kinds=("rc", "fc"), progress=False)
    json.dumps(res, allow_nan=False)
    rc, fc = res["kinds"]["rc"], res["kinds"]["fc"]
    assert rc["n_cubes"] == 3 and fc["n_cubes"] == 2
    # fully observed cubes are perfect for the sensor alone; the half-observed one is not
    truth = corridor_truth()
    half = corridor_observed(truth)
    true = truth == OCCUPIED
    seen = (half == OCCUPIED).sum()
    assert fc["whole"]["pooled"]["precision"] == 1.0
    assert fc["whole"]["pooled"]["recall"] == pytest.approx(seen / true.sum())
    assert fc["unobserved"]["pooled"]["iou"] == 0.0 and fc["unobserved"]["pooled"]["tp"] == 0
    assert fc["unknown_fraction"] == pytest.approx((half == UNKNOWN).mean())
    # rc: two full cubes with IoU 1 and one half cube whose strip outside the world is not scored
    inside = np.ones(truth.shape, bool)
    inside[:, :, 60:] = False
    half_iou = (true & inside & (half == OCCUPIED)).sum() / (true & inside).sum()
    assert rc["whole"]["mean"]["iou"] == pytest.approx((2 + half_iou) / 3)
    assert rc["whole"]["chamfer_m"] > 0 and fc["kernel_distance_x1000"] > 0
    assert "skipped" in rc["fid"]


def test_geometric_beats_sensor_only_on_the_unobserved_part(dataset):
    base = evaluate_predictor(sensor_only, dataset, kinds=("fc",), progress=False)["kinds"]["fc"]
    geo = evaluate_predictor(geometric_completion, dataset, kinds=("fc",), progress=False)["kinds"]["fc"]
    assert geo["unobserved"]["pooled"]["iou"] > 0.1 > base["unobserved"]["pooled"]["iou"] == 0.0
    assert geo["whole"]["pooled"]["iou"] > base["whole"]["pooled"]["iou"]


def test_bad_data_and_bad_predictors(dataset, tmp_path):
    with pytest.raises(DataError, match="no shards"):
        evaluate_predictor(sensor_only, tmp_path / "nothing", progress=False)
    with pytest.raises(DataError, match="unknown cube kind"):
        evaluate_predictor(sensor_only, dataset, kinds=("rc", "sideways"), progress=False)
    with pytest.raises(GeometryError, match="predict_fn returned"):
        evaluate_predictor(lambda obs: obs, dataset, progress=False)
    bad = tmp_path / "bad"
    (bad / "test").mkdir(parents=True)
    np.savez_compressed(bad / "test" / "shard-00000.npz", truth=np.zeros((1, 2, 2, 2), np.uint8))
    with pytest.raises(DataError, match="missing array"):
        evaluate_predictor(sensor_only, bad, progress=False)
    (bad / "test" / "shard-00000.npz").write_bytes(b"garbage")
    with pytest.raises(DataError, match="unreadable shard"):
        evaluate_predictor(sensor_only, bad, progress=False)


def test_cli_heldout_writes_json(dataset, tmp_path, capsys):
    out = tmp_path / "res.json"
    assert main(["eval", "heldout", "--data", str(dataset), "--json", str(out), "--limit", "2"]) == 0
    res = json.loads(out.read_text())
    assert set(res["methods"]) == {"sensor_only", "geometric"}
    assert res["methods"]["geometric"]["kinds"]["rc"]["n_cubes"] == 2
    printed = capsys.readouterr().out
    assert "sensor_only" in printed and "FID/KID skipped" in printed


def test_cli_tune_geo(tmp_path, capsys):
    data = _write_dataset(tmp_path / "d", split="val")
    out = tmp_path / "tune.json"
    assert main(["eval", "tune-geo", "--data", str(data), "--passes", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["best_score"] >= max(h["score"] for h in res["history"]) - 1e-12
    assert res["iou_best"]["fc"] >= res["iou_sensor_only"]["fc"]


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["eval", "heldout", "--data", str(tmp_path / "missing")]) == 2
    assert "no shards" in capsys.readouterr().err


@pytest.mark.slow
def test_on_a_dataset_the_simulator_wrote(tmp_path):
    """The real generator's shards (three small procedural buildings) through both baselines."""
    from occdiff.sim.dataset import DatasetParams, generate

    generate(tmp_path / "sim", 3, seed=11, params=DatasetParams(cubes_per_world=6, max_poses=8), progress=False)
    base = evaluate_predictor(sensor_only, tmp_path / "sim", "test", progress=False)
    geo = evaluate_predictor(geometric_completion, tmp_path / "sim", "test", progress=False)
    for kind in ("rc", "fc"):
        b, g = base["kinds"][kind], geo["kinds"][kind]
        assert b["n_cubes"] == g["n_cubes"] > 0
        assert 0.0 < b["unknown_fraction"] < 1.0
        assert b["whole"]["pooled"]["iou"] > 0.2
        assert g["unobserved"]["pooled"]["tp"] > 0 == b["unobserved"]["pooled"]["tp"]


@pytest.mark.slow
def test_cli_heldout_scores_a_real_model_dir(dataset, tmp_path):
    """A tiny untrained U-Net saved as a model dir, through `occdiff eval heldout --model` (real engine)."""
    pytest.importorskip("torch")
    from occdiff.testing import save_untrained_model

    model = save_untrained_model(tmp_path / "tiny", model_id="tiny-eval", default_steps=2)
    runs = []
    for name in ("a.json", "b.json"):
        out = tmp_path / name
        assert main(["eval", "heldout", "--data", str(dataset), "--model", str(model), "--limit", "2",
                     "--threads", "1", "--json", str(out)]) == 0
        runs.append(json.loads(out.read_text()))
    res = runs[0]
    assert set(res["methods"]) == {"sensor_only", "geometric", "model"}
    assert res["model"]["dir"] == str(model)
    m, base = res["methods"]["model"]["kinds"]["fc"], res["methods"]["sensor_only"]["kinds"]["fc"]
    assert m["n_cubes"] == 2
    # inpainting keeps every observed voxel: nothing the sensor saw occupied is lost
    assert m["whole"]["pooled"]["recall"] >= base["whole"]["pooled"]["recall"]

    def without_timings(r):
        return {k: {m: v for m, v in kind.items() if m != "predict_seconds"}
                for k, kind in r["methods"]["model"]["kinds"].items()}

    assert without_timings(runs[0]) == without_timings(runs[1])  # seeded: a rerun gives the same numbers
