"""Fit a model's calibration maps on held-out cubes and (with ``--write``) store them on its card.

``occdiff eval calibrate --model DIR --data DIR [--split val] [--samples 5] --json PATH [--write]`` runs the
model as the server does (its card's steps and sampler, ``--samples`` samples per cube) on the cubes of a
split and collects, on the unobserved voxels whose truth is known (what :mod:`occdiff.eval.robustness`
scores), the network's probability cube and the samples' occupied fraction beside the truth. It fits one
monotone map for each (:class:`~occdiff.shared.calibration.CalibrationMap`, isotonic over equal-width bins;
RC and FC cubes pooled, since a server does not know which kind it is sent) and writes

- ``PATH`` (JSON): both maps, the expected calibration error (10 bins) and Brier score of each before and after
  on the fit data itself (in-sample: judge the maps on other data, e.g. with ``occdiff eval robustness``,
  which scores a card's maps beside the raw values), per cube kind, the machine;
- where the data holds at least ``--min-occupied-only`` cubes with no observed free voxel (a dataset made
  with ``--occupied-only``), a second pair of maps fitted on those cubes alone
  (:data:`~occdiff.shared.calibration.OCCUPIED_ONLY`; the general maps are still fitted on every cube),
  scored in-sample on them beside the general maps;
- ``PATH`` with ``-reliability.png``: reliability diagrams before / after;
- with ``--write``: the card's ``calibration`` (``probability``, ``frequency`` and a ``fit`` record of the
  data, split, cubes, voxels, samples, steps and sampler), so the server calibrates its probability cube
  and robots that merge by frequency calibrate theirs.

Fit on data the model was not trained on and that is not the test data it will be judged on (e.g. a
validation split of worlds drawn like the training worlds).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.eval.robustness import Calibration
from occdiff.shared.calibration import OCCUPIED_ONLY, CalibrationMap, is_occupied_only
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import ConfigError

__all__ = ["add_arguments", "run"]

KINDS = ("probability", "frequency")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--model", required=True, type=Path, metavar="DIR", help="model directory")
    a("--data", required=True, type=Path, metavar="DIR", help="dataset (occdiff data generate) to fit on")
    a("--split", default="val", help="its split to fit on (default val)")
    a("--samples", type=int, default=5, help="samples per cube; the frequency map is fitted for this K (default 5)")
    a("--steps", type=int, default=None, help="diffusion steps (default: the card's)")
    a("--sampler", default=None, help="ddpm, ddim or dpmsolver (default: ddpm when the card allows it)")
    a("--limit", type=int, default=None, help="at most this many cubes per kind")
    a("--bins", type=int, default=20, help="equal-width bins of the isotonic fit (default 20)")
    a("--min-voxels", type=int, default=200, help="bins with fewer voxels are left out of the fit (default 200)")
    a("--threads", type=int, default=None, help="torch threads")
    a("--seed", type=int, default=0)
    a("--json", type=Path, required=True, help="results JSON; the reliability PNG goes beside it")
    a("--min-occupied-only", type=int, default=20, metavar="N",
      help="fit maps for cubes with no observed free voxel when the data has at least N of them (default 20; "
           "0: never)")
    a("--write", action="store_true", help="store the fitted maps on the model's card")


def run(args: argparse.Namespace) -> int:
    from occdiff.eval.heldout import load_cubes
    from occdiff.eval.robustness import predict_cubes
    from occdiff.model.devices import describe_machine
    from occdiff.model.unet import read_card, write_card
    from occdiff.server.engine import Engine
    from occdiff.shared.progress import progress_bar

    if args.samples < 2:
        raise ConfigError(f"--samples must be >= 2 to have a frequency, got {args.samples}", field="samples")
    if args.min_occupied_only < 0:
        raise ConfigError(f"--min-occupied-only must be >= 0, got {args.min_occupied_only}",
                          field="min_occupied_only")
    if not (isinstance(args.bins, int) and 2 <= args.bins <= 1000):
        raise ConfigError(f"--bins must be in [2, 1000], got {args.bins}", field="bins")
    engine = Engine.from_dir(args.model, device="cpu", threads=args.threads, max_batch_samples=20, calibrate=False)
    steps = args.steps or engine.default_steps
    sampler = args.sampler or ("ddpm" if "ddpm" in engine.samplers else engine.samplers[0])
    raw: dict[str, dict[str, list[np.ndarray]]] = {}
    n_cubes = 0
    t0 = time.monotonic()
    for kind in ("rc", "fc"):
        cubes = load_cubes(args.data, args.split, kinds=(kind,), limit=args.limit)
        raw[kind] = {"probability": [], "frequency": [], "outcome": [], "occupied_only": []}
        with progress_bar(total=len(cubes["truth"]), desc=f"calibrate {kind}", unit="cube") as bar:
            for i, masks, prob in predict_cubes(engine, cubes["observed"], samples=args.samples, steps=steps,
                                                sampler=sampler, seed=args.seed):
                truth, observed = cubes["truth"][i], cubes["observed"][i]
                unobserved = (truth != UNKNOWN) & (observed == UNKNOWN)
                y = truth[unobserved] == OCCUPIED
                values = {"probability": prob[unobserved], "frequency": masks[:, unobserved].mean(axis=0)}
                for k in KINDS:
                    raw[kind][k].append(values[k].astype(np.float32))
                raw[kind]["outcome"].append(y)
                raw[kind]["occupied_only"].append(is_occupied_only(observed == FREE))
                n_cubes += 1
                bar.update(1)
    outcome = np.concatenate([y for parts in raw.values() for y in parts["outcome"]])
    maps = {k: CalibrationMap.fit(np.concatenate([p for parts in raw.values() for p in parts[k]]), outcome,
                                  bins=args.bins, min_voxels=args.min_voxels) for k in KINDS}
    regime = {k: [p for parts in raw.values() for p, o in zip(parts[k], parts["occupied_only"], strict=True) if o]
              for k in (*KINDS, "outcome")}
    n_regime = len(regime["outcome"])
    regime_maps: dict[str, CalibrationMap] = {}
    regime_note = ""
    if args.min_occupied_only and n_regime >= args.min_occupied_only:
        y_regime = np.concatenate(regime["outcome"])
        try:
            regime_maps = {k: CalibrationMap.fit(np.concatenate(regime[k]), y_regime, bins=args.bins,
                                                 min_voxels=args.min_voxels) for k in KINDS}
        except ConfigError as exc:  # too few voxels in them: keep the general maps, say why
            regime_note = f" ({exc.message})"
    elif args.min_occupied_only:
        regime_note = f" (fewer than --min-occupied-only {args.min_occupied_only})"
    scores: dict[str, Any] = {}
    for kind, parts in raw.items():
        y = np.concatenate(parts["outcome"])
        scores[kind] = {}
        for k in KINDS:
            p = np.concatenate(parts[k])
            before, after = Calibration(), Calibration()
            before.add(p, y)
            after.add(maps[k](p), y)
            scores[kind][k] = {"before": before.result(), "after": after.result()}
    if regime_maps:
        y = np.concatenate(regime["outcome"])
        scores[OCCUPIED_ONLY] = {}
        for k in KINDS:
            p = np.concatenate(regime[k])
            cals = {"before": Calibration(), "general_map": Calibration(), "after": Calibration()}
            cals["before"].add(p, y)
            cals["general_map"].add(maps[k](p), y)
            cals["after"].add(regime_maps[k](p), y)
            scores[OCCUPIED_ONLY][k] = {when: c.result() for when, c in cals.items()}
    voxels = int(outcome.size)
    fit = {"data": str(args.data), "split": args.split, "cubes": n_cubes, "voxels": voxels,
           "samples": args.samples, "steps": steps, "sampler": sampler, "bins": args.bins,
           "min_voxels": args.min_voxels, "seed": args.seed, "occupied_only_cubes": n_regime,
           "occupied_only_maps": bool(regime_maps)}
    out_maps: dict[str, Any] = {k: m.to_dict() for k, m in maps.items()}
    if regime_maps:
        out_maps[OCCUPIED_ONLY] = {k: m.to_dict() for k, m in regime_maps.items()}
    report = {"model": str(args.model), "model_id": engine.model_id, "fit": fit, "maps": out_maps, "in_sample": scores,
              "seconds": round(time.monotonic() - t0, 1), "machine": describe_machine()}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=1))
    _figure(scores, args.json.with_suffix(""))
    for kind, per in scores.items():
        print(f"{kind}: " + ", ".join(f"{k} ECE {v['before']['ece']:.3f} -> {v['after']['ece']:.3f}, Brier "
                                      f"{v['before']['brier']:.4f} -> {v['after']['brier']:.4f}"
                                      for k, v in per.items()) + " (in-sample)")
    if not regime_maps:
        print(f"no occupied-only maps: {n_regime} cube(s) with no observed free voxel{regime_note}")
    if args.write:
        card = read_card(args.model)
        card.calibration = {**out_maps, "fit": fit}
        path = write_card(args.model, type(card).from_dict(card.to_dict()))
        print(f"wrote the calibration maps to {path}")
    return 0


def _figure(scores: dict[str, Any], stem: Path) -> None:
    """``STEM-reliability.png``: occupied frequency against predicted probability, before and after (RC,
    FC, and the occupied-only cubes under their own maps when there are some)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(KINDS), figsize=(4.5 * len(KINDS), 4), squeeze=False)
    for ax, k in zip(axes[0], KINDS, strict=True):
        for kind, colour in (("rc", "tab:blue"), ("fc", "tab:red"), (OCCUPIED_ONLY, "tab:green")):
            if kind not in scores:
                continue
            for when, style in (("before", "o:"), ("after", "s-")):
                bins = [b for b in scores[kind][k][when]["bins"] if b["voxels"]]
                name = "occupied-only, own map" if kind == OCCUPIED_ONLY else kind.upper()
                ax.plot([b["mean_p"] for b in bins], [b["freq"] for b in bins], style, color=colour,
                        label=f"{name} {when} (ECE {scores[kind][k][when]['ece']:.3f})")
        ax.plot([0, 1], [0, 1], "k:", lw=1)
        ax.set_xlabel(f"predicted probability ({k})")
        ax.set_ylabel("observed frequency of occupied")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(f"{stem}-reliability.png", dpi=110)
    plt.close(fig)
