"""Precision check: the same model's held-out predictions in float32 and in bfloat16 on this CPU, side by
side in one run (pooled IoU / precision / recall per cube kind, whole cube and unobserved part, and the
seconds each took). Writes JSON with the machine's description.

    python -m occdiff.bench.precision --model models/occdiff-cpu --data data/v1 --json bench/results/precision-cpu.json

Two settings: the card's default steps with DDIM (how its card measures it) on every test cube, and 30 DDPM steps (what the
transport benchmark times) on the first ``--limit-30`` cubes of each kind. Each cube gets the same seed
in both precisions.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from occdiff.bench import module_main, write_json
from occdiff.shared.machine import describe_machine


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--split", default="test")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--limit-30", type=int, default=40, help="cubes per kind for the 30-step DDPM setting")
    parser.add_argument("--json", type=Path, required=True)


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(args.threads)
    from occdiff.eval.heldout import evaluate_predictor, model_predictor
    from occdiff.model.unet import read_card

    card = read_card(args.model)
    settings = [(card.default_steps, "ddim", None), (30, "ddpm", args.limit_30)]  # as the card measures; as served
    out: dict[str, Any] = {"bench": "precision", "model": str(args.model), "model_id": card.model_id,
                           "data": str(args.data), "split": args.split,
                           "machine": {**describe_machine(("torch",)), "threads": args.threads},
                           "results": {}}
    for steps, sampler, limit in settings:
        for precision in ("fp32", "bf16"):
            t = time.perf_counter()
            fn = model_predictor(args.model, steps=steps, sampler=sampler, seed=0, device="cpu", threads=args.threads,
                                 precision=precision)
            r = evaluate_predictor(fn, args.data, args.split, ("rc", "fc"), limit, progress=False)
            key = f"{sampler}{steps}-{precision}"
            out["results"][key] = {
                "steps": steps, "sampler": sampler, "precision": precision, "limit": limit,
                "seconds": round(time.perf_counter() - t, 2),
                **{kind: {part: {m: round(r["kinds"][kind][part]["pooled"][m], 4)
                                 for m in ("iou", "precision", "recall")} for part in ("whole", "unobserved")}
                   for kind in ("rc", "fc")}}
            v = out["results"][key]
            print(f"{key}: RC IoU {v['rc']['whole']['iou']:.4f}, FC IoU {v['fc']['whole']['iou']:.4f}, "
                  f"{v['seconds']:.1f} s", flush=True)
    write_json(args.json, out, end="\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__, raw_description=True))
