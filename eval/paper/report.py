"""``README.md`` of the paper report: every table beside the paper's numbers, the figures, the verdict
on PMM vs OSMM, and a discussion of the differences, all written from the results of one run.

Every sentence that states a number takes it from ``results`` (the dict :func:`occdiff.eval.paper.command.run_paper`
writes to ``results.json``); the fixed paragraphs explain the set-up and the known causes of the
differences, and say so where they are a reading rather than a measurement.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from occdiff.eval.paper.reference import (
    PAPER_GPU,
    PROTOTYPE_TRANSPORT,
    TABLE_I,
    TABLE_II,
    UNKNOWN_SHARE,
    fc_gain_pmm_over_osmm,
)

__all__ = ["PRACTICAL_IOU", "render_readme", "write_readme"]

PRACTICAL_IOU = 0.01  # a per-cube IoU difference below this is called negligible in the verdict
METHOD_ROWS = (("bl", "BL"), ("geo", "GEO"), ("osmm", "SS-{k}-OSMM"), ("pmm", "SS-{k}-PMM"))
WORLD_TITLES = {"env1": "env1 (long hallway, classroom cut-outs, one right turn)",
                "env2": "env2 (square of four hallways)",
                "heldout": "held-out procedural building", "file": "held-out building loaded from an OctoMap .bt file",
                "all": "all worlds pooled"}


def _f(v: Any, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return f"{v:,}"
    return f"{v:.{digits}f}"


def _s(v: float | None) -> str:
    """Seconds, with a unit that keeps 3 significant figures readable."""
    if v is None:
        return "–"
    if v < 1e-3:
        return f"{v * 1e6:.0f} µs"
    if v < 1.0:
        return f"{v * 1e3:.1f} ms"
    return f"{v:.2f} s"


def _pct(v: float | None, signed: bool = True) -> str:
    if v is None:
        return "–"
    return f"{v * 100:+.1f}%" if signed else f"{v * 100:.1f}%"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out + [""]


# ------------------------------------------------------------------------------------------ sections

def _header(r: dict[str, Any]) -> list[str]:
    m, plan = r["model"], r["plan"]
    mach = r["machine"]
    lines = [
        "# occdiff against the paper: Table I, Table II, Fig. 6, Fig. 7",
        "",
        "Every number below was produced by one command from the committed model with its seed; "
        "`tables.json` holds the deterministic part (everything but timings), which a rerun reproduces exactly, "
        "`results.json` every number including timings.",
        "",
        f"- command: `{r.get('command') or 'occdiff eval paper'}`",
        f"- model: `{m['model_id']}` (preset `{m['preset']}`, {m['model_type']}, {m['prediction_type']} prediction), "
        f"weights sha256 `{m['weights_sha256'][:16]}…`; runs use {m['run_steps']} {m['run_sampler'].upper()} step(s)"
        + (" (the model card's default)" if plan.get("steps") is None else ""),
        f"- plan: `{plan['name']}`, seed {r['seed']}, torch deterministic, {r['threads']} CPU thread(s)",
        f"- machine: {mach.get('cpu')}, {mach.get('cpu_count')} cores, {mach.get('platform')}, torch {mach.get('torch')}, "
        f"no GPU (the GPU column of Table I is the paper's only)",
        f"- wall time: {r['wall_s']['total_s']:.0f} s in all ({_wall_parts(r['wall_s'])})",
        "",
    ]
    return lines


def _wall_parts(w: dict[str, float]) -> str:
    return ", ".join(f"{k.removesuffix('_s').replace('_', ' ')} {v:.0f} s" for k, v in w.items() if k != "total_s")


def _verdict(r: dict[str, Any]) -> list[str]:
    g = r["pmm_vs_osmm"]
    paper = fc_gain_pmm_over_osmm()
    lines = ["## Verdict: does PMM beat OSMM at the frontiers?", ""]
    allfc = g.get("all", {}).get("fc")
    if allfc is None:
        return lines + ["No frontier-centric cube was predicted in this run, so there is no verdict.", ""]
    better = [m for m, v in allfc.items() if v["pmm_better"]]
    worse = [m for m, v in allfc.items() if v["pmm_better"] is False]
    iou = allfc["iou"]
    pd = r["paired"]["all"]["fc"]["whole"]
    lo, hi = pd["ci95"]
    small = abs(pd["mean"]) < PRACTICAL_IOU
    if lo > 0:
        answer = "Only marginally: PMM is ahead, by a practically negligible amount" if small else "Yes"
    elif hi < 0:
        answer = "No: the two are practically equal, OSMM marginally ahead" if small else "No: OSMM is better"
    else:
        answer = "No: no significant difference"
    lines += [
        f"**{answer}.** Per FC cube (the same cube and the same samples merged both ways), PMM's whole-cube IoU minus "
        f"OSMM's is {pd['mean']:+.4f} on average over {pd['n']} cubes, bootstrap 95% interval [{lo:+.4f}, {hi:+.4f}]; "
        f"PMM is better on {pd['wins']} cubes, worse on {pd['losses']}, equal on {pd['ties']} (differences under "
        f"{PRACTICAL_IOU} IoU count as practically negligible here). Pooled over the cubes:",
        "",
    ]
    lines += [
        "Over the frontier-centric (FC) cubes of all worlds, PMM against OSMM: whole-cube IoU "
        f"{_f(iou['pmm'])} vs {_f(iou['osmm'])} ({_pct(iou['gain'])}), F1 {_f(allfc['f1']['pmm'])} vs "
        f"{_f(allfc['f1']['osmm'])} ({_pct(allfc['f1']['gain'])}), IoU of the unobserved part "
        f"{_f(allfc['iou_unobserved']['pmm'])} vs {_f(allfc['iou_unobserved']['osmm'])} "
        f"({_pct(allfc['iou_unobserved']['gain'])}), Chamfer distance {_f(allfc['chamfer_m']['pmm'])} m vs "
        f"{_f(allfc['chamfer_m']['osmm'])} m ({_pct(allfc['chamfer_m']['gain'])} reduction), kernel distance x1000 "
        f"{_f(allfc['kd_x1000']['pmm'], 2)} vs {_f(allfc['kd_x1000']['osmm'], 2)} "
        f"({_pct(allfc['kd_x1000']['gain'])} reduction).",
        f"PMM is better on {len(better)} of {len(allfc)} metrics ({', '.join(better) or 'none'})"
        + (f" and worse on {', '.join(worse)}." if worse else "."),
        "",
        f"The paper's FC gain of PMM over OSMM is a {paper['env1']['fid']:.0%} FID reduction in env1 "
        f"({paper['env2']['fid']:.0%} in env2; KID: {paper['env1']['kid_x1000']:.0%} / {paper['env2']['kid_x1000']:.0%}). "
        "Per world, PMM's gain over OSMM here:",
        "",
    ]
    metrics: tuple[str, ...] = ("iou", "f1", "precision", "recall", "iou_unobserved", "chamfer_m", "kd_x1000")
    if "fid" in allfc:
        metrics += ("fid", "kid_x1000")
    rows = []
    for w, kinds in g.items():
        for kind in ("rc", "fc"):
            if kind not in kinds:
                continue
            p = r["paired"][w][kind]["whole"]
            rows.append([w, kind.upper()] + [_pct(kinds[kind][m]["gain"]) for m in metrics]
                        + [f"{p['mean']:+.4f} [{p['ci95'][0]:+.4f}, {p['ci95'][1]:+.4f}]", f"{p['wins']} / {p['losses']}"])
    lines += _table(["world", "cubes"] + [m.replace("_x1000", " x1000").replace("_m", "") for m in metrics]
                    + ["per-cube IoU diff. [95% CI]", "wins / losses"], rows)
    lines += ["Gains are relative: the increase of IoU / F1 / precision / recall, the reduction of Chamfer, "
              "kernel distance (and FID / KID), each of PMM over OSMM; positive = PMM better.", ""]
    return lines


def _table_i(r: dict[str, Any]) -> list[str]:
    t = r["table_i"]
    lines = ["## Table I: inference time and model size", "",
             f"30-step ('full') inference and end to end, batch 1. Paper: {PAPER_GPU}. Here: this CPU, "
             f"{t['threads']} thread(s); the `paper` preset row runs random-init weights (timing only, as the "
             "brief allows); the model row is the committed model. End to end = cube cut on the client + transport "
             "to a real server on loopback (Zenoh) + its queue + inference + decoding + PMM merge.", ""]
    head = ["", "trainable params", "diffusion step", "full inference (steps)", "per sample, batched",
            "end to end", "weights"]
    rows = []
    for name, p in TABLE_I.items():
        rows.append([f"paper: {name}, GPU", _f(p["params"]), _s(p["step_s"]), _s(p["inference_s"]) + " (30)", "–",
                     _s(p["end_to_end_s"]), "trained"])
    for row in t["rows"]:
        e2e = row.get("end_to_end", {})
        batched = (f"{_s(row['per_sample_batch_s'])} (batch {row['batch']})" if row.get("per_sample_batch_s") else "–")
        rows.append([f"occdiff: `{row['preset']}` preset ({row['model_type']}), CPU", _f(row["params"]),
                     _s(row["step_s"]), f"{_s(row['inference_s'])} ({row['steps']})", batched,
                     _s(e2e.get("total_s")), row["weights"]])
    lines += _table(head, rows)
    lines += ["End-to-end breakdown (medians):", ""]
    brow = []
    for row in t["rows"]:
        for key, steps in (("end_to_end", row["steps"]), ("end_to_end_default", None)):
            e = row.get(key)
            if not e:
                continue
            brow.append([f"`{row['preset']}`, {e.get('steps', steps)} steps", _s(e.get("cut_s")), _s(e.get("transport_s")),
                         _s(e.get("queued_s")), _s(e.get("compute_s")), _s(e.get("merge_s")), _s(e.get("total_s")),
                         ", ".join(e.get("transports", [])), str(e.get("requests", "–"))])
    lines += _table(["row", "cut", "transport + decode", "queue", "inference", "merge", "total", "transport", "requests"],
                    brow)
    w = t["wire"]
    p = PROTOTYPE_TRANSPORT
    lines += ["Transport cost of one request (the cube above, 23 x 64 x 64):", ""]
    lines += _table(["", "encode", "bytes", "decode"], [
        ["prototype (Flask, numpy `array2string` in JSON), docs/architecture.md", _s(p["prototype_json_encode_s"]),
         _f(p["prototype_json_bytes"]), "–"],
        ["prototype style re-created here (`array2string` of the cube in JSON)", _s(w["prototype_style_encode_s"]),
         _f(w["prototype_style_bytes"]), "–"],
        ["occdiff msgpack, two packed bit-planes, here", _s(w["msgpack_encode_s"]), _f(w["msgpack_bytes"]),
         _s(w["msgpack_decode_s"])],
    ])
    model_rows = [x for x in t["rows"] if x["preset"] != "paper"]
    paper_rows = [x for x in t["rows"] if x["preset"] == "paper"]
    if paper_rows and paper_rows[0].get("step_s"):
        ratio = paper_rows[0]["step_s"] / TABLE_I["unconditional (the paper's model)"]["step_s"]
        lines += [f"The paper's network (`paper` preset, {_f(paper_rows[0]['params'])} parameters at 23 height layers; "
                  f"101,144,845 at the paper's 13) takes {_s(paper_rows[0]['step_s'])} per step on this CPU, "
                  f"{ratio:.0f}x the paper's GPU: a full 30-step inference is {_s(paper_rows[0]['inference_s'])} "
                  "here, which is why the committed model is the small `cpu` preset.", ""]
    if model_rows:
        mr = model_rows[0]
        lines += [f"The committed model ({_f(mr['params'])} parameters) runs a step in {_s(mr['step_s'])} and "
                  f"{mr['steps']} steps in {_s(mr['inference_s'])} at batch 1"
                  + (f", {_s(mr.get('per_sample_batch_s'))} per sample in a batch of {mr.get('batch')}"
                     if mr.get("per_sample_batch_s") else "")
                  + (f"; at its card's default of {mr['default_steps']} steps one inference takes "
                     f"{_s(mr['default_steps_inference_s'])}" if mr.get("default_steps_inference_s") else "") + ".", ""]
    return lines


def _table_ii(r: dict[str, Any]) -> list[str]:
    t, fid = r["table_ii"], r["fid"]
    lines = ["## Table II: generative occupancy evaluation", "",
             "Local cubes (6.4 m x 6.4 m x 2.3 m, 0.1 m voxels) against ground truth, scored when each prediction "
             "came back. BL = the sensor-only cube; GEO = the geometric completion baseline "
             "(`occdiff.eval.baselines`, tuned on data/v1 train+val, no learning); SS-OSMM = the sensor cube plus "
             "the newest sample in its unknown voxels (one-shot merge); SS-PMM = the running PMM map's merged view of "
             "the cube (Eq. 2 over every sample of this and earlier overlapping predictions). IoU, precision, "
             "recall and F1 of occupied voxels pooled over the cubes; \"unobs.\" = the same on the voxels the sensor had "
             "not observed; Chamfer = mean symmetric Chamfer distance per cube (m); KD = KID-style kernel distance "
             "x 1000 between the set of evaluated cubes and the set of true cubes (cubic-kernel MMD on pooled "
             "occupancy features; an unbiased estimate, so about 0, possibly slightly negative, when the sets match). "
             "Up arrows: higher is better.", ""]
    if "skipped" in fid:
        lines += [f"FID / KID (clean-fid, Inception) were not computed: {fid['skipped']}", ""]
    else:
        lines += ["FID / KID computed with clean-fid's Inception-v3 over per-height-slice images (the paper's metrics).", ""]
    for w, kinds in t.items():
        lines += [f"### {WORLD_TITLES.get(w, w)}", ""]
        head = ["method", "cubes", "IoU ↑", "precision ↑", "recall ↑", "F1 ↑", "IoU unobs. ↑", "F1 unobs. ↑",
                "Chamfer ↓", "KD x1000 ↓"]
        has_fid = "skipped" not in fid and w in fid
        if has_fid:
            head += ["FID ↓", "KID x1000 ↓"]
        if w in TABLE_II:
            head += ["paper FID", "paper KID x1000"]
        rows = []
        for kind in ("rc", "fc"):
            if kind not in kinds:
                continue
            for m, label in METHOD_ROWS:
                c = kinds[kind][m]
                name = label.format(k=kind.upper()) if "{k}" in label else f"{label}-{kind.upper()}"
                row = [name, str(c["n"]), _f(c["iou"]), _f(c["precision"]), _f(c["recall"]), _f(c["f1"]),
                       _f(c["iou_unobserved"]), _f(c["f1_unobserved"]), _f(c["chamfer_m"]), _f(c["kd_x1000"], 2)]
                if has_fid:
                    fc = fid[w].get(kind, {}).get(m, {})
                    row += [_f(fc.get("fid"), 1), _f(fc.get("kid_x1000"), 1)]
                if w in TABLE_II:
                    ref = TABLE_II[w].get(name)
                    row += [_f(ref["fid"], 1), _f(ref["kid_x1000"], 1)] if ref else ["(no GEO in the paper)", ""]
                rows.append(row)
        lines += _table(head, rows)
    lines += ["![Table II as bars](table_ii.png)", ""]
    return lines


def _unknown(r: dict[str, Any]) -> list[str]:
    u = r["unknown_share"]
    lines = ["## Share of unknown voxels, RC vs FC", "",
             f"The paper (env2): {UNKNOWN_SHARE['rc']:.2%} of an RC cube's voxels are unknown, {UNKNOWN_SHARE['fc']:.2%} "
             "of an FC cube's. Here (mean share of in-world voxels never observed when the cube was sent):", ""]
    rows = [[w, _pct(k.get("rc", {}).get("mean"), False), str(k.get("rc", {}).get("n", 0)),
             _pct(k.get("fc", {}).get("mean"), False), str(k.get("fc", {}).get("n", 0))] for w, k in u.items()]
    lines += _table(["world", "RC unknown", "RC cubes", "FC unknown", "FC cubes"], rows)
    lines += ["![unknown share](unknown_share.png)", ""]
    return lines


def _fig7(r: dict[str, Any]) -> list[str]:
    f = r["fig7"]
    lines = [f"## Fig. 7: pairwise IoU between predictions ({f['world']})", "",
             "Top row as in the paper: each prediction (its first sample, occupied voxels of the whole cube) against "
             "every other prediction of the run; the paper's bars (its env 2) drawn as black steps. Bottom row: the "
             "samples of one request against each other on that cube's unobserved voxels, the spread PMM averages "
             "over.", ""]
    rows = []
    for kind in ("rc", "fc"):
        a, wv = f[kind]["across"], f[kind]["within"]
        rows.append([kind.upper(), _f(f[kind]["paper_mean"]), _f(a["mean"]), _f(a["median"]), str(a["n_pairs"]),
                     _f(wv["mean"]), str(wv["n_pairs"])])
    lines += _table(["cubes", "paper mean IoU", "across: mean", "across: median", "pairs", "within: mean", "pairs"],
                    rows)
    rc, fc = f["rc"]["across"]["mean"], f["fc"]["across"]["mean"]
    if rc is not None and fc is not None:
        same = "as in the paper" if rc > fc else "unlike the paper"
        lines += [f"RC predictions are {'more' if rc > fc else 'less'} alike than FC ones ({_f(rc)} vs {_f(fc)} mean "
                  f"IoU across the run), {same} (paper, from its bars: about {_f(f['rc']['paper_mean'], 2)} vs "
                  f"{_f(f['fc']['paper_mean'], 2)})."]
        wrc, wfc = f["rc"]["within"]["mean"], f["fc"]["within"]["mean"]
        if wrc is not None and wfc is not None:
            lines += [f"Within one request, samples agree on {_f(wrc)} (RC) vs {_f(wfc)} (FC) of their unobserved "
                      "occupied voxels (IoU): " + (("FC samples spread more" + (" (slightly)" if wrc - wfc < 0.05 else "")
                                                    + ", the paper's explanation for PMM's larger FC gain.")
                                                   if wfc < wrc else "FC samples do not spread more here.")]
        lines += [""]
    lines += ["![Fig. 7](fig7_pairwise_iou.png)", ""]
    return lines


def _calibration(r: dict[str, Any]) -> list[str]:
    cal = r.get("calibration")
    if not cal:
        return []
    lines = ["## Calibration of the samples", "",
             "On the unobserved in-world voxels of each cube, the share of a request's samples that predict a voxel "
             "occupied, read as a probability: expected calibration error over 10 bins (ECE) and Brier score, beside "
             "the Brier score of the geometric completion (a 0/1 forecast) on the same voxels. Lower is better.", ""]
    rows = []
    for w, cells in cal.items():
        for kind in ("rc", "fc"):
            c = cells[kind]
            if not c["cubes"]:
                continue
            rows.append([w, kind.upper(), str(c["cubes"]), _f(c["samples"]["ece"]), _f(c["samples"]["brier"]),
                         _f(c["geometric"]["brier"])])
    lines += _table(["world", "cubes", "n", "samples: ECE", "samples: Brier", "geometric: Brier"], rows)
    if "reliability" in r.get("figures", {}):
        lines += ["![reliability](reliability.png)", ""]
    return lines


def _map_metrics(r: dict[str, Any]) -> list[str]:
    lines = ["## Map metrics over the run", "",
             "The online loop's own evaluation (`occdiff.client.robot.RobotLoop.evaluate`) after every round: IoU, "
             "precision and recall of occupied voxels of the sensor-only map (BL), the OSMM map and the PMM map against "
             "ground truth, in the explored region (the union of the RC cubes of every pose) and the frontier region "
             "(the union of the FC cubes asked for). OSMM's map holds, in never-observed voxels, the newest prediction "
             "of each place (a newer cube replaces an older one where they overlap; elsewhere earlier predictions "
             "stay); PMM's holds every prediction ever merged that later scans have not overruled, so at the end of a "
             "run it is better than BL where those predictions are right more often than not and worse where they "
             "are not. The paper's Table II scores each cube when its prediction arrives (Table II above); this is "
             "the whole map's view.", ""]
    rows = []
    for w, hist in r["map_metrics"].items():
        if not hist:
            continue
        last = hist[-1]
        for region in ("explored", "frontier"):
            if region not in last:
                continue
            rows.append([w, region, str(last["pose"])] + [_f(last[region].get(m, {}).get("iou")) for m in ("bl", "osmm", "pmm")]
                        + [_f(last[region].get(m, {}).get("precision")) for m in ("bl", "osmm", "pmm")]
                        + [_f(last[region].get(m, {}).get("recall")) for m in ("bl", "osmm", "pmm")])
    lines += ["At the end of each run:", ""]
    lines += _table(["world", "region", "pose", "IoU BL", "IoU OSMM", "IoU PMM", "prec. BL", "prec. OSMM",
                     "prec. PMM", "rec. BL", "rec. OSMM", "rec. PMM"], rows)
    lines += ["![map metrics over the run](map_metrics.png)", ""]
    return lines


def _steps(r: dict[str, Any]) -> list[str]:
    sw = r["sweep"]
    lines = ["## Quality against step count: DDPM, DDIM, DPM-Solver++", "",
             f"One sample per cube for {sw['cubes'].get('rc', 0)} RC and {sw['cubes'].get('fc', 0)} FC cubes of the runs, "
             "the same seed per cube across the grid; pooled IoU of occupied voxels (whole cube and unobserved part) "
             "and seconds per sample in one batch on this CPU.", ""]
    rows = []
    for row in sorted(sw["rows"], key=lambda x: (x["sampler"], x["steps"])):
        a = row.get("all", {})
        rows.append([row["sampler"], str(row["steps"]), _f(row.get("rc", {}).get("iou_unobserved")),
                     _f(row.get("fc", {}).get("iou_unobserved")), _f(a.get("iou")), _f(a.get("f1_unobserved")),
                     _s(row["seconds_per_sample"])])
    lines += _table(["sampler", "steps", "RC IoU unobs.", "FC IoU unobs.", "IoU whole (all)", "F1 unobs. (all)",
                     "s / sample"], rows)
    best = _fastest_near_best(sw["rows"])
    if best is not None:
        ref, pick = best
        what = "the paper's setting, " if (ref["sampler"], ref["steps"]) == ("ddpm", 30) else ""
        lines += [f"Reference: {what}{ref['sampler'].upper()} {ref['steps']} steps (unobserved-part F1 "
                  f"{_f(ref['all']['f1_unobserved'])}, {_s(ref['seconds_per_sample'])} per sample). The cheapest "
                  f"setting within 0.01 F1 of it: **{pick['sampler']} {pick['steps']} steps** (F1 "
                  f"{_f(pick['all']['f1_unobserved'])}, {_s(pick['seconds_per_sample'])} per sample, "
                  f"{ref['steps'] / pick['steps']:.1f}x fewer steps). With this few cubes, differences under a few "
                  "hundredths are within sampling noise.", ""]
    lines += ["![quality vs steps](steps.png)", ""]
    return lines


def _fastest_near_best(rows: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]] | None:
    ref = [x for x in rows if x["sampler"] == "ddpm" and x["steps"] == 30 and "all" in x]
    if not ref:
        ref = sorted((x for x in rows if "all" in x), key=lambda x: -x["steps"])[:1]
    if not ref:
        return None
    target = ref[0]["all"]["f1_unobserved"] - 0.01
    ok = [x for x in rows if "all" in x and x["all"]["f1_unobserved"] >= target]
    pick = min(ok, key=lambda x: (x["steps"], x["seconds_per_sample"])) if ok else ref[0]
    return ref[0], pick


def _examples(r: dict[str, Any]) -> list[str]:
    return ["## Fig. 6-like examples", "",
            "Left: the sensor-only map (observed occupied voxels green); middle: merged with predictions (PMM; "
            "predicted occupied voxels red); right: from above with the trajectory (purple), the frontier graph "
            "(gray), the selected frontiers (yellow) and the round's RC (blue) / FC (orange) cubes.", "",
            "The paper's Fig. 6 pairs photos of three real scenes (a hallway corner whose floor the LiDAR cannot see, "
            "a glass railing above stairs, a four-way intersection predicted from a frontier) with the vision-only and "
            "the merged map; the scenes here are simulated, so only the layout of the figure carries over.", "",
            "![examples](fig6_examples.png)", ""]


def _discussion(r: dict[str, Any]) -> list[str]:
    t = r["table_ii"].get("all", {})
    lines = ["## Where we differ from the paper, and why", ""]
    lines += [
        "- **Data.** The paper evaluates on a real Spot robot with an OS1-64 in two university buildings, with a "
        "U-Net trained on 11,296 real local maps (250 epochs on an A100). Here everything is simulated: the two "
        "environments are procedural re-creations from the paper's descriptions (`occdiff.sim.buildings`), the LiDAR "
        "an OS1-64-like ray caster with 2 cm range noise, and the model a small U-Net trained on simulated cubes on "
        f"a 2-core CPU (model card: `{_training_line(r)}`). Absolute numbers are therefore not comparable; the "
        "comparisons that carry over are the relative ones (BL vs SS, OSMM vs PMM, RC vs FC).",
        "- **Metrics.** The paper reports only FID and KID (clean-fid, Inception features of the occupancy grids). "
        + ("This run computed them as well (per height-slice images). " if "skipped" not in r["fid"] else
           "This run had no Inception weights file (nothing downloads here), so FID / KID were skipped; the closest "
           "stand-in is the kernel distance column, the same cubic-kernel MMD as KID but on pooled occupancy features "
           "instead of Inception features, so its scale differs from the paper's KID. ")
        + "IoU / precision / recall / F1 and Chamfer distance against the true cube are added: they say directly "
        "whether predicted voxels are right, which FID / KID (distribution distances) do not.",
    ]
    rc, fc = t.get("rc"), t.get("fc")
    if rc and fc:
        lines.append(
            f"- **BL vs SS.** Whole-cube IoU, all worlds: RC BL {_f(rc['bl']['iou'])}, OSMM {_f(rc['osmm']['iou'])}, "
            f"PMM {_f(rc['pmm']['iou'])}, GEO {_f(rc['geo']['iou'])}; FC BL {_f(fc['bl']['iou'])}, OSMM "
            f"{_f(fc['osmm']['iou'])}, PMM {_f(fc['pmm']['iou'])}, GEO {_f(fc['geo']['iou'])}. "
            + _bl_sentence(rc, fc))
        plan = r["plan"]
        samples = (str(plan["rc_samples"]) if plan["rc_samples"] == plan["fc_samples"]
                   else f"{plan['rc_samples']} RC / {plan['fc_samples']} FC")
        lines.append("- **OSMM vs PMM.** " + _osmm_pmm_sentence(r, rc, fc, samples))
        lines.append("- **GEO.** " + _geo_sentence(rc, fc))
    u = r["unknown_share"].get("all", {})
    if u.get("rc", {}).get("mean") is not None and u.get("fc", {}).get("mean") is not None:
        lines.append(
            f"- **Unknown share.** RC cubes are {_pct(u['rc']['mean'], False)} unknown here, FC cubes "
            f"{_pct(u['fc']['mean'], False)} (paper {UNKNOWN_SHARE['rc']:.2%} / {UNKNOWN_SHARE['fc']:.2%}): "
            + ("the same ordering, FC cubes hold more to predict." if u["fc"]["mean"] > u["rc"]["mean"] else
               "the ordering differs from the paper's.")
            + " The exact shares depend on the sensor's mounting height and range and on how far ahead frontiers lie.")
    lines.append("- **Timing.** " + _timing_sentence(r))
    lines.append(
        "- **Protocol.** The paper's robot ran predictions asynchronously while driving; here each round is merged "
        "before the next scan (lock-step) so that a rerun gives the same maps whatever the machine's speed, and "
        "rounds come every few poses with a few samples each, sized for the CPU (see below).")
    lines.append("")
    return lines


def _timing_sentence(r: dict[str, Any]) -> str:
    rows = {row["preset"]: row for row in r["table_i"]["rows"]}
    paper_gpu = TABLE_I["unconditional (the paper's model)"]
    s = ("The paper's Table I ran on a GPU; this report ran on a CPU only, so only CPU numbers were measured. ")
    big, small = rows.get("paper"), next((v for k, v in rows.items() if k != "paper"), None)
    if big and big.get("step_s"):
        s += (f"The paper's 101M-parameter network takes {big['step_s'] / paper_gpu['step_s']:.0f}x the paper's GPU "
              "time per step on this CPU")
        if small and small.get("step_s"):
            s += (f"; the committed `{small['preset']}` model has {big['params'] / small['params']:.0f}x fewer "
                  f"parameters and steps {big['step_s'] / small['step_s']:.0f}x faster")
        s += ". "
    e2e = small.get("end_to_end", {}) if small else {}
    if e2e.get("total_s"):
        other = sum(e2e.get(k) or 0.0 for k in ("cut_s", "transport_s", "queued_s", "merge_s"))
        s += (f"End to end adds what the paper's row does not show (its end-to-end equals its inference): cutting, "
              f"transport, queueing and merging cost {_s(other)} together here (of {_s(e2e['total_s'])}), against "
              "the prototype's ~0.45 s for JSON-encoding a request alone.")
    return s


def _training_line(r: dict[str, Any]) -> str:
    tr = r["model"].get("training") or {}
    parts = [f"{k}={tr[k]}" for k in ("data", "steps", "wall_time_s", "hardware") if k in tr]
    return ", ".join(parts) if parts else "no training record"


def _bl_sentence(rc: dict[str, Any], fc: dict[str, Any]) -> str:
    parts = []
    for kind, cells in (("RC", rc), ("FC", fc)):
        best = max(("osmm", "pmm"), key=lambda m: cells[m]["iou"])
        d = cells[best]["iou"] - cells["bl"]["iou"]
        verb = "above" if d > 0 else "below"
        parts.append(f"{kind}: the better merge ({best.upper()}) is {abs(d):.3f} IoU {verb} BL, with precision "
                     f"{_f(cells[best]['precision'])} against BL's {_f(cells['bl']['precision'])} and recall "
                     f"{_f(cells[best]['recall'])} against {_f(cells['bl']['recall'])}")
    s = "; ".join(parts) + ". "
    above = {k: max(c["osmm"]["iou"], c["pmm"]["iou"]) > c["bl"]["iou"] for k, c in (("RC", rc), ("FC", fc))}
    # Adding voxels of precision p to a cube of IoU J raises IoU iff p / (1 - p) > J, i.e. p > J / (1 + J).
    bar = {k: c["bl"]["iou"] / (1 + c["bl"]["iou"]) for k, c in (("RC", rc), ("FC", fc))}
    prec = {"RC": rc["pmm"]["precision_unobserved"], "FC": fc["pmm"]["precision_unobserved"]}
    s += ("Adding occupied voxels of precision p to a cube of IoU J raises its IoU only when p > J / (1 + J): "
          f"the bar is {bar['RC']:.2f} for RC cubes (BL IoU {_f(rc['bl']['iou'])}) and {bar['FC']:.2f} for FC cubes "
          f"({_f(fc['bl']['iou'])}); the voxels PMM adds in unknown space have precision {_f(prec['RC'])} (RC) and "
          f"{_f(prec['FC'])} (FC). ")
    if above["FC"] and not above["RC"]:
        s += ("So the predictions pay off where most of the cube is unknown and BL's IoU is low (FC), and cost IoU "
              "where most of it is observed (RC). The paper found SS better than BL for both kinds (on FID / KID).")
    elif all(c[m]["iou"] <= c["bl"]["iou"] for c in (rc, fc) for m in ("osmm", "pmm")):
        s += ("Unlike the paper, where SS improved on BL everywhere (on FID / KID), the merged cubes score below the "
              "sensor-only cube on IoU here: the occupied voxels the model adds in unknown space are right "
              f"{_f(rc['pmm']['precision_unobserved'])} (RC) / {_f(fc['pmm']['precision_unobserved'])} (FC) of the "
              "time (PMM's unobserved-part precision), too seldom to lift IoU above the sensor's, which is almost "
              "always right where it claims occupancy. The predictions do raise recall, so a planner that needs to "
              "know where walls may be gains from them, but as a reconstruction the CPU-trained model is not yet "
              "better than leaving space unknown.")
    else:
        s += ("Where the difference is positive, the predictions add more right occupied voxels than wrong ones, as "
              "the paper found (on FID / KID) for SS over BL.")
    return s


def _paired_phrase(p: dict[str, Any]) -> str:
    lo, hi = p["ci95"]
    if lo > 0:
        verdict = "PMM better"
    elif hi < 0:
        verdict = "OSMM better"
    else:
        verdict = "no significant difference"
    if verdict != "no significant difference" and abs(p["mean"]) < PRACTICAL_IOU:
        verdict += " by a negligible margin"
    return f"{p['mean']:+.4f} per cube, 95% interval [{lo:+.4f}, {hi:+.4f}]: {verdict}"


def _osmm_pmm_sentence(r: dict[str, Any], rc: dict[str, Any], fc: dict[str, Any], samples: str) -> str:
    paired = r["paired"]["all"]
    s = (f"PMM minus OSMM whole-cube IoU, all worlds: RC {_paired_phrase(paired['rc']['whole'])}; FC "
         f"{_paired_phrase(paired['fc']['whole'])}. The paper saw RC nearly equal and a large FC gain for PMM, and "
         "explains it by the wider spread of predictions where more of the cube is unknown (Fig. 7). ")
    d_rc, d_fc = paired["rc"]["whole"]["mean"], paired["fc"]["whole"]["mean"]
    if abs(d_fc - d_rc) < PRACTICAL_IOU / 2:
        s += "Here PMM's standing against OSMM is about the same at the frontiers and around the robot"
    elif d_fc > d_rc:
        s += "Here, too, PMM does better relative to OSMM at the frontiers than around the robot"
    else:
        s += "Here PMM does not do better relative to OSMM at the frontiers than around the robot"
    s += f" ({d_fc - d_rc:+.4f} IoU between the two differences). "
    rcp = rc["pmm"]
    if rcp["fp"] and rcp.get("fp_not_in_newest") is not None:
        share = rcp["fp_not_in_newest"] / rcp["fp"]
        s += ("PMM's history (false occupied voxels in RC cubes that the newest prediction does not have, voted in by "
              f"earlier rounds from a sparser map and not yet voted out) is {share:.0%} of its false voxels"
              + (", a small part: PMM and OSMM mostly make the same mistakes" if share < 0.1 else ""))
        if rcp["fp_on_observed_free"]:
            s += (f"; {rcp['fp_on_observed_free'] / rcp['fp']:.0%} lie where the sensor's map now says free (Eq. 2 "
                  "lets a predicted belief persist until enough misses outweigh it)")
        s += ". "
    s += (f"PMM votes over several samples ({samples} per cube here; with the default prediction model, "
          "p = 0.55 occupied / 0.45 free, a never-observed voxel ends occupied when at least half of its votes say "
          "so) and over the overlapping cubes of later rounds, so a sample's speckle that OSMM pastes whole is voted "
          "out. The paper's 71% is a FID reduction, a distribution distance that punishes OSMM's outliers much more "
          "than IoU does, so the size of a gain is not comparable across metrics.")
    f7 = r["fig7"]
    wrc, wfc = f7["rc"]["within"]["mean"], f7["fc"]["within"]["mean"]
    if wrc is not None and wfc is not None:
        s += (f" The vote has little to work on when samples agree: the samples of one request overlap with IoU "
              f"{_f(wrc)} (RC) and {_f(wfc)} (FC) on their unobserved voxels ({f7['world']}), "
              + ("nearly identical, so PMM and OSMM merge almost the same prediction; the paper's own argument is "
                 "that where predictions are all similar, PMM matters less." if min(wrc, wfc) > 0.8 else
                 "enough spread for the vote to change voxels."))
    return s


def _geo_sentence(rc: dict[str, Any], fc: dict[str, Any]) -> str:
    better = [k for k, c in (("RC", rc), ("FC", fc)) if c["geo"]["iou"] >= max(c["osmm"]["iou"], c["pmm"]["iou"])]
    if better:
        return (f"The geometric completion (no learning: floors grown into unknown cells, observed wall columns "
                f"extended) matches or beats the learned model's merges on whole-cube IoU for {' and '.join(better)} "
                "cubes. The paper has no such baseline; it shows how much of the gain over BL needs no learning in "
                "these corridor-and-room buildings, and that the CPU-trained model has not learned more than that.")
    return ("The learned model's merges beat the geometric completion (no learning) on whole-cube IoU for both kinds: "
            "the model predicts more than floors and wall extensions.")


def _sizes(r: dict[str, Any]) -> list[str]:
    plan = r["plan"]
    worlds = r["worlds"]
    lines = ["## Sizes and run time", "",
             f"Plan `{plan['name']}` (`occdiff.eval.paper.plan`): per world the first poses of its tour "
             f"(0.5 m apart; at most {', '.join(f'{k} {v}' for k, v in plan['max_poses'].items())}, within a budget "
             f"of {plan['sample_step_budget']:,} diffusion "
             f"sample-steps for all runs), a prediction round every {plan['predict_every']} poses = 1 RC cube x {plan['rc_samples']} "
             f"samples + up to {plan['n_frontiers']} FC cubes x {plan['fc_samples']} samples, "
             f"{r['model']['run_steps']} {r['model']['run_sampler'].upper()} step(s); LiDAR 64 x {plan['lidar_columns']}; "
             f"sweep {len(plan['sweep_samplers'])} samplers x steps {plan['sweep_steps']} on {plan['sweep_cubes']} RC + "
             f"{plan['sweep_cubes']} FC cubes per world; Table I {plan['timing_repeats']} timed repeat(s) "
             f"(1 for the `paper` preset), {plan['e2e_requests']} end-to-end request(s).", ""]
    rows = [[w["kind"], w["name"], str(w["poses"]), str(w["rounds"]), str(w["cubes"]["rc"]), str(w["cubes"]["fc"]),
             str(sum(w["failed"].values())), f"{w['wall_s']:.0f} s", w["info"]["source"]] for w in worlds]
    lines += _table(["world", "name", "poses", "rounds", "RC cubes", "FC cubes", "failed", "wall", "source"], rows)
    lines += [f"Wall time: {_wall_parts(r['wall_s'])}; total {r['wall_s']['total_s']:.0f} s.", ""]
    return lines


def _reproduce(r: dict[str, Any]) -> list[str]:
    return ["## Reproduce", "", "```", r.get("command") or "occdiff eval paper --model models/occdiff-cpu --out reports/paper",
            "```", "",
            "`tables.json` of a rerun with the same model, seed and thread count equals this one; timings "
            "(Table I, seconds per sample, wall times) are measurements and vary with the machine's load. Add "
            "`--inception PATH` (clean-fid's `inception-2015-12-05.pt`) for FID / KID.", ""]


def render_readme(results: dict[str, Any]) -> str:
    """The whole README.md text."""
    parts = [_header(results), _verdict(results), _table_i(results), _table_ii(results), _unknown(results),
             _fig7(results), _calibration(results), _map_metrics(results), _steps(results), _examples(results), _discussion(results),
             _sizes(results), _reproduce(results)]
    return "\n".join(line for part in parts for line in part).rstrip() + "\n"


def write_readme(results: dict[str, Any], path: Path) -> Path:
    path.write_text(render_readme(results))
    return path
