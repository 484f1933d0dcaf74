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
