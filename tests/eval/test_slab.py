"""``occdiff eval slab``: the voxel under the floor's surface decides whole-cube IoU only when it is scored."""

from __future__ import annotations

import json

import pytest

from occdiff.cli import main
from occdiff.eval.slab import slab_rows


def test_known_truth_scoring_does_not_score_the_slab_layer():
    # seed 990000001 has a one-voxel floor: every prediction of a second floor voxel is a false wall when
    # the layer is scored, and unscored in the known truth
    (row,) = slab_rows([990000001], poses=12, every=6)
    assert row["slab_voxels"] == 1 and row["cubes"] == 2
    # the sensor never sees under the floor: its IoU is the same either way
    assert row["sensor_only_known"] == pytest.approx(row["sensor_only_all_voxels"], abs=1e-3)
    assert row["geometric_known"] > row["geometric_all_voxels"] + 0.05
    assert row["geometric_false_outside"] + row["geometric_false_inside"] > 0 and 0 < row["outside_column_share"] < 1
    # the outside false voxels next to the building are a part of them
    assert 0 <= row["geometric_false_behind_outer_wall"] <= row["geometric_false_outside"]


def test_cli_writes_rows_and_machine_and_refuses_bad_counts(tmp_path, capsys):
    out = tmp_path / "slab.json"
    assert main(["eval", "slab", "--seed", "990000000", "--poses", "6", "--every", "5", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["rows"][0]["slab_voxels"] == 2 and doc["rows"][0]["cubes"] == 2
    assert doc["machine"]["cpu_count"] >= 1 and doc["sensor_height_m"] == 1.0
    assert "slab 2" in capsys.readouterr().out
    assert main(["eval", "slab", "--seed", "1", "--every", "0"]) == 2
    assert "--every" in capsys.readouterr().err
    assert main(["eval", "slab", "--seed", "1", "--sensor-height", "3"]) == 2
    assert "--sensor-height" in capsys.readouterr().err
    assert main(["eval", "slab", "--seed", "1", "--samples", "0"]) == 2
    assert "--samples" in capsys.readouterr().err


@pytest.mark.slow
def test_a_models_pmm_is_scored_beside_the_baselines_and_split_by_the_outer_walls(tmp_path):
    """``--model``: a real (tiny, untrained) model's merged samples get the same scores, the inside-only IoU
    and the split of its false voxels; the inside-only scoring never counts a voxel outside the building."""
    pytest.importorskip("torch")
    from occdiff.testing import save_untrained_model

    model = save_untrained_model(tmp_path / "tiny", model_id="tiny-slab", default_steps=1)
    out = tmp_path / "slab.json"
    assert main(["eval", "slab", "--seed", "990000000", "--poses", "6", "--every", "5", "--model", str(model),
                 "--samples", "2", "--threads", "1", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    row = doc["rows"][0]
    assert doc["model_id"] == "tiny-slab" and doc["samples"] == 2
    for m in ("sensor_only", "geometric", "model"):
        assert 0.0 <= row[f"{m}_inside"] <= 1.0 and 0.0 <= row[f"{m}_known"] <= 1.0
    assert row["model_false_outside"] + row["model_false_inside"] >= 0
    assert row["geometric_false_outside"] > 0  # the rule fills floor beyond the outer walls here ...
    assert row["geometric_inside"] > row["geometric_known"]  # ... which the inside-only scoring leaves out
    assert 0 <= row["model_false_behind_outer_wall"] <= row["model_false_outside"]
