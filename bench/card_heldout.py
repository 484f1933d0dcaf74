"""Held-out metrics for this model card: the model and the two baselines on a dataset split.

    python -m occdiff.bench.card_heldout --model models/occdiff-cpu --data data/v1 --split test \
        --sampler ddim --steps 2

Scores with ``occdiff.eval.heldout.evaluate_predictor`` (the model through the server's Engine), prints a
table (whole cube and unobserved part: IoU, precision, recall, pooled over the cubes of a kind), writes
the full results to ``<model>/heldout-<split>-<sampler><steps>.json`` and a summary into the card's
``metrics`` (key ``heldout_<split>_<sampler><steps>``), with the margins over the geometric completion.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

from occdiff.bench import module_main


def _summary(res: dict) -> dict:
    out = {}
    for kind, r in res["kinds"].items():
        out[kind] = {"n_cubes": r["n_cubes"], "unknown_fraction": r.get("unknown_fraction"),
                     **{part: {m: round(r[part]["pooled"][m], 4) for m in ("iou", "precision", "recall")}
                        for part in ("whole", "unobserved")}}
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--sampler", default="ddim")
    parser.add_argument("--steps", type=int, default=None)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--no-baselines", action="store_true", help="reuse the baselines already on the card")


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(args.threads)
    from occdiff.eval.baselines import GeoParams, geometric_completion, sensor_only
    from occdiff.eval.heldout import evaluate_predictor, model_predictor
    from occdiff.model.unet import CARD_FILE, read_card

    card = read_card(args.model)
    steps = args.steps or card.default_steps
    methods = {"model": model_predictor(args.model, steps=steps, sampler=args.sampler, seed=0, device="cpu")}
    if not args.no_baselines:
        methods = {"sensor_only": sensor_only, "geometric": lambda o: geometric_completion(o, GeoParams()), **methods}
    results, seconds = {}, {}
    for name, fn in methods.items():
        t = time.perf_counter()
        results[name] = evaluate_predictor(fn, args.data, args.split, ("rc", "fc"), args.limit, progress=False)
        seconds[name] = round(time.perf_counter() - t, 1)
    tag = f"{args.split}_{args.sampler}{steps}"
    (args.model / f"heldout-{tag}.json").write_text(json.dumps(
        {"results": results, "geo_params": asdict(GeoParams()), "seconds": seconds}, indent=1) + "\n")

    summary = {name: _summary(r) for name, r in results.items()}
    raw = json.loads((args.model / CARD_FILE).read_text())
    metrics = raw.setdefault("metrics", {})
    if args.no_baselines:
        prev = next((v for k, v in metrics.items() if k.startswith(f"heldout_{args.split}_")
                     and "geometric" in v.get("methods", {})), None)
        if prev:
            summary = {**{k: prev["methods"][k] for k in ("sensor_only", "geometric")}, **summary}
    margin = {}
    if "geometric" in summary:
        margin = {kind: round(summary["model"][kind]["whole"]["iou"] - summary["geometric"][kind]["whole"]["iou"], 4)
                  for kind in summary["model"]}
    metrics[f"heldout_{tag}"] = {
        "data": str(args.data), "split": args.split, "sampler": args.sampler, "steps": steps, "seed": 0,
        "threshold": card.threshold, "weights_step": card.training.get("steps"), "limit": args.limit,
        "geo_params": asdict(GeoParams()), "methods": summary,
        "model_minus_geometric_whole_iou": margin, "eval_seconds": seconds,
        "command": f"python -m occdiff.bench.card_heldout --model {args.model} --data {args.data} --split "
                   f"{args.split} --sampler {args.sampler} --steps {steps}",
    }
    tmp = args.model / (CARD_FILE + ".tmp")
    tmp.write_text(json.dumps(raw, indent=2, sort_keys=True) + "\n")
    tmp.replace(args.model / CARD_FILE)

    print("| method | kind | cubes | whole IoU | whole prec | whole rec | unobs IoU | unobs prec | unobs rec |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, per in summary.items():
        for kind, r in per.items():
            w, u = r["whole"], r["unobserved"]
            print(f"| {name} | {kind} | {r['n_cubes']} | {w['iou']:.3f} | {w['precision']:.3f} | {w['recall']:.3f} "
                  f"| {u['iou']:.3f} | {u['precision']:.3f} | {u['recall']:.3f} |")
    print("model - geometric (whole IoU):", margin, "seconds:", seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__.splitlines()[0]))
