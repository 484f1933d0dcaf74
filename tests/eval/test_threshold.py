"""``occdiff eval threshold``: the pure choice, the grid parser, and the command on a real (tiny, untrained)
model over a small dataset, writing the choice to its card."""

from __future__ import annotations

import json

import pytest
from test_heldout import _write_dataset

from occdiff.cli import main
from occdiff.eval.threshold import choose, parse_grid
from occdiff.shared.errors import ConfigError


def test_choose_takes_the_best_mean_over_rows_and_the_lower_threshold_on_a_tie():
    grid = (-0.2, 0.0, 0.2)
    rows = {"a": {"rc": {"pmm": [0.5, 0.6, 0.4]}, "fc": {"pmm": [0.3, 0.2, 0.5]}},  # means 0.4, 0.4, 0.45
            "b": {"rc": {"pmm": [0.6, 0.6, 0.4]}}}
    best, means = choose(rows, grid)
    assert means == pytest.approx({"-0.20": 1.4 / 3, "+0.00": 1.4 / 3, "+0.20": 1.3 / 3})
    assert best == -0.2  # tie between -0.2 and 0.0: the lower
    rows["b"]["rc"]["pmm"] = [0.6, 0.7, 0.4]
    assert choose(rows, grid)[0] == 0.0


def test_parse_grid_sorts_and_refuses_bad_thresholds():
    assert parse_grid("0.2, -0.1,0") == (-0.1, 0.0, 0.2)
    for bad, text in [("", "at least one"), ("0.1,x", "comma-separated numbers"), ("0.1,0.1", "repeats"),
                      ("-1,0", "strictly between"), ("0.5,1.5", "strictly between")]:
        with pytest.raises(ConfigError, match=text):
            parse_grid(bad)


@pytest.mark.slow
def test_cli_chooses_on_validation_and_writes_the_card(tmp_path, capsys):
    pytest.importorskip("torch")
    from occdiff.model.unet import read_card
    from occdiff.testing import save_untrained_model

    model = save_untrained_model(tmp_path / "tiny", model_id="tiny-thr", default_steps=2)
    data = _write_dataset(tmp_path / "data", split="val")
    out = tmp_path / "thr.json"
    args = ["eval", "threshold", "--model", str(model), "--data", f"v={data}", "--samples", "2", "--threads", "1",
            "--grid=-0.9,0,0.9", "--json", str(out)]
    before = read_card(model).threshold
    assert main(args) == 0
    res = json.loads(out.read_text())
    assert res["grid"] == [-0.9, 0.0, 0.9] and res["chosen"] in res["grid"] and res["card_threshold"] == before
    assert set(res["rows"]["v"]) == {"rc", "fc"} and res["rows"]["v"]["rc"]["cubes"] == 3
    assert all(len(r["pmm"]) == 3 and all(0.0 <= v <= 1.0 for v in r["pmm"]) for r in res["rows"]["v"].values())
    # an untrained model's values are noise around 0: -0.9 calls nearly every unobserved voxel occupied and
    # 0.9 nearly none, so the IoU differs across the grid
    assert len(set(res["mean_pmm"].values())) > 1
    assert (tmp_path / "thr.png").stat().st_size > 0
    assert "chosen threshold" in capsys.readouterr().out
    assert read_card(model).threshold == before  # no --write: the card is untouched
    assert main(args + ["--write"]) == 0
    assert read_card(model).threshold == json.loads(out.read_text())["chosen"]
    with pytest.raises(SystemExit) as exc:  # a bad grid: the parser's precise message
        main(args[:-3] + ["--grid=0.1,0.1", "--json", str(out)])
    assert exc.value.code == 2 and "--grid repeats a threshold" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # never the test split
        main(args[:-2] + ["--split", "test", "--json", str(out)])
    assert exc.value.code == 2 and "invalid choice: 'test'" in capsys.readouterr().err
