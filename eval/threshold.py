"""``occdiff eval threshold``: choose a model card's threshold for K samples merged by PMM, on validation cubes.

A sample's voxel is occupied where its final clean value exceeds the card's ``threshold``. Training's own
check chooses that threshold for one sample per cube on a few validation cubes; a robot merges K samples
by PMM (on voxels the map has not observed, a majority vote), and the best threshold for the vote can
differ from the best for one sample. This command runs the model once per cube (the card's steps and
sampler, ``--samples`` samples; :meth:`~occdiff.server.engine.Engine.run_values`), cuts the same values
at every threshold of ``--grid``, merges them by PMM and scores whole-cube IoU (voxels inside the world)
per dataset and cube kind. The chosen threshold has the highest mean over the dataset x kind rows; with
``--write`` the card takes it.

``occdiff bench card-threshold`` (:mod:`occdiff.bench.card_threshold`) tunes threshold and steps for one
DDIM sample per cube on one dataset; this command keeps the card's steps and sampler and scores the vote.

Choose on validation buildings (``--split val``, the default); the test split is refused, so that a
threshold is never chosen on the data it is judged on. Writes ``PATH`` (JSON: every row at every
threshold, the mean, the choice, the machine) and ``PATH`` with ``.png`` (IoU against threshold per row).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.eval.robustness import masked_iou, parse_data, pmm_vote
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import ConfigError

__all__ = ["DEFAULT_GRID", "add_arguments", "choose", "parse_grid", "run"]

DEFAULT_GRID = (-0.4, -0.2, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
CHUNK = 4  # cubes per engine call (their seeds, not the grouping, decide the samples)


def parse_grid(text: str) -> tuple[float, ...]:
    """``--grid``: comma-separated thresholds, strictly inside (-1, 1) (the value encoding's free and
    occupied), increasing after sorting and without repeats."""
    try:
        values = tuple(sorted(float(v) for v in text.split(",") if v.strip()))
    except ValueError:
        raise ConfigError(f"--grid must be comma-separated numbers, got {text!r}", field="grid") from None
    if not values:
        raise ConfigError("--grid needs at least one threshold", field="grid")
    if len(set(values)) != len(values):
        raise ConfigError(f"--grid repeats a threshold: {text!r}", field="grid")
    if not all(-1.0 < v < 1.0 for v in values):
        raise ConfigError(f"--grid thresholds must lie strictly between -1 and 1, got {list(values)}", field="grid")
    return values


def choose(rows: dict[str, dict[str, dict[str, Any]]], grid: tuple[float, ...]) -> tuple[float, dict[str, float]]:
    """The threshold whose PMM IoU, averaged over every dataset x kind row, is highest (the lower one on a
    tie), and that mean at each threshold. ``rows[name][kind]["pmm"]`` lists the mean IoU per threshold."""
    means = {f"{t:+.2f}": float(np.mean([kind["pmm"][i] for per in rows.values() for kind in per.values()]))
             for i, t in enumerate(grid)}
    best = max(range(len(grid)), key=lambda i: (round(means[f"{grid[i]:+.2f}"], 6), -i))
    return grid[best], means


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--model", required=True, type=Path, metavar="DIR", help="model directory")
    a("--data", action="append", required=True, metavar="NAME=DIR",
      help="a dataset to choose on (its --split), repeatable")
    a("--split", default="val", choices=("val", "train"),
      help="which split of each dataset (default val; never the test split)")
    a("--samples", type=int, default=5, help="samples per cube, merged as PMM merges them (default 5)")
    a("--steps", type=int, default=None, help="diffusion steps (default: the card's)")
    a("--sampler", default=None, help="ddpm, ddim or dpmsolver (default: ddpm when the card allows it)")
    a("--limit", type=int, default=40, help="at most this many cubes per kind and dataset (default 40)")
    a("--grid", type=_grid_argument, default=DEFAULT_GRID, metavar="T,T,...",
      help=f"thresholds to try (default {','.join(str(t) for t in DEFAULT_GRID)}; write --grid=-0.2,0,0.2 when "
           "the first is negative)")
    a("--threads", type=int, default=None, help="torch threads")
    a("--seed", type=int, default=0)
    a("--json", type=Path, required=True, help="results JSON; the PNG goes beside it")
    a("--write", action="store_true", help="store the chosen threshold on the model's card")


def _grid_argument(text: str) -> tuple[float, ...]:
    """:func:`parse_grid` for argparse, so that its message reaches the user."""
    try:
        return parse_grid(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(exc.message) from None


def run(args: argparse.Namespace) -> int:
    from occdiff.eval.heldout import load_cubes
    from occdiff.model.devices import describe_machine
    from occdiff.model.unet import read_card, write_card
    from occdiff.server.engine import Engine
    from occdiff.server.jobs import Job
    from occdiff.shared.progress import progress_bar

    datasets = parse_data(args.data)
    if args.samples < 1:
        raise ConfigError(f"--samples must be >= 1, got {args.samples}", field="samples")
    if args.limit is not None and args.limit < 1:
        raise ConfigError(f"--limit must be >= 1, got {args.limit}", field="limit")
    grid: tuple[float, ...] = args.grid
    engine = Engine.from_dir(args.model, device="cpu", threads=args.threads, max_batch_samples=20)
    steps = args.steps or engine.default_steps
    sampler = args.sampler or ("ddpm" if "ddpm" in engine.samplers else engine.samplers[0])
    t0 = time.monotonic()
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    for name, path in datasets:
        rows[name] = {}
        for kind in ("rc", "fc"):
            cubes = load_cubes(path, args.split, kinds=(kind,), limit=args.limit)
            pmm = np.zeros((len(cubes["truth"]), len(grid)))
            one = np.zeros_like(pmm)
            with progress_bar(total=len(pmm), desc=f"threshold {name} {kind}", unit="cube") as bar:
                for lo in range(0, len(pmm), CHUNK):
                    obs = cubes["observed"][lo:lo + CHUNK]
                    jobs = [Job(occupied=o == OCCUPIED, free=o == FREE, n_samples=args.samples, steps=steps,
                                sampler=sampler, seed=args.seed + lo + j) for j, o in enumerate(obs)]
                    for j, values in enumerate(engine.run_values(jobs)):
                        i = lo + j
                        truth, observed = cubes["truth"][i], cubes["observed"][i]
                        inside, occ = truth != UNKNOWN, truth == OCCUPIED
                        for k, t in enumerate(grid):
                            samples = values > t
                            pmm[i, k] = masked_iou(pmm_vote(observed, samples), occ, inside)
                            one[i, k] = masked_iou(samples[0], occ, inside)
                    bar.update(len(jobs))
            rows[name][kind] = {"cubes": len(pmm), "pmm": [round(float(v), 5) for v in pmm.mean(axis=0)],
                                "sample": [round(float(v), 5) for v in one.mean(axis=0)]}
            print(f"{name} {kind} ({len(pmm)} cubes): PMM-{args.samples} " + " ".join(
                f"{t:+.2f}:{v:.3f}" for t, v in zip(grid, rows[name][kind]["pmm"], strict=True)), flush=True)
    best, means = choose(rows, grid)
    card_threshold = float(engine.card.threshold)
    report = {"model": str(args.model), "model_id": engine.model_id, "samples": args.samples, "steps": steps,
              "sampler": sampler, "split": args.split, "datasets": {n: str(p) for n, p in datasets},
              "grid": list(grid), "rows": rows, "mean_pmm": means, "card_threshold": card_threshold,
              "chosen": best, "seconds": round(time.monotonic() - t0, 1), "machine": describe_machine()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=1))
    _figure(report, args.json.with_suffix(".png"))
    at_card = means.get(f"{card_threshold:+.2f}")
    print(f"chosen threshold {best:+.2f}: mean PMM-{args.samples} IoU {means[f'{best:+.2f}']:.4f}"
          + (f" (the card's {card_threshold:+.2f}: {at_card:.4f})" if at_card is not None
             else f" (the card's {card_threshold:+.2f} is not on the grid)"))
    if args.write:
        card = read_card(args.model)
        card.threshold = best
        path = write_card(args.model, type(card).from_dict(card.to_dict()))
        print(f"wrote threshold {best:+.2f} to {path}")
    return 0


def _figure(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = report["grid"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for n, (name, per) in enumerate(report["rows"].items()):
        for kind, row in per.items():  # one colour per dataset: RC solid, FC dashed
            ax.plot(grid, row["pmm"], "o-" if kind == "rc" else "s--", color=f"C{n % 10}",
                    label=f"{name} {kind.upper()}")
    ax.plot(grid, list(report["mean_pmm"].values()), "k-", lw=2.5, label="mean")
    ax.axvline(report["chosen"], color="k", ls=":", lw=1)
    ax.set_xlabel("threshold on the final clean value")
    ax.set_ylabel(f"whole-cube IoU, PMM of {report['samples']} samples")
    ax.set_title(f"{report['model_id']}: chosen {report['chosen']:+.2f} ({report['split']} split)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
