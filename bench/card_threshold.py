"""Pick the card's threshold and default steps on the validation split (never on test).

    python -m occdiff.bench.card_threshold --model models/occdiff-cpu --data data/v1 --steps 1,2,4

Inpaints every val RC and FC cube (DDIM, the card's schedule) for each step count, scores whole-cube IoU of
occupied voxels at thresholds -0.95 ... 0.95 on the final clean sample, keeps the best mean of RC and FC, and
writes ``threshold`` and ``default_steps`` (and the table, under ``metrics.val_tuning``) into the card.

This scores one sample per cube (what v1's card was tuned with). For a generator whose samples are merged
by PMM, choose the threshold for the K-sample vote with ``occdiff eval threshold`` instead
(:mod:`occdiff.eval.threshold`: the engine's own sampler and steps, several validation datasets).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from occdiff.bench import module_main


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--steps", default="1,2,4")
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--threads", type=int, default=2)


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(args.threads)
    from occdiff.model.unet import CARD_FILE, load_model
    from occdiff.train.data import load_cubes
    from occdiff.train.validation import inpaint, iou

    unet, card = load_model(args.model)
    thresholds = [round(float(t), 2) for t in np.arange(-0.95, 0.951, 0.05)]
    cubes = {}
    for kind in ("rc", "fc"):
        s = load_cubes(args.data, "val", kinds=(kind,), limit=args.limit)
        truth, occ, free = s.batch(np.arange(len(s)))
        cubes[kind] = (truth, occ, free)
    table = {}
    for steps in (int(x) for x in args.steps.split(",")):
        samples = {k: inpaint(unet, card, c[1], c[2], steps=steps, seed=0, sampler="ddim")
                   for k, c in cubes.items()}
        for th in thresholds:
            table[f"{steps}@{th:+.2f}"] = {k: round(iou(samples[k] > th, cubes[k][0]), 4) for k in cubes}
        best_here = max((v["rc"] + v["fc"], k) for k, v in table.items() if k.startswith(f"{steps}@"))
        print(steps, "steps: best", best_here[1], table[best_here[1]], "at 0:", table[f"{steps}@+0.00"], flush=True)
    best = max(table, key=lambda k: (table[k]["rc"] + table[k]["fc"], -int(k.split("@")[0])))
    steps, th = int(best.split("@")[0]), float(best.split("@")[1])
    raw = json.loads((args.model / CARD_FILE).read_text())
    raw["threshold"], raw["default_steps"] = th, steps
    raw.setdefault("metrics", {})["val_tuning"] = {
        "data": str(args.data), "split": "val", "sampler": "ddim", "n_cubes": {k: len(c[0]) for k, c in cubes.items()},
        "chosen": {"steps": steps, "threshold": th, **table[best]}, "table": table,
        "command": f"python -m occdiff.bench.card_threshold --model {args.model} --data {args.data} --steps {args.steps}"}
    (args.model / CARD_FILE).write_text(json.dumps(raw, indent=2, sort_keys=True) + "\n")
    print("chosen:", steps, "steps, threshold", th, table[best])
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run))
