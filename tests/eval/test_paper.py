"""occdiff eval paper: the aggregation on hand-made cubes with known answers, the plan, the OctoMap
round trip, the merge-order guard, and the ``--quick`` run end to end (real in-process server, real
robot loop, real tiny weights) twice: the tables of the rerun must be identical."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
from eval_cubes import corridor_observed, corridor_truth
from test_fid import fake_inception  # noqa: F401  (fixture: a torchscript stand-in for Inception)

from occdiff.eval.baselines import GeoParams
from occdiff.eval.paper.plan import QUICK, PaperPlan
from occdiff.eval.paper.reference import FIG7_PMF, fc_gain_pmm_over_osmm
from occdiff.eval.paper.report import _fastest_near_best, render_readme
from occdiff.eval.paper.runs import METHODS, CubeRecord, _CapturingClient, score_cube, write_world_octomap
from occdiff.eval.paper.tables import (
    calibration_cells,
    fid_cells,
    paired_differences,
    pairwise_iou,
    pmf,
    pmm_vs_osmm,
    table_ii,
    unknown_shares,
)
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import ConfigError


def _record(world: str, kind: str, observed, truth, samples, pmm_cube, request_id="r0") -> CubeRecord:
    preds, scores = score_cube(observed, truth, samples, pmm_cube, geo=GeoParams(), voxel_size=0.1)
    inside = truth != UNKNOWN
    return CubeRecord(world=world, kind=kind, round=0, pose=0, origin=(0, 0, 0), request_id=request_id, seed=0,
                      unknown_fraction=float(np.mean(observed[inside] == UNKNOWN)), observed=observed, truth=truth,
                      samples=np.packbits(samples.reshape(len(samples), -1), axis=1),
                      preds={m: np.packbits(p.reshape(-1)) for m, p in preds.items()}, scores=scores)


@pytest.fixture
def cubes():
    truth = corridor_truth()
    observed = corridor_observed(truth)
    true = truth == OCCUPIED
    samples = np.stack([np.zeros_like(true), true])  # the newest sample is perfect, the first empty
    return truth, observed, true, samples


def test_score_cube_known_answers(cubes):
    truth, observed, true, samples = cubes
    preds, scores = score_cube(observed, truth, samples, truth, geo=GeoParams(), voxel_size=0.1)
    assert set(preds) == set(METHODS)
    seen_occ = int(np.count_nonzero(observed == OCCUPIED))
    # BL: exactly what the sensor saw; everything it claims is right, it misses the rest
    assert scores["bl"]["whole"] == {"tp": seen_occ, "fp": 0, "fn": int(true.sum()) - seen_occ}
    assert scores["bl"]["unobserved"]["tp"] == 0
    # OSMM keeps the newest sample, which is perfect here; PMM was handed the true cube
    for m in ("osmm", "pmm"):
        assert scores[m]["whole"]["fp"] == 0 and scores[m]["whole"]["fn"] == 0
        assert scores[m]["chamfer_m"] == 0.0
    # OSMM with the samples the other way round is the sensor cube: the empty sample adds nothing
    p2, _ = score_cube(observed, truth, samples[::-1], truth, geo=GeoParams(), voxel_size=0.1)
    assert np.array_equal(p2["osmm"], observed == OCCUPIED)
    # GEO never drops an observation
    assert np.all(preds["geo"][observed == OCCUPIED])
    # PMM's history: a wrong voxel in the merged map that the newest sample does not have, one on observed free space
    pmm_cube = truth.copy()
    free_seen = np.argwhere((observed == FREE) & (truth == FREE))[0]
    free_unseen = np.argwhere((observed == UNKNOWN) & (truth == FREE))[0]
    pmm_cube[tuple(free_seen)] = OCCUPIED
    pmm_cube[tuple(free_unseen)] = OCCUPIED
    _, s3 = score_cube(observed, truth, samples, pmm_cube, geo=GeoParams(), voxel_size=0.1)
    assert s3["pmm"]["whole"]["fp"] == 2 and s3["pmm"]["fp_not_in_newest"] == 2
    assert s3["pmm"]["occupied_on_observed_free"] == 1 and s3["osmm"]["occupied_on_observed_free"] == 0


def test_table_ii_pooled_cells_and_kernel_distance(cubes):
    truth, observed, true, samples = cubes
    recs = [_record("env2", "rc", observed, truth, samples, truth, f"r{i}") for i in range(2)]
    recs.append(_record("env1", "fc", observed, truth, samples[::-1], truth, "r9"))
    t = table_ii(recs, ["env1", "env2"], seed=0)
    assert set(t) == {"env1", "env2", "all"} and set(t["env2"]) == {"rc"} and set(t["env1"]) == {"fc"}
    rc = t["env2"]["rc"]
    assert rc["osmm"]["n"] == 2 and rc["osmm"]["iou"] == 1.0 and rc["osmm"]["iou_unobserved"] == 1.0
    assert rc["osmm"]["kd_x1000"] == pytest.approx(0.0, abs=1e-9)  # two identical perfect cubes: MMD exactly 0
    assert rc["bl"]["kd_x1000"] > 0.0 and rc["bl"]["precision"] == 1.0
    seen, total = int(np.count_nonzero(observed == OCCUPIED)), int(true.sum())
    assert rc["bl"]["iou"] == pytest.approx(seen / total)
    assert rc["bl"]["tp"] == 2 * seen  # pooled: counts of both cubes
    assert t["env1"]["fc"]["osmm"]["iou"] == pytest.approx(seen / total)  # one cube: KD undefined
    assert t["env1"]["fc"]["osmm"]["kd_x1000"] is None
    assert t["all"]["rc"]["pmm"]["iou"] == 1.0


@pytest.mark.slow
def test_fid_cells_skip_and_torchscript_path(cubes, fake_inception):  # noqa: F811
    truth, observed, _, samples = cubes
    recs = [_record("env2", "rc", observed, truth, samples, truth, f"r{i}") for i in range(2)]
    assert "--inception PATH" in fid_cells(recs, ["env2"], None)["skipped"]
    f = fid_cells(recs, ["env2"], str(fake_inception))
    cell = f["env2"]["rc"]
    assert cell["osmm"]["n_images_pred"] == cell["osmm"]["n_images_true"] == 2 * truth.shape[0]
    assert cell["osmm"]["fid"] == pytest.approx(0.0, abs=1e-6)  # the perfect merge's images are the truth's
    assert cell["bl"]["fid"] > 1e-3 and f["all"]["rc"]["bl"]["fid"] == pytest.approx(cell["bl"]["fid"])


def test_paired_differences_bootstrap(cubes):
    truth, observed, true, samples = cubes
    # OSMM gets the empty newest sample (= BL), PMM the true cube: PMM wins on every cube
    recs = [_record("env2", "fc", observed, truth, samples[::-1], truth, f"r{i}") for i in range(4)]
    p = paired_differences(recs, ["env2"], seed=0)["all"]["fc"]
    seen, total = int(np.count_nonzero(observed == OCCUPIED)), int(true.sum())
    assert p["whole"]["mean"] == pytest.approx(1.0 - seen / total)
    assert p["whole"]["ci95"][0] == pytest.approx(p["whole"]["mean"])  # identical cubes: no spread
    assert (p["whole"]["wins"], p["whole"]["losses"], p["whole"]["ties"]) == (4, 0, 0)
    assert p["unobserved"]["mean"] == pytest.approx(1.0)
    same = paired_differences([_record("env2", "rc", observed, truth, samples, samples[-1].astype(np.uint8) * 2,
                                       "s")], ["env2"])["env2"]["rc"]["whole"]
    assert same["mean"] == 0.0 and same["ties"] == 1


def test_pmm_vs_osmm_sign_conventions():
    cell = {m: {} for m in METHODS}
    cell["osmm"] = {"iou": 0.5, "precision": 0.5, "recall": 0.5, "f1": 0.5, "iou_unobserved": 0.2,
                    "f1_unobserved": 0.3, "chamfer_m": 0.4, "kd_x1000": 10.0}
    cell["pmm"] = {"iou": 0.6, "precision": 0.4, "recall": 0.5, "f1": 0.55, "iou_unobserved": 0.3,
                   "f1_unobserved": 0.3, "chamfer_m": 0.3, "kd_x1000": 2.5}
    fid = {"env1": {"fc": {"osmm": {"fid": 104.2, "kid_x1000": 66.3}, "pmm": {"fid": 30.1, "kid_x1000": 10.3}}}}
    g = pmm_vs_osmm({"env1": {"fc": cell}}, fid)["env1"]["fc"]
    assert g["iou"]["gain"] == pytest.approx(0.2) and g["iou"]["pmm_better"] is True
    assert g["precision"]["gain"] == pytest.approx(-0.2) and g["precision"]["pmm_better"] is False
    assert g["recall"]["gain"] == 0.0 and g["recall"]["pmm_better"] is False
    assert g["chamfer_m"]["gain"] == pytest.approx(0.25) and g["chamfer_m"]["pmm_better"] is True  # lower is better
    assert g["kd_x1000"]["gain"] == pytest.approx(0.75)
    assert g["fid"]["gain"] == pytest.approx(fc_gain_pmm_over_osmm()["env1"]["fid"])


def test_paper_reference_gain_is_the_briefs_71_percent():
    g = fc_gain_pmm_over_osmm()
    assert round(g["env1"]["fid"], 3) == 0.711 and round(g["env2"]["fid"], 3) == 0.741
    for kind in ("rc", "fc"):
        ref = FIG7_PMF[kind]
        assert len(ref["edges"]) == len(ref["probability"]) + 1
        assert math.isclose(sum(ref["probability"]), 1.0, abs_tol=1e-5)


def test_pairwise_iou_and_pmf_known_answers():
    truth = corridor_truth()
    observed = np.full(truth.shape, UNKNOWN, dtype=np.uint8)
    a = np.zeros(truth.shape, dtype=bool)
    b = np.zeros(truth.shape, dtype=bool)
    a[5, 0:10, 0:10] = True  # 100 voxels
    b[5, 5:15, 0:10] = True  # 100 voxels, 50 shared: IoU 50 / 150
    recs = [_record("env2", "fc", observed, truth, np.stack([a, a]), truth, "x"),
            _record("env2", "fc", observed, truth, np.stack([b, a]), truth, "y")]
    p = pairwise_iou(recs, "env2", "fc")
    assert p["across"] == [pytest.approx(1 / 3)]
    assert sorted(p["within"]) == [pytest.approx(1 / 3), 1.0]
    assert pairwise_iou(recs, "env2", "rc") == {"across": [], "within": []}
    assert pmf([0.1, 0.1, 0.5], [0.0, 0.25, 0.5, 0.75, 1.0]) == pytest.approx([2 / 3, 0.0, 1 / 3, 0.0])
    assert pmf([], [0.0, 0.5, 1.0]) == [0.0, 0.0]


def test_unknown_shares(cubes):
    truth, observed, _, samples = cubes
    full = truth.copy()
    recs = [_record("env2", "rc", full, truth, samples, truth, "a"), _record("env2", "fc", observed, truth, samples,
                                                                            truth, "b")]
    u = unknown_shares(recs, ["env2"])
    assert u["env2"]["rc"]["mean"] == 0.0
    assert u["env2"]["fc"]["mean"] == pytest.approx(float(np.mean(observed == UNKNOWN)))
    assert u["all"]["rc"]["n"] == 1


def test_calibration_cells_known_answers(cubes):
    truth, observed, true, samples = cubes
    recs = [_record("env2", "fc", observed, truth, samples, truth, "a")]
    cal = calibration_cells(recs, ["env2"])
    region = (observed == UNKNOWN) & (truth != UNKNOWN)
    occ = true[region]
    # one empty and one perfect sample: occupied voxels are forecast at 0.5 (bin 5, all occupied), free ones at
    # 0 (bin 0, none occupied)
    c = cal["env2"]["fc"]
    assert c["cubes"] == 1 and c["samples"]["voxels"] == int(region.sum())
    assert c["samples"]["brier"] == pytest.approx(0.25 * occ.mean())
    assert c["samples"]["ece"] == pytest.approx(0.5 * occ.mean())
    assert c["samples"]["bins"][5]["voxels"] == int(occ.sum()) and c["samples"]["bins"][5]["freq"] == 1.0
    assert c["samples"]["bins"][0]["voxels"] == int((~occ).sum()) and c["samples"]["bins"][0]["freq"] == 0.0
    geo = recs[0].pred("geo")[region]
    assert c["geometric"]["brier"] == pytest.approx(float(np.mean(geo != occ)))
    assert cal["env2"]["rc"]["cubes"] == 0 and cal["env2"]["rc"]["samples"]["ece"] is None
    assert cal["all"]["fc"] == c


def test_plan_validation():
    with pytest.raises(ConfigError):
        PaperPlan(**{**QUICK.to_dict(), "worlds": ("env3",), "max_poses": {"env3": 4}})
    with pytest.raises(ConfigError):
        PaperPlan(**{**QUICK.to_dict(), "pmf_world": "env1"})
    with pytest.raises(ConfigError):
        PaperPlan(**{**QUICK.to_dict(), "max_poses": {"env2": 1, "file": 3}})


def test_fastest_setting_within_tolerance():
    rows = [{"sampler": "ddpm", "steps": 30, "seconds_per_sample": 3.0, "all": {"f1_unobserved": 0.50}},
            {"sampler": "ddim", "steps": 10, "seconds_per_sample": 1.0, "all": {"f1_unobserved": 0.495}},
            {"sampler": "ddim", "steps": 5, "seconds_per_sample": 0.5, "all": {"f1_unobserved": 0.40}}]
    ref, pick = _fastest_near_best(rows)
    assert ref["steps"] == 30 and (pick["sampler"], pick["steps"]) == ("ddim", 10)


def test_world_octomap_roundtrip(tmp_path):
    pytest.importorskip("pyoctomap")
    from occdiff.sim.loaders import read_octomap
    from occdiff.sim.world import World

    ijk = np.array([[0, 0, 0], [3, 4, 5], [-7, 2, 1], [10, -3, 0]])
    w = World.from_voxels("tiny", ijk)
    path = write_world_octomap(w, tmp_path / "tiny.bt")
    got = read_octomap(path)
    assert sorted(map(tuple, got)) == sorted(map(tuple, ijk))


def test_capturing_client_hands_results_over_in_submission_order():
    class Inner:
        def __init__(self):
            self.ready = []

        def submit(self, request, **kw):
            return None

        def poll(self, max_results=None):
            out, self.ready = self.ready, []
            return out

    inner = Inner()
    c = _CapturingClient(inner)
    for rid in ("a", "b", "c"):
        c.submit(SimpleNamespace(request_id=rid))
    inner.ready = [SimpleNamespace(request_id="c"), SimpleNamespace(request_id="b")]
    assert c.poll() == []  # "a" is not back: nothing may be merged before it
    inner.ready = [SimpleNamespace(request_id="a")]
    assert [r.request_id for r in c.poll()] == ["a", "b", "c"]
    assert list(c.results) == ["a", "b", "c"]


# ------------------------------------------------------------------------------------------ end to end

@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    import torch

    from occdiff.model.unet import build_unet, make_card, save_model

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "tiny"
    save_model(path, build_unet("tiny", model_type="conditioned"),
               make_card("tiny-paper-test", "tiny", model_type="conditioned", prediction_type="sample",
                         default_steps=1))
    return path


@pytest.mark.slow
@pytest.mark.integration
def test_quick_report_end_to_end_and_rerun_gives_the_same_tables(tiny_model, tmp_path):
    from occdiff.cli import main
    from occdiff.eval.paper.command import run_paper

    out1, out2 = tmp_path / "a", tmp_path / "b"
    assert main(["eval", "paper", "--model", str(tiny_model), "--out", str(out1), "--quick", "--no-progress"]) == 0
    files = {"README.md", "results.json", "tables.json", "fig6_examples.png", "fig7_pairwise_iou.png",
             "map_metrics.png", "steps.png", "table_ii.png", "unknown_share.png", "reliability.png"}
    assert files <= {p.name for p in out1.iterdir()}
    res = json.loads((out1 / "results.json").read_text())
    readme = (out1 / "README.md").read_text()
    for heading in ("## Verdict: does PMM beat OSMM at the frontiers?", "## Table I", "## Table II",
                    "## Fig. 7", "## Calibration of the samples", "## Map metrics over the run", "## Quality against step count",
                    "## Where we differ from the paper"):
        assert heading in readme
    assert "FID/KID skipped" in readme  # no --inception: said plainly
    assert readme == render_readme(res)
    # every world of the plan ran through the real server and predicted RC and FC cubes, none failed
    assert [w["kind"] for w in res["worlds"]] == list(QUICK.worlds)
    for w in res["worlds"]:
        assert w["cubes"]["rc"] >= 1 and w["cubes"]["fc"] >= 1 and w["failed"] == {}
        assert w["osmm_layer_checks"] >= 1 and w["osmm_layer_mismatches"] == 0
    assert res["worlds"][1]["info"]["roundtrip_exact"] is True  # the OctoMap file held the whole map
    fc = res["table_ii"]["all"]["fc"]
    assert set(fc) == set(METHODS) and 0.0 <= fc["pmm"]["iou"] <= 1.0
    assert res["pmm_vs_osmm"]["all"]["fc"]["iou"]["gain"] is not None
    for kind in ("rc", "fc"):
        cal = res["calibration"]["all"][kind]
        assert cal["cubes"] >= 1 and 0.0 <= cal["samples"]["ece"] <= 1.0 and 0.0 <= cal["geometric"]["brier"] <= 1.0
    rows = res["table_i"]["rows"]
    assert rows[0]["params"] > 0 and rows[0]["inference_s"] > 0 and rows[0]["end_to_end"]["total_s"] > 0
    assert rows[0]["end_to_end_default"]["steps"] == 1 and rows[0]["default_steps_inference_s"] > 0
    assert res["table_i"]["wire"]["msgpack_bytes"] < res["table_i"]["wire"]["prototype_style_bytes"]
    assert {r["sampler"] for r in res["sweep"]["rows"]} == set(QUICK.sweep_samplers)
    # a rerun (in-process this time) gives the same tables
    run_paper(tiny_model, out2, quick=True, progress=False)
    assert json.loads((out2 / "tables.json").read_text()) == json.loads((out1 / "tables.json").read_text())
