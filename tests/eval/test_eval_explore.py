"""The exploration comparison: the paired statistic, the report, and both commands end to end (sensor only)."""

from __future__ import annotations

import json

import pytest

from occdiff.eval.explore.report import paired, write_report
from occdiff.eval.explore.runs import dead_end_entries, path_to
from occdiff.eval.explore.world import HELDOUT_SEEDS, VALIDATION_SEEDS, world_names
from occdiff.shared.errors import ConfigError


def _run(world, variant, p80, *, cov=(0.2, 0.6, 0.85, 0.9)):
    path = [0.0, 10.0, float(p80), float(p80) + 10]
    return {"world": world, "variant": variant, "stop_reason": "coverage target", "poses": 4, "path_m": path[-1],
            "coverage_final": cov[-1], "path_to": {"50": path[1], "80": float(p80), "90": path[-1]},
            "time_to_s": {"50": 1.0, "80": 2.0, "90": 3.0}, "collisions": 0, "dead_end_entries": 1, "replans": 3,
            "blocked_replans": 0, "goals": {"local": 3, "global": 1, "none": 0}, "prediction_requests": 5,
            "predictions_merged": 5, "plan_ms": {"median": 50.0, "p90": 60.0, "max": 70.0, "n": 4},
            "wall_s": 4.0, "explorable_m3": 100.0,
            "series": {"path_m": path, "wall_s": [0.0, 1.0, 2.0, 3.0], "coverage": list(cov),
                       "observed_m3": [20.0, 60.0, 85.0, 90.0]},
            "trajectory": [[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]}


def test_path_to_and_turnarounds():
    assert path_to([0.1, 0.5, 0.8], [0.0, 2.0, 5.0], 0.5) == 2.0
    assert path_to([0.1, 0.5], [0.0, 2.0], 0.8) is None
    poses = [[0, 0, 0, 0.0], [1, 0, 0, 0.0], [0.5, 0, 0, 3.1], [0, 0, 0, 3.1], [0, 1, 0, 1.57]]
    assert dead_end_entries(poses) == 1


def test_world_names_expand_heldout_and_validation():
    assert world_names("heldout3,env1") == [str(s) for s in HELDOUT_SEEDS[:3]] + ["env1"]
    assert world_names("val2") == [str(s) for s in VALIDATION_SEEDS[:2]]
    assert not set(VALIDATION_SEEDS) & set(HELDOUT_SEEDS)
    for bad in ("val0", "valx", f"heldout{len(HELDOUT_SEEDS) + 1}"):
        with pytest.raises(ConfigError, match="N from 1"):
            world_names(bad)


def test_paired_saving_and_its_interval():
    runs = {("a", "sensor"): _run("a", "sensor", 100), ("a", "blocked"): _run("a", "blocked", 80),
            ("b", "sensor"): _run("b", "sensor", 100), ("b", "blocked"): _run("b", "blocked", 90),
            ("c", "sensor"): _run("c", "sensor", 100), ("c", "blocked"): _run("c", "blocked", 103)}
    c = paired(runs, ["a", "b", "c"], "blocked")
    assert c["n"] == 3 and c["mean_saving"] == pytest.approx((0.2 + 0.1 - 0.03) / 3)
    assert c["ci95"][0] < c["mean_saving"] < c["ci95"][1]
    assert c["worst_world"] == "c" and c["never_worse_than_5_percent"] and not c["meets_10_percent"]
    failed = dict(runs)
    failed[("c", "blocked")] = dict(runs[("c", "blocked")], path_to={"50": 10.0, "80": None, "90": None})
    c = paired(failed, ["a", "b", "c"], "blocked")
    assert c["n"] == 2 and c["failed_worlds"] == ["c"] and not c["never_worse_than_5_percent"]
    failed[("b", "sensor")] = dict(runs[("b", "sensor")], path_to={"50": 10.0, "80": None, "90": None})
    c = paired(failed, ["a", "b", "c"], "blocked")
    assert c["n"] == 1 and c["failed_worlds"] == ["c"] and c["sensor_failed_worlds"] == ["b"]


def test_several_seeds_pair_by_run_and_judge_each_building_by_its_mean():
    from occdiff.eval.explore.compare import parse_seeds
    from occdiff.eval.explore.report import building_of, case_name

    assert [case_name("990001000", s) for s in (0, 2)] == ["990001000", "990001000-seed2"]
    assert building_of("990001000-seed2") == "990001000" == building_of("990001000") and building_of("a-seedx") == "a-seedx"
    assert parse_seeds(None, 3) == (3,) and parse_seeds("0, 1,2", 0) == (0, 1, 2)
    for bad in ("", "0,0", "1,x", "-1"):
        with pytest.raises(ConfigError):
            parse_seeds(bad, 0)
    paths = {("a", 0): (100, 80), ("a", 1): (100, 110), ("b", 0): (100, 90), ("b", 1): (100, 90)}
    runs = {}
    for (w, sd), (ps, pv) in paths.items():
        c = case_name(w, sd)
        runs[(c, "sensor")], runs[(c, "blocked")] = _run(c, "sensor", ps), _run(c, "blocked", pv)
    c = paired(runs, [case_name(w, sd) for w in "ab" for sd in (0, 1)], "blocked")
    # a: +20 % and -10 % (mean +5 %), b: +10 % twice: two buildings, the interval over them
    assert c["n"] == 2 and c["cases"] == 4 and c["per_building"] == pytest.approx({"a": 0.05, "b": 0.10})
    assert c["mean_saving"] == pytest.approx(0.075) and c["worst_world"] == "a"
    assert c["worst_case"] == "a-seed1" and c["worst_case_saving"] == pytest.approx(-0.1)
    assert c["never_worse_than_5_percent"]  # judged on the building's mean, the worst run is named


def test_report_of_several_seeds(tmp_path):
    from occdiff.eval.explore.report import case_name

    (tmp_path / "runs").mkdir()
    for w, sd, v, p in (("a", 0, "sensor", 100), ("a", 0, "blocked", 70), ("a", 1, "sensor", 100),
                        ("a", 1, "blocked", 120), ("b", 0, "sensor", 100), ("b", 0, "blocked", 80)):
        (tmp_path / "runs" / f"{case_name(w, sd)}-{v}.json").write_text(json.dumps(_run(case_name(w, sd), v, p)))
    res = write_report(tmp_path, ["a", "b"], ["sensor", "blocked"], settings={}, server={}, command=None,
                       wall_s=1.0, pictures=False, seeds=(0, 1))
    assert res["buildings_complete"] == ["a"] and res["worlds_complete"] == ["a", "a-seed1", "b"]
    text = (tmp_path / "README.md").read_text()
    assert "each the mean of its 2 seeds" in text and "worst single run a-seed1 at -20.0 %" in text
    assert "| b-seed1 | not run | not run |" in text and "seeds 0, 1." in text
    assert "| a | +5.0 % |" in text and "| b | +20.0 % |" in text  # per building, the mean over its seeds


def test_report_states_the_result_first(tmp_path):
    (tmp_path / "runs").mkdir()
    for w, v, p in (("a", "sensor", 100), ("a", "blocked", 70), ("b", "sensor", 100), ("b", "blocked", 80)):
        (tmp_path / "runs" / f"{w}-{v}.json").write_text(json.dumps(_run(w, v, p)))
    res = write_report(tmp_path, ["a", "b", "c"], ["sensor", "blocked"], settings={}, server={"server": "fake"},
                       command="occdiff eval explore", wall_s=1.0, pictures=False)
    assert res["best"]["variant"] == "blocked" and res["worlds_complete"] == ["a", "b"]
    first = (tmp_path / "README.md").read_text().splitlines()[2]
    assert first.startswith("**Result: the best prediction-aware variant, `blocked`") and "25.0 % shorter" in first
    assert "does not meet" in first  # two worlds are not the ten
    assert "PMM belief calls occupied" in (tmp_path / "README.md").read_text()
    write_report(tmp_path, ["a", "b"], ["sensor", "blocked"], settings={"block_agreement": 0.8}, server={},
                 command=None, wall_s=1.0, pictures=False)
    assert "at least 0.8 of the newest cube's samples call occupied" in (tmp_path / "README.md").read_text()
    assert json.loads((tmp_path / "results.json").read_text())["aggregate"]["sensor"]["collisions"] == 0


@pytest.mark.slow
def test_occdiff_explore_and_eval_explore_sensor_only(tmp_path, capsys):
    from occdiff.cli import main

    seed = str(HELDOUT_SEEDS[0])
    assert main(["explore", "--world", seed, "--budget", "6", "--out", str(tmp_path / "one")]) == 0
    out = capsys.readouterr().out
    assert "sensor" in out and "collisions 0" in out
    assert (tmp_path / "one" / f"proc-{seed}-sensor.png").is_file()
    assert main(["eval", "explore", "--worlds", seed, "--variants", "sensor", "--budget", "6", "--server", "none",
                 "--out", str(tmp_path / "cmp")]) == 0
    assert (tmp_path / "cmp" / "runs" / f"{seed}-sensor.json").is_file()
    assert (tmp_path / "cmp" / "coverage_vs_path.png").is_file()
    assert (tmp_path / "cmp" / "trajectories" / f"{seed}.png").is_file()
    assert main(["eval", "explore", "--worlds", seed, "--variants", "sensor", "--budget", "6", "--server", "none",
                 "--seeds", "0,1", "--out", str(tmp_path / "cmp")]) == 0  # seed 0 is kept, seed 1 is run
    one = json.loads((tmp_path / "cmp" / "runs" / f"{seed}-seed1-sensor.json").read_text())
    zero = json.loads((tmp_path / "cmp" / "runs" / f"{seed}-sensor.json").read_text())
    assert (one["seed"], zero["seed"]) == (1, 0) and one["trajectory"] != zero["trajectory"]
    assert json.loads((tmp_path / "cmp" / "results.json").read_text())["seeds"] == [0, 1]
    assert main(["explore", "--world", seed, "--variant", "blocked", "--out", str(tmp_path / "x")]) == 2
    # a bad setting is refused before any run
    assert main(["eval", "explore", "--worlds", seed, "--variants", "sensor", "--server", "none", "--block-agreement",
                 "0", "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad" / "runs" / f"{seed}-sensor.json").exists()


def test_runs_ask_for_the_robots_samples_unless_told():
    import argparse

    from occdiff.client.robot import RobotConfig
    from occdiff.eval.explore.runs import settings_from_args
    from occdiff.eval.explore.serving import add_run_arguments

    parser = argparse.ArgumentParser()
    add_run_arguments(parser)
    default = settings_from_args(parser.parse_args([]))
    robot = RobotConfig()
    assert (default.rc_samples, default.fc_samples) == (robot.rc_samples, robot.fc_samples)
    told = settings_from_args(parser.parse_args(["--samples", "2", "--predict-every", "4"]))
    assert (told.rc_samples, told.fc_samples, told.predict_every) == (2, 2, 4)
    from occdiff.eval.explore.runs import robot_config

    assert robot_config(default, client=True, seed=0).pmm_probability == robot.pmm_probability
    model = settings_from_args(parser.parse_args(["--pmm-probability", "model"]))
    assert robot_config(model, client=True, seed=0).pmm_probability == "model"
