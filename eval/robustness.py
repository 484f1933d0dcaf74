"""Robustness, diversity and calibration of a model's samples on held-out variant datasets.

``occdiff eval robustness --data base=DIR --data rot30=DIR ... --model DIR [--model DIR] --json PATH``
scores, for each dataset (a variant of the procedural worlds: rotated, another sensor height,
occupied-only observations, coarser source maps, see :mod:`occdiff.sim.variants`) and each cube kind
(``rc`` robot-centric, ``fc`` frontier-centric):

- whole-cube IoU of occupied voxels (voxels inside the world), per cube, as a mean with its 95 %
  interval (normal approximation over cubes) and pooled: sensor-only, the geometric completion, one
  model sample, and the ``K`` samples merged as PMM merges them into a map (paper, Eq. 2, with the fixed
  0.55 / 0.45 sample probabilities: on voxels the map has not observed this is a majority vote);
  the paired per-cube difference model-minus-geometric with its interval;
- diversity where nothing was observed: the share of unobserved in-world voxels on which the ``K``
  samples disagree, and the IoU between every pair of samples there (the paper's Fig. 7);
- calibration on unobserved in-world voxels of the per-voxel sample frequency read as a probability, and
  of the model's probability cube (its first-step clean estimate, what the server returns on request),
  raw and through the card's calibration maps (a cube with no observed free voxel through the card's
  occupied-only maps where it has them, as the server and the robot apply them; ``occupied_only`` per kind
  scores those cubes alone):
  expected calibration error over 10 equal-width bins and the Brier score, beside the geometric
  completion's Brier score (its 0/1 guess read as a probability); and a reliability diagram. With the
  probability cube, PMM of one prediction (``pmm_probability``: one update by the voxel's probability)
  leaves a voxel occupied where that probability exceeds 0.5;
- the spread a calibrated sampler would show: ``K`` independent draws whose per-voxel probability is the
  calibrated one, ``p``, disagree on a voxel with probability ``1 - p^K - (1 - p)^K``; its mean over the
  unobserved voxels (``disagree_expected_<kind>``) is the disagreement to set beside the samples' own.

Pure scoring functions (:func:`score_cube`, :class:`Calibration`) take arrays; :func:`run` loads data,
runs the engine (torch, imported there) and writes JSON + PNGs.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.calibration import CalibrationMap, CardCalibration, bin_counts, is_occupied_only
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN

__all__ = ["Calibration", "add_arguments", "add_unobserved", "expected_disagreement", "interval", "masked_iou",
           "parse_data", "pmm_vote", "predict_cubes", "run", "score_calibrated", "score_cube"]

BoolArray = npt.NDArray[np.bool_]
N_BINS = 10


def pmm_vote(observed: npt.NDArray[np.uint8], samples: BoolArray, p_occupied: float = 0.55) -> BoolArray:
    """The cube PMM leaves in a map that had not observed its unknown voxels: each sample adds
    ``logit(p_occupied)`` where it predicts occupied and ``logit(1 - p_occupied)`` where free; a voxel is
    occupied when the sum is positive. Observed voxels keep the observation. ``samples`` ``(K, z, x, y)``."""
    step = math.log(p_occupied / (1.0 - p_occupied))
    votes = samples.sum(axis=0).astype(np.float64)
    log_odds = step * votes - step * (len(samples) - votes)
    return np.where(observed == OCCUPIED, True, np.where(observed == FREE, False, log_odds > 0))


def masked_iou(pred: BoolArray, truth: BoolArray, mask: BoolArray) -> float:
    """IoU of ``pred`` and ``truth`` over the voxels of ``mask`` (1 where both are empty there)."""
    p, t = pred[mask], truth[mask]
    union = np.count_nonzero(p | t)
    return float(np.count_nonzero(p & t) / union) if union else 1.0


@dataclass
class Calibration:
    """Reliability bins over voxels: counts, summed predicted probability and summed outcomes; and the
    summed squared error (Brier)."""

    n: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(N_BINS, np.int64))
    p_sum: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(N_BINS))
    y_sum: npt.NDArray[np.float64] = field(default_factory=lambda: np.zeros(N_BINS))
    sq_err: float = 0.0

    def add(self, prob: npt.ArrayLike, outcome: npt.ArrayLike) -> None:
        p = np.asarray(prob, dtype=np.float64).ravel()
        y = np.asarray(outcome, dtype=np.float64).ravel()
        n, p_sum, y_sum = bin_counts(p, y, N_BINS)
        self.n += n
        self.p_sum += p_sum
        self.y_sum += y_sum
        self.sq_err += float(np.sum((p - y) ** 2))

    def result(self) -> dict[str, Any]:
        total = int(self.n.sum())
        if total == 0:
            return {"voxels": 0, "ece": None, "brier": None, "bins": []}
        nz = self.n > 0
        gap = np.abs(self.p_sum[nz] / self.n[nz] - self.y_sum[nz] / self.n[nz])
        bins = [{"lo": i / N_BINS, "hi": (i + 1) / N_BINS, "voxels": int(self.n[i]),
                 "mean_p": float(self.p_sum[i] / self.n[i]) if self.n[i] else None,
                 "freq": float(self.y_sum[i] / self.n[i]) if self.n[i] else None} for i in range(N_BINS)]
        return {"voxels": total, "ece": float(np.sum(self.n[nz] / total * gap)), "brier": self.sq_err / total,
                "bins": bins}


def expected_disagreement(prob: npt.ArrayLike, k: int) -> float:
    """Mean over voxels of the chance that ``k`` independent draws with per-voxel probability ``prob`` of
    occupied are not unanimous: ``1 - p^k - (1 - p)^k``. 0.0 for no voxels or ``k < 2``."""
    p = np.clip(np.asarray(prob, dtype=np.float64).ravel(), 0.0, 1.0)
    if k < 2 or p.size == 0:
        return 0.0
    return float(np.mean(1.0 - p ** k - (1.0 - p) ** k))


def score_cube(truth: npt.NDArray[np.uint8], observed: npt.NDArray[np.uint8], samples: BoolArray,
               geometric: BoolArray, frequency_cal: Calibration | None = None,
               geometric_cal: Calibration | None = None, probability: npt.NDArray[np.floating[Any]] | None = None,
               probability_cal: Calibration | None = None) -> dict[str, Any]:
    """Scores of one cube (see the module docstring); ``samples`` ``(K, z, x, y)`` bool, ``geometric`` the
    geometric completion ``(z, x, y)``, ``probability`` the model's probability cube or None. Calibration
    accumulators, when given, get the unobserved voxels."""
    inside = truth != UNKNOWN
    occ = truth == OCCUPIED
    unobserved = inside & (observed == UNKNOWN)
    k = len(samples)
    out: dict[str, Any] = {
        "iou_sensor": masked_iou(observed == OCCUPIED, occ, inside),
        "iou_geometric": masked_iou(geometric, occ, inside),
        "iou_sample": masked_iou(samples[0], occ, inside),
        "iou_pmm": masked_iou(pmm_vote(observed, samples), occ, inside),
        "unobserved_share": float(np.count_nonzero(unobserved) / max(1, np.count_nonzero(inside))),
    }
    if probability is not None:
        prob_occ = np.where(observed == OCCUPIED, True, np.where(observed == FREE, False, probability > 0.5))
        out["iou_pmm_probability"] = masked_iou(prob_occ, occ, inside)
    n_un = int(np.count_nonzero(unobserved))
    if k >= 2 and n_un:
        s = samples[:, unobserved]
        votes = s.sum(axis=0)
        out["disagree"] = float(np.count_nonzero((votes > 0) & (votes < k)) / n_un)
        out["pairwise_iou"] = [masked_iou(s[a], s[b], np.ones(n_un, bool)) for a in range(k) for b in range(a + 1, k)]
    if n_un:
        freq = samples[:, unobserved].mean(axis=0)
        if frequency_cal is not None:
            frequency_cal.add(freq, occ[unobserved])
        if geometric_cal is not None:
            geometric_cal.add(geometric[unobserved].astype(np.float64), occ[unobserved])
        if probability is not None and probability_cal is not None:
            probability_cal.add(probability[unobserved], occ[unobserved])
    return out


def score_calibrated(truth: npt.NDArray[np.uint8], observed: npt.NDArray[np.uint8], samples: BoolArray,
                     probability: npt.NDArray[np.floating[Any]], maps: dict[str, CalibrationMap],
                     cals: dict[str, Calibration]) -> dict[str, Any]:
    """Scores of one cube after the card's calibration ``maps`` (``frequency`` and / or ``probability``,
    :mod:`occdiff.shared.calibration`): PMM of one update by the calibrated probability (occupied where it
    exceeds 0.5, as :func:`score_cube` reads the probability cube), ``iou_pmm_<kind>_calibrated``; the
    disagreement ``K = len(samples)`` draws at the calibrated probabilities would show on the unobserved
    voxels, ``disagree_expected_<kind>`` (:func:`expected_disagreement`); and the unobserved voxels'
    calibrated probabilities into ``cals[kind]``."""
    inside = truth != UNKNOWN
    occ = truth == OCCUPIED
    unobserved = inside & (observed == UNKNOWN)
    raw = {"frequency": samples.mean(axis=0), "probability": np.asarray(probability)}
    out: dict[str, Any] = {}
    for kind, cmap in maps.items():
        p = cmap(raw[kind])
        merged = np.where(observed == OCCUPIED, True, np.where(observed == FREE, False, p > 0.5))
        out[f"iou_pmm_{kind}_calibrated"] = masked_iou(merged, occ, inside)
        if len(samples) >= 2 and unobserved.any():
            out[f"disagree_expected_{kind}"] = expected_disagreement(p[unobserved], len(samples))
        if kind in cals and unobserved.any():
            cals[kind].add(p[unobserved], occ[unobserved])
    return out


def add_unobserved(cals: dict[str, Calibration], truth: npt.NDArray[np.uint8], observed: npt.NDArray[np.uint8],
                   samples: BoolArray, probability: npt.NDArray[np.floating[Any]],
                   maps: dict[str, CalibrationMap]) -> None:
    """Add one cube's unobserved in-world voxels to ``cals``: ``frequency`` (the samples' occupied fraction)
    and ``probability`` (the probability cube) as they are, and ``<kind>_calibrated`` through ``maps``."""
    unobserved = (truth != UNKNOWN) & (observed == UNKNOWN)
    if not unobserved.any():
        return
    y = truth[unobserved] == OCCUPIED
    raw = {"frequency": samples[:, unobserved].mean(axis=0), "probability": np.asarray(probability)[unobserved]}
    for kind, values in raw.items():
        cals[kind].add(values, y)
        if kind in maps:
            cals[f"{kind}_calibrated"].add(maps[kind](values), y)


def predict_cubes(engine: Any, observed: npt.NDArray[np.uint8], *, samples: int, steps: int, sampler: str,
                  seed: int = 0, chunk: int = 4) -> Iterator[tuple[int, BoolArray, npt.NDArray[np.float32]]]:
    """Run ``engine`` (:class:`~occdiff.server.engine.Engine`) on ternary cubes ``(N, z, x, y)``,
    ``chunk`` jobs per batch, cube ``i`` seeded ``seed + i``: yields ``(i, samples (K, z, x, y) bool,
    probability cube)``."""
    from occdiff.server.jobs import Job

    for lo in range(0, len(observed), chunk):
        obs = observed[lo:lo + chunk]
        jobs = [Job(occupied=o == OCCUPIED, free=o == FREE, n_samples=samples, steps=steps, sampler=sampler,
                    seed=seed + lo + i, probability=True) for i, o in enumerate(obs)]
        for i, (masks, prob) in enumerate(engine.run_with_probability(jobs)):
            assert prob is not None  # every job asked for it
            yield lo + i, masks, prob


def aligned_predictions(engine: Any, observed: npt.NDArray[np.uint8], *, samples: int, steps: int, sampler: str,
                        seed: int = 0, min_yaw_deg: float = 2.0
                        ) -> Iterator[tuple[int, BoolArray, npt.NDArray[np.float32], float]]:
    """As :func:`predict_cubes`, with each cube first turned to its walls (:mod:`occdiff.eval.aligned`):
    the prediction on the turned observation, turned back, and where the turned cube does not reach (its
    corners) the prediction on the cube as it is; observed voxels keep the observation. Cubes whose walls
    lie within ``min_yaw_deg`` of the axes are predicted as they are. Yields ``(i, samples, probability,
    yaw in degrees)``."""
    from occdiff.eval.aligned import dominant_yaw, reached, turn

    yaws = [dominant_yaw(o) for o in observed]
    yaws = [y if abs(math.degrees(y)) >= min_yaw_deg else 0.0 for y in yaws]
    moved = [i for i, y in enumerate(yaws) if y != 0.0]
    turned = np.stack([turn(observed[i], -yaws[i], UNKNOWN) for i in moved]) if moved else None
    by_turn: dict[int, tuple[BoolArray, npt.NDArray[np.float32]]] = {}
    if turned is not None:
        for k, masks, prob in predict_cubes(engine, turned, samples=samples, steps=steps, sampler=sampler,
                                            seed=seed):
            by_turn[moved[k]] = masks, prob
    for i, masks, prob in predict_cubes(engine, observed, samples=samples, steps=steps, sampler=sampler, seed=seed):
        if i in by_turn:
            t_masks, t_prob = by_turn[i]
            cover = reached(observed.shape[-2:], -yaws[i])
            obs = observed[i]
            back_m = np.where(cover, turn(t_masks, yaws[i], False), masks)
            back_p = np.where(cover, turn(t_prob, yaws[i], np.float32(0.0)), prob).astype(np.float32)
            masks = np.where(obs == OCCUPIED, True, np.where(obs == FREE, False, back_m))
            prob = np.where(obs == OCCUPIED, np.float32(1.0), np.where(obs == FREE, np.float32(0.0), back_p))
        yield i, masks, prob, math.degrees(yaws[i])


def interval(values: list[float]) -> dict[str, float | int | None]:
    """Mean and 95 % interval (normal approximation) of per-cube values."""
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if len(v) == 0:
        return {"n": 0, "mean": None, "lo": None, "hi": None}
    half = 1.96 * float(v.std(ddof=1)) / math.sqrt(len(v)) if len(v) > 1 else 0.0
    m = float(v.mean())
    return {"n": int(len(v)), "mean": round(m, 4), "lo": round(m - half, 4), "hi": round(m + half, 4)}


def summarise(cubes: list[dict[str, Any]], freq_cal: Calibration, geo_cal: Calibration,
              prob_cal: Calibration | None = None,
              calibrated: dict[str, Calibration] | None = None) -> dict[str, Any]:
    """Per-kind summary of :func:`score_cube` (and :func:`score_calibrated`) results."""
    out: dict[str, Any] = {"cubes": len(cubes)}
    for key in ("iou_sensor", "iou_geometric", "iou_sample", "iou_pmm", "iou_pmm_probability", "disagree",
                "unobserved_share") + tuple(f"iou_pmm_{k}_calibrated" for k in (calibrated or {})) \
            + tuple(f"disagree_expected_{k}" for k in (calibrated or {})):
        out[key] = interval([c.get(key) for c in cubes])
    out["pmm_minus_geometric"] = interval([c["iou_pmm"] - c["iou_geometric"] for c in cubes])
    out["pmm_minus_sensor"] = interval([c["iou_pmm"] - c["iou_sensor"] for c in cubes])
    pairs = [p for c in cubes for p in c.get("pairwise_iou", [])]
    out["pairwise_iou"] = {"median": float(np.median(pairs)) if pairs else None,
                           "q10": float(np.quantile(pairs, 0.1)) if pairs else None,
                           "q90": float(np.quantile(pairs, 0.9)) if pairs else None, "values": pairs}
    out["calibration_frequency"] = freq_cal.result()
    out["calibration_geometric"] = {k: v for k, v in geo_cal.result().items() if k != "bins"}
    if prob_cal is not None:
        out["calibration_probability"] = prob_cal.result()
    for kind, cal in (calibrated or {}).items():
        out[f"calibration_{kind}_calibrated"] = cal.result()
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--data", action="append", required=True, metavar="NAME=DIR",
      help="a variant dataset to score (its --split), repeatable")
    a("--split", default="test", choices=("test", "val", "train"),
      help="which split of each dataset to score (default test; val to choose between models or checkpoints "
           "without looking at the test buildings)")
    a("--model", action="append", required=True, metavar="DIR", help="model directory, repeatable (side by side)")
    a("--samples", type=int, default=5, help="samples per cube, merged as PMM merges them (default 5)")
    a("--steps", type=int, default=None, help="diffusion steps (default: the model card's)")
    a("--sampler", default=None, help="ddpm, ddim or dpmsolver (default: the card's default sampler, else ddpm)")
    a("--limit", type=int, default=None, help="at most this many cubes per kind and dataset")
    a("--threads", type=int, default=None, help="torch threads")
    a("--seed", type=int, default=0)
    a("--align", action="store_true",
      help="turn each cube to its walls' direction before predicting and the prediction back (occdiff.eval.aligned)")
    a("--symmetry", choices=("card", "on", "off"), default="card",
      help="predict each sample under its own turn or mirror of the cube and turn it back: as the model card "
           "says (default), or on / off for every model")
    a("--json", type=Path, required=True, help="results JSON; the PNGs go beside it")


def parse_data(items: list[str]) -> list[tuple[str, Path]]:
    """``--data NAME=DIR`` values as ``(name, path)``; raises :class:`ConfigError` for a bad one."""
    from occdiff.shared.errors import ConfigError

    out = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise ConfigError(f"--data must be NAME=DIR, got {item!r}", field="data")
        if not Path(path).is_dir():
            raise ConfigError(f"--data {name}: {path} is not a directory", field="data")
        out.append((name, Path(path)))
    return out


def run(args: argparse.Namespace) -> int:
    from occdiff.eval.baselines import geometric_completion
    from occdiff.eval.heldout import load_cubes
    from occdiff.model.devices import describe_machine
    from occdiff.server.engine import Engine

    datasets = parse_data(args.data)
    if args.samples < 1:
        from occdiff.shared.errors import ConfigError

        raise ConfigError(f"--samples must be >= 1, got {args.samples}", field="samples")
    report: dict[str, Any] = {"samples": args.samples, "models": {}, "datasets": {n: str(p) for n, p in datasets},
                              "split": args.split, "align": bool(args.align),
                              "symmetry": args.symmetry}
    t_start = time.monotonic()
    for model_dir in args.model:
        # the network's own probability cube; the card's calibration maps are applied here, beside it
        engine = Engine.from_dir(model_dir, device="cpu", threads=args.threads, max_batch_samples=20, calibrate=False,
                                 symmetry=None if args.symmetry == "card" else args.symmetry == "on")
        card_maps = CardCalibration.from_dict(engine.card.calibration)
        maps = card_maps.maps  # the kinds scored; a cube with no observed free voxel takes its regime's map
        steps = args.steps or engine.default_steps
        sampler = args.sampler or ("ddpm" if "ddpm" in engine.samplers else engine.samplers[0])
        entry: dict[str, Any] = {"model_id": engine.model_id, "steps": steps, "sampler": sampler, "variants": {},
                                 "symmetry": engine.symmetry,
                                 "calibration": engine.card.calibration.get("fit")}
        for name, path in datasets:
            per_kind: dict[str, Any] = {}
            for kind in ("rc", "fc"):
                cubes = load_cubes(path, args.split, kinds=(kind,), limit=args.limit)
                freq_cal, geo_cal, prob_cal = Calibration(), Calibration(), Calibration()
                cals = {k: Calibration() for k in maps}
                oo_cals = {n: Calibration() for n in ("frequency", "probability", *(f"{k}_calibrated" for k in maps))}
                n_oo = 0
                scores = []
                t0 = time.monotonic()
                geo = geometric_completion(cubes["observed"])
                yaws: list[float] = []
                for i, masks, prob, yaw in _predictions(engine, cubes["observed"], args, steps, sampler):
                    yaws.append(round(yaw, 2))
                    scores.append(score_cube(cubes["truth"][i], cubes["observed"][i], masks, geo[i], freq_cal,
                                             geo_cal, prob, prob_cal))
                    obs = cubes["observed"][i]
                    occupied_only = is_occupied_only(obs == FREE)
                    cube_maps = {k: card_maps.get(k, occupied_only=occupied_only) or m for k, m in maps.items()}
                    scores[-1].update(score_calibrated(cubes["truth"][i], obs, masks, prob, cube_maps, cals))
                    if occupied_only:
                        n_oo += 1
                        add_unobserved(oo_cals, cubes["truth"][i], obs, masks, prob, cube_maps)
                per_kind[kind] = summarise(scores, freq_cal, geo_cal, prob_cal, cals)
                if n_oo:
                    per_kind[kind]["occupied_only"] = {
                        "cubes": n_oo, **{f"calibration_{n}": {k: v for k, v in c.result().items() if k != "bins"}
                                          for n, c in oo_cals.items()}}
                if args.align:
                    per_kind[kind]["align_yaw_deg"] = yaws
                per_kind[kind]["seconds"] = round(time.monotonic() - t0, 1)
                s = per_kind[kind]
                print(f"{engine.model_id} {name} {kind}: sensor {s['iou_sensor']['mean']:.3f} geo "
                      f"{s['iou_geometric']['mean']:.3f} sample {s['iou_sample']['mean']:.3f} pmm{args.samples} "
                      f"{s['iou_pmm']['mean']:.3f} [{s['pmm_minus_geometric']['lo']:+.3f}, "
                      f"{s['pmm_minus_geometric']['hi']:+.3f}] disagree {s['disagree']['mean'] or 0:.3f} "
                      f"ECE {s['calibration_frequency']['ece'] or 0:.3f} / p-cube ECE "
                      f"{s['calibration_probability']['ece'] or 0:.3f} pmm-p {s['iou_pmm_probability']['mean']:.3f}"
                      + "".join(f" | calibrated {k}: ECE {s[f'calibration_{k}_calibrated']['ece'] or 0:.3f} pmm "
                                f"{s[f'iou_pmm_{k}_calibrated']['mean']:.3f} disagree at it "
                                f"{s[f'disagree_expected_{k}']['mean'] or 0:.3f}" for k in maps),
                      flush=True)
            entry["variants"][name] = per_kind
        report["models"][str(model_dir)] = entry
    report["seconds"] = round(time.monotonic() - t_start, 1)
    report["machine"] = describe_machine()
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=1))
    _figures(report, args.json.with_suffix(""))
    return 0


def _predictions(engine: Any, observed: npt.NDArray[np.uint8], args: argparse.Namespace, steps: int,
                 sampler: str) -> Iterator[tuple[int, BoolArray, npt.NDArray[np.float32], float]]:
    if args.align:
        yield from aligned_predictions(engine, observed, samples=args.samples, steps=steps, sampler=sampler,
                                       seed=args.seed)
        return
    for i, masks, prob in predict_cubes(engine, observed, samples=args.samples, steps=steps, sampler=sampler,
                                        seed=args.seed):
        yield i, masks, prob, 0.0


def _figures(report: dict[str, Any], stem: Path) -> None:
    """``STEM-reliability.png`` (frequency vs predicted probability, pooled over variants) and
    ``STEM-pairwise.png`` (pairwise IoU of samples, RC vs FC, per model)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = report["models"]
    fig, axes = plt.subplots(1, len(models), figsize=(4.5 * len(models), 4), squeeze=False)
    for ax, entry in zip(axes[0], models.values(), strict=True):
        for kind, colour in (("rc", "tab:blue"), ("fc", "tab:red")):
            n, p, y = np.zeros(N_BINS), np.zeros(N_BINS), np.zeros(N_BINS)
            for v in entry["variants"].values():
                for i, b in enumerate(v[kind]["calibration_frequency"]["bins"]):
                    if b["voxels"]:
                        n[i] += b["voxels"]
                        p[i] += b["mean_p"] * b["voxels"]
                        y[i] += b["freq"] * b["voxels"]
            ok = n > 0
            ax.plot(p[ok] / n[ok], y[ok] / n[ok], "o-", color=colour, label=kind.upper())
        ax.plot([0, 1], [0, 1], "k:", lw=1)
        ax.set_xlabel("sample frequency (predicted probability)")
        ax.set_ylabel("observed frequency of occupied")
        ax.set_title(f"{entry['model_id']} ({entry['steps']} {entry['sampler']} steps)", fontsize=9)
        ax.legend()
    fig.tight_layout()
    fig.savefig(f"{stem}-reliability.png", dpi=110)
    plt.close(fig)
    fig, axes = plt.subplots(1, len(models), figsize=(4.5 * len(models), 3.5), squeeze=False)
    for ax, (_, entry) in zip(axes[0], models.items(), strict=True):
        for kind, colour in (("rc", "tab:blue"), ("fc", "tab:red")):
            vals = [x for v in entry["variants"].values() for x in v[kind]["pairwise_iou"]["values"]]
            if vals:
                ax.hist(vals, bins=np.linspace(0, 1, 41), alpha=0.55, color=colour, label=kind.upper(), density=True)
        ax.set_xlabel("IoU between two samples (unobserved voxels)")
        ax.set_title(entry["model_id"], fontsize=9)
        ax.legend()
    fig.tight_layout()
    fig.savefig(f"{stem}-pairwise.png", dpi=110)
    plt.close(fig)
