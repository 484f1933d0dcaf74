"""``occdiff eval paper``: the paper's experiments (sections IV-V) as one regenerable report.

    occdiff eval paper --model models/occdiff-cpu --out reports/paper [--quick] [--seed S] [--inception PATH]

Steps, each in its own module:

1. Start a real prediction server for ``--model`` on loopback (in-process ``occdiff serve``: engine,
   batcher, HTTP on uvicorn, a Zenoh router session) and a robot client of it (Zenoh, HTTP fallback).
2. Table I (:mod:`~occdiff.eval.paper.timing`): parameters, one step, full inference, end to end, for
   the ``paper`` preset (random weights: timing only) and the model; the wire cost beside the prototype's.
3. The runs (:mod:`~occdiff.eval.paper.runs`): env1, env2, a held-out procedural building and one loaded
   from an OctoMap file, driven in lock-step through the online robot loop with PMM and OSMM maps.
4. The step-count sweep (:mod:`~occdiff.eval.paper.steps`) on cubes of the runs.
5. Tables (:mod:`~occdiff.eval.paper.tables`), figures (:mod:`~occdiff.eval.paper.figures`), and the
   report (:mod:`~occdiff.eval.paper.report`): ``README.md``, ``*.png``, ``results.json`` (every number,
   timings included) and ``tables.json`` (the deterministic part: what a rerun reproduces exactly).

Reproducibility: every seed derives from ``--seed``; torch runs deterministic algorithms on
``--threads`` threads (default 1); rounds are drained before the next scan, so the server's speed
never changes what is predicted. Timings (Table I, seconds per sample) are measurements and vary.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "deterministic_part", "run", "run_paper"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--model", type=Path, default=None, help="model directory (default: the shipped models/occdiff-cpu)")
    a("--out", type=Path, default=Path("reports/paper"), help="report folder (default reports/paper)")
    a("--quick", action="store_true", help="a small run for tests and CI (well under a minute with a tiny model)")
    a("--seed", type=int, default=0, help="seed of everything random (default 0)")
    a("--inception", type=Path, default=None,
      help="clean-fid Inception-v3 torchscript file (inception-2015-12-05.pt): also compute FID / KID")
    a("--threads", type=int, default=1, help="torch CPU threads (default 1: reproducible, and the robot needs a core)")
    a("--steps", type=int, default=None, help="diffusion steps of the runs (default: the plan's, else the card's)")
    a("--sampler", default=None, choices=("ddpm", "ddim", "dpmsolver"),
      help="sampler of the runs (default: the plan's, else ddpm as in the paper)")
    a("--no-progress", action="store_true", help="no progress bars")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _strip_times(history: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in rec.items() if k != "t_s"} for rec in history]


def deterministic_part(results: dict[str, Any]) -> dict[str, Any]:
    """The numbers a rerun with the same model and seed reproduces exactly (no timings)."""
    sweep = [{k: v for k, v in r.items() if k != "seconds_per_sample"} for r in results["sweep"]["rows"]]
    return {
        "plan": results["plan"], "seed": results["seed"], "model": results["model"],
        "worlds": [{k: v for k, v in w.items() if k != "wall_s"} for w in results["worlds"]],
        "table_ii": results["table_ii"], "fid": results["fid"], "pmm_vs_osmm": results["pmm_vs_osmm"],
        "paired": results["paired"],
        "unknown_share": results["unknown_share"], "fig7": results["fig7"],
        "map_metrics": {w: _strip_times(h) for w, h in results["map_metrics"].items()},
        "sweep": sweep,
    }


def _fig7(cubes: list[Any], world: str) -> dict[str, Any]:
    import numpy as np

    from occdiff.eval.paper.reference import FIG7_PMF
    from occdiff.eval.paper.tables import pairwise_iou, pmf

    out: dict[str, Any] = {"world": world}
    for kind in ("rc", "fc"):
        pairs = pairwise_iou(cubes, world, kind)
        out[kind] = {}
        for mode, vals in pairs.items():
            out[kind][mode] = {"n_pairs": len(vals), "mean": float(np.mean(vals)) if vals else None,
                               "median": float(np.median(vals)) if vals else None,
                               "values": [round(v, 5) for v in vals]}
        out[kind]["across"]["pmf_on_paper_bins"] = pmf(pairs["across"], FIG7_PMF[kind]["edges"])
        ref = FIG7_PMF[kind]
        centres = [(a + b) / 2 for a, b in zip(ref["edges"], ref["edges"][1:], strict=False)]
        out[kind]["paper_mean"] = float(np.dot(centres, ref["probability"]))
    return out


def run_paper(model_dir: Path, out: Path, *, quick: bool = False, seed: int = 0, inception: Path | None = None,
              threads: int = 1, steps: int | None = None, sampler: str | None = None,
              progress: bool = True, command: str | None = None) -> dict[str, Any]:
    """Run every experiment and write the report into ``out``; returns the full results."""
    import torch

    from occdiff.client.transports import ClientConfig, PredictionClient
    from occdiff.eval.paper import figures as figs
    from occdiff.eval.paper.plan import FULL, QUICK
    from occdiff.eval.paper.report import write_readme
    from occdiff.eval.paper.runs import build_world, run_world
    from occdiff.eval.paper.steps import pick_sweep_cubes, step_sweep
    from occdiff.eval.paper.tables import (
        calibration_cells,
        fid_cells,
        paired_differences,
        pmm_vs_osmm,
        table_ii,
        unknown_shares,
    )
    from occdiff.eval.paper.timing import time_table_i
    from occdiff.model.devices import describe_machine
    from occdiff.model.unet import WEIGHTS_FILE, read_card
    from occdiff.server.engine import Engine
    from occdiff.shared.errors import ConfigError
    from occdiff.testing import InProcessServer

    t_start = time.monotonic()
    if threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {threads}", field="threads")
    plan = QUICK if quick else FULL
    if steps is not None or sampler is not None:
        plan = dataclasses.replace(plan, steps=steps if steps is not None else plan.steps,
                                   sampler=sampler if sampler is not None else plan.sampler)
    card = read_card(model_dir)
    if inception is not None:  # fail now, not after the runs
        from occdiff.eval.fid import load_inception

        load_inception(inception)
    run_steps = min(plan.steps if plan.steps is not None else card.default_steps, card.max_steps)
    run_sampler = plan.sampler or ("ddpm" if "ddpm" in card.samplers else card.samplers[0])
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(threads)
    sys.setswitchinterval(0.0005)  # the server's engine thread must not starve the loop's network threads
    out.mkdir(parents=True, exist_ok=True)
    wall: dict[str, float] = {}
    runs = []
    with tempfile.TemporaryDirectory(prefix="occdiff-paper-") as tmp:
        t = time.monotonic()
        # a round's requests (up to 9 samples) fit one batch; the engine's results do not depend on how requests
        # are batched, so batching changes only speed
        with InProcessServer(model_dir, threads=threads, max_batch_samples=16, max_queue_samples=256,
                             server_id="paper-eval") as srv:
            wall["server_start_s"] = time.monotonic() - t
            geometry = srv.engine.geometry
            ccfg = ClientConfig(robot_id="paper-eval", zenoh=(srv.zenoh_endpoint,), http=(srv.http_url,),
                                deadline_s=600.0, max_attempts=2)
            with PredictionClient(ccfg) as client:
                t = time.monotonic()
                timing = time_table_i(plan, model_dir, threads=threads, seed=seed, shared_server=srv,
                                      shared_client=client, progress=progress)
                wall["table_i_s"] = time.monotonic() - t
                poses = plan.poses_for(run_steps)
                for i, kind in enumerate(plan.worlds):
                    t = time.monotonic()
                    world, info = build_world(kind, seed, Path(tmp))
                    runs.append(run_world(kind, world, info, client, plan, seed=seed * 1000 + i, geometry=geometry,
                                          steps=run_steps, sampler=run_sampler, max_poses=poses[kind],
                                          snapshot_rounds=3 if kind in ("env1", "env2") else 1, progress=progress))
                    wall[f"run_{kind}_s"] = time.monotonic() - t
                transport_stats = dict(client.stats)
    cubes = [c for r in runs for c in r.cubes]
    if not cubes:
        raise ConfigError("the runs predicted no cube (every request failed?): "
                          + "; ".join(f"{r.kind}: {r.failed}" for r in runs))
    t = time.monotonic()
    engine = Engine.from_dir(model_dir, device="cpu", threads=threads, max_batch_samples=16)
    sweep = step_sweep(engine, pick_sweep_cubes(cubes, plan.worlds, plan.sweep_cubes), plan.sweep_samplers,
                       plan.sweep_steps, seed=seed, progress=progress)
    del engine
    wall["sweep_s"] = time.monotonic() - t
    t = time.monotonic()
    table = table_ii(cubes, plan.worlds, seed=seed)
    fid = fid_cells(cubes, plan.worlds, str(inception) if inception is not None else None, seed=seed)
    results: dict[str, Any] = {
        "command": command,
        "plan": {**plan.to_dict(), "poses": plan.poses_for(run_steps)}, "seed": seed, "threads": threads,
        "model": {"dir": str(model_dir), "model_id": card.model_id, "preset": card.preset,
                  "model_type": card.model_type, "prediction_type": card.prediction_type,
                  "weights_sha256": _sha256(model_dir / WEIGHTS_FILE), "training": card.training,
                  "run_steps": run_steps, "run_sampler": run_sampler},
        "machine": describe_machine(), "table_i": timing,
        "worlds": [r.summary() for r in runs],
        "table_ii": table, "fid": fid, "pmm_vs_osmm": pmm_vs_osmm(table, fid),
        "paired": paired_differences(cubes, plan.worlds, seed=seed),
        "unknown_share": unknown_shares(cubes, plan.worlds),
        "fig7": _fig7(cubes, plan.pmf_world),
        "calibration": calibration_cells(cubes, plan.worlds),
        "map_metrics": {r.kind: r.history for r in runs},
        "sweep": sweep,
        "transport_stats": transport_stats,
        "loop_timings_ms": {r.kind: r.loop_summary.get("timings_ms", {}) for r in runs},
    }
    fig7_all = {k: {"across": results["fig7"][k]["across"]["values"], "within": results["fig7"][k]["within"]["values"]}
                for k in ("rc", "fc")}
    figures = {
        "fig7": figs.fig_pairwise_iou(fig7_all, out / "fig7_pairwise_iou.png", world=plan.pmf_world),
        "unknown": figs.fig_unknown_share(results["unknown_share"], out / "unknown_share.png", worlds=plan.worlds),
        "map": figs.fig_map_metrics(results["map_metrics"], out / "map_metrics.png"),
        "steps": figs.fig_steps(sweep, out / "steps.png"),
        "reliability": figs.fig_reliability(results["calibration"]["all"], out / "reliability.png"),
        "table_ii": figs.fig_table_ii(table, out / "table_ii.png"),
        "examples": figs.fig_examples(_pick_examples(runs, plan.examples), out / "fig6_examples.png"),
    }
    results["figures"] = {k: p.name for k, p in figures.items()}
    wall["tables_figures_s"] = time.monotonic() - t
    wall["total_s"] = time.monotonic() - t_start
    results["wall_s"] = {k: round(v, 1) for k, v in wall.items()}
    from occdiff.client.report import json_default

    (out / "results.json").write_text(json.dumps(results, indent=1, default=json_default) + "\n")
    (out / "tables.json").write_text(json.dumps(deterministic_part(results), indent=1, default=json_default) + "\n")
    write_readme(results, out / "README.md")
    return results


def _pick_examples(runs: list[Any], n: int) -> list[Any]:
    """Up to ``n`` snapshots for Fig. 6: the middle snapshot of each world in turn, then the others."""
    pools = []
    for r in runs:
        snaps = list(r.snapshots)
        # middle first: the robot is well inside the building and predictions have accumulated
        mid = (len(snaps) - 1) / 2
        order = sorted(range(len(snaps)), key=lambda i: (abs(i - mid), i))
        pools.append([snaps[i] for i in order])
    picked: list[Any] = []
    while len(picked) < n and any(pools):
        for p in pools:
            if p and len(picked) < n:
                picked.append(p.pop(0))
    return picked




def run(args: argparse.Namespace) -> int:
    from occdiff.model.unet import default_model_dir

    model_dir = args.model if args.model is not None else default_model_dir()
    command = (f"occdiff eval paper --model {model_dir} --out {args.out}" + (" --quick" if args.quick else "")
               + f" --seed {args.seed} --threads {args.threads}"
               + (f" --steps {args.steps}" if args.steps is not None else "")
               + (f" --sampler {args.sampler}" if args.sampler is not None else "")
               + (f" --inception {args.inception}" if args.inception is not None else ""))
    results = run_paper(model_dir, args.out, quick=args.quick, seed=args.seed, inception=args.inception,
                        threads=args.threads, steps=args.steps, sampler=args.sampler,
                        progress=not args.no_progress, command=command)
    print(f"occdiff eval paper: report in {args.out}/ (README.md, {len(results['figures'])} figures, results.json, "
          f"tables.json); {results['wall_s']['total_s']:.0f} s")
    return 0
