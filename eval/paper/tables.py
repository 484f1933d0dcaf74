"""Table II, the PMM-vs-OSMM verdict, the unknown shares and Fig. 7's pairwise IoU, from scored cubes.

Input: the :class:`~occdiff.eval.paper.runs.CubeRecord` lists of the runs. Every function here is
pure and deterministic (the kernel distance's subset draws are seeded), so a rerun over the same
cubes gives the same numbers.

Conventions (as :mod:`occdiff.eval.metrics`): IoU / precision / recall / F1 of occupied voxels are
*pooled* over the cubes of a cell (counts summed, then the ratio); ``iou_mean`` is the mean of
per-cube IoU; ``chamfer_m`` the mean per-cube symmetric Chamfer distance, metres; ``kd_x1000`` the
KID-style kernel distance x 1000 between the set of evaluated cubes and the set of true cubes
(cubic-kernel MMD on pooled occupancy features). "whole" counts every in-world voxel of the cube,
"unobserved" only those the sensor had not observed (the only voxels a prediction can change).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.eval.metrics import occupancy_features, polynomial_mmd
from occdiff.eval.paper.runs import METHODS, CubeRecord
from occdiff.eval.robustness import Calibration
from occdiff.shared.cube import OCCUPIED, UNKNOWN
from occdiff.shared.metrics import counts_to_metrics

__all__ = [
    "HIGHER_IS_BETTER",
    "LOWER_IS_BETTER",
    "calibration_cells",
    "fid_cells",
    "paired_differences",
    "pairwise_iou",
    "pmf",
    "pmm_vs_osmm",
    "table_ii",
    "unknown_shares",
]

KINDS = ("rc", "fc")
HIGHER_IS_BETTER = ("iou", "precision", "recall", "f1", "iou_unobserved", "f1_unobserved")
LOWER_IS_BETTER = ("chamfer_m", "kd_x1000", "fid", "kid_x1000")


def _by_world_and_kind(cubes: Iterable[CubeRecord], worlds: Sequence[str]
                       ) -> Iterator[tuple[str, str, list[CubeRecord]]]:
    """``(world, kind, cubes)`` for every world and ``"all"`` (every world pooled), RC then FC."""
    allc = list(cubes)
    for w in [*worlds, "all"]:
        sel = [c for c in allc if w == "all" or c.world == w]
        for kind in KINDS:
            yield w, kind, [c for c in sel if c.kind == kind]


def _cell(cubes: Sequence[CubeRecord], method: str, seed: int) -> dict[str, Any]:
    whole = np.zeros(3, dtype=np.int64)
    unobs = np.zeros(3, dtype=np.int64)
    ious, chamfer = [], []
    on_free = not_newest = 0
    feats_p, feats_t = [], []
    for c in cubes:
        s = c.scores[method]
        whole += (s["whole"]["tp"], s["whole"]["fp"], s["whole"]["fn"])
        unobs += (s["unobserved"]["tp"], s["unobserved"]["fp"], s["unobserved"]["fn"])
        ious.append(counts_to_metrics(s["whole"]["tp"], s["whole"]["fp"], s["whole"]["fn"])["iou"])
        chamfer.append(s["chamfer_m"])
        on_free += s.get("occupied_on_observed_free", 0)
        not_newest += s.get("fp_not_in_newest", 0)
        inside = c.truth != UNKNOWN
        feats_p.append(occupancy_features((c.pred(method) & inside)[None])[0])
        feats_t.append(occupancy_features((c.truth == OCCUPIED)[None])[0])
    w = counts_to_metrics(*(int(v) for v in whole))
    u = counts_to_metrics(*(int(v) for v in unobs))
    kd = 1000.0 * polynomial_mmd(np.stack(feats_p), np.stack(feats_t), seed=seed) if len(cubes) >= 2 else None
    return {"n": len(cubes), "iou": w["iou"], "precision": w["precision"], "recall": w["recall"], "f1": w["f1"],
            "iou_unobserved": u["iou"], "precision_unobserved": u["precision"], "recall_unobserved": u["recall"],
            "f1_unobserved": u["f1"], "iou_mean": float(np.mean(ious)) if ious else None,
            "chamfer_m": float(np.mean(chamfer)) if chamfer else None, "kd_x1000": kd,
            "tp": int(whole[0]), "fp": int(whole[1]), "fn": int(whole[2]),
            "fp_on_observed_free": int(on_free),
            "fp_not_in_newest": int(not_newest) if method == "pmm" else None}


def table_ii(cubes: Iterable[CubeRecord], worlds: Sequence[str], *, seed: int = 0) -> dict[str, Any]:
    """``{world | "all": {kind: {method: cell}}}`` over the scored cubes (see the module docstring)."""
    out: dict[str, Any] = {w: {} for w in [*worlds, "all"]}
    for w, kind, kc in _by_world_and_kind(cubes, worlds):
        if kc:
            out[w][kind] = {m: _cell(kc, m, seed) for m in METHODS}
    return out


def fid_cells(cubes: Iterable[CubeRecord], worlds: Sequence[str], inception: str | None, *,
              seed: int = 0, progress: bool = False) -> dict[str, Any]:
    """FID / KID x 1000 per world, kind and method, or ``{"skipped": reason}`` without ``inception``.

    As the paper (clean-fid): Inception-v3 pool features of every height-slice image of the evaluated
    cubes against those of the true cubes (:mod:`occdiff.eval.fid`). The network is loaded once and each
    cube set's features computed once ("all" pools the worlds' features).
    """
    from occdiff.eval.fid import SKIP_MESSAGE, frechet_distance, inception_features, load_inception
    from occdiff.eval.metrics import height_slice_images

    if inception is None:
        return {"skipped": SKIP_MESSAGE}
    model = load_inception(inception)
    allc = list(cubes)
    feats: dict[tuple[str, str, str], npt.NDArray[np.float64]] = {}  # (world, kind, method | "truth")
    for w in worlds:
        for kind in KINDS:
            kc = [c for c in allc if c.world == w and c.kind == kind]
            if not kc:
                continue
            sets = {"truth": np.stack([c.truth == OCCUPIED for c in kc])}
            sets.update({m: np.stack([c.pred(m) & (c.truth != UNKNOWN) for c in kc]) for m in METHODS})
            for name, occ in sets.items():
                feats[(w, kind, name)] = inception_features(height_slice_images(occ), model, progress=progress)
    out: dict[str, Any] = {}
    for w in [*worlds, "all"]:
        out[w] = {}
        for kind in KINDS:
            keys = [x for x in worlds if (x, kind, "truth") in feats and (w == "all" or x == w)]
            if not keys:
                continue
            true = np.concatenate([feats[(x, kind, "truth")] for x in keys])
            out[w][kind] = {}
            for m in METHODS:
                pred = np.concatenate([feats[(x, kind, m)] for x in keys])
                if len(pred) < 2 or len(true) < 2:
                    continue
                out[w][kind][m] = {"fid": frechet_distance(pred, true),
                                   "kid_x1000": 1000.0 * polynomial_mmd(pred, true, seed=seed),
                                   "n_images_pred": len(pred), "n_images_true": len(true)}
    return out


def _relative(metric: str, osmm: float | None, pmm: float | None) -> float | None:
    """Relative gain of PMM over OSMM: increase for higher-is-better metrics, reduction for distances."""
    if osmm is None or pmm is None or osmm == 0:
        return None
    if metric in LOWER_IS_BETTER:
        return (osmm - pmm) / abs(osmm)
    return (pmm - osmm) / abs(osmm)


def pmm_vs_osmm(table: dict[str, Any], fid: dict[str, Any] | None = None) -> dict[str, Any]:
    """Per world and kind, for each metric: OSMM, PMM, the relative gain of PMM and whether PMM is better.

    The gain is the paper's measure: the relative reduction of a distance (FID, Chamfer, kernel
    distance), ``(OSMM - PMM) / OSMM``, or the relative increase of a score (IoU, F1, ...).
    """
    metrics = ("iou", "precision", "recall", "f1", "iou_unobserved", "f1_unobserved", "chamfer_m", "kd_x1000")
    out: dict[str, Any] = {}
    for w, kinds in table.items():
        out[w] = {}
        for kind, cells in kinds.items():
            row = {}
            for m in metrics:
                o, p = cells["osmm"].get(m), cells["pmm"].get(m)
                gain = _relative(m, o, p)
                row[m] = {"osmm": o, "pmm": p, "gain": gain,
                          "pmm_better": None if gain is None else bool(gain > 0)}
            if fid and "skipped" not in fid and {"osmm", "pmm"} <= set(fid.get(w, {}).get(kind, {})):
                for m in ("fid", "kid_x1000"):
                    o, p = fid[w][kind]["osmm"][m], fid[w][kind]["pmm"][m]
                    gain = _relative(m, o, p)
                    row[m] = {"osmm": o, "pmm": p, "gain": gain, "pmm_better": None if gain is None else bool(gain > 0)}
            out[w][kind] = row
    return out


def _cube_iou(c: CubeRecord, method: str, part: str) -> float:
    s = c.scores[method][part]
    return float(counts_to_metrics(s["tp"], s["fp"], s["fn"])["iou"])


def paired_differences(cubes: Iterable[CubeRecord], worlds: Sequence[str], *, seed: int = 0,
                       n_boot: int = 2000) -> dict[str, Any]:
    """PMM minus OSMM per cube (the same cube, the same samples), with a bootstrap 95% interval.

    For each world (and "all"), kind and part (``whole``, ``unobserved``): the mean per-cube IoU
    difference, its 2.5 / 97.5% bootstrap percentiles (cubes resampled with replacement, seeded), and
    how many cubes PMM wins, loses and ties. The interval is what tells a real difference from noise.
    """
    allc = list(cubes)
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    for w in [*worlds, "all"]:
        out[w] = {}
        for kind in KINDS:
            kc = [c for c in allc if (w == "all" or c.world == w) and c.kind == kind]
            if not kc:
                continue
            out[w][kind] = {}
            for part in ("whole", "unobserved"):
                d = np.array([_cube_iou(c, "pmm", part) - _cube_iou(c, "osmm", part) for c in kc])
                boots = d[rng.integers(0, len(d), size=(n_boot, len(d)))].mean(axis=1)
                lo, hi = np.percentile(boots, [2.5, 97.5])
                out[w][kind][part] = {"n": len(d), "mean": float(d.mean()), "ci95": [float(lo), float(hi)],
                                      "wins": int((d > 0).sum()), "losses": int((d < 0).sum()),
                                      "ties": int((d == 0).sum())}
    return out


def unknown_shares(cubes: Iterable[CubeRecord], worlds: Sequence[str]) -> dict[str, Any]:
    """Mean share of unknown (never observed) voxels in the in-world part of RC and FC cubes, per world."""
    out: dict[str, Any] = {w: {} for w in [*worlds, "all"]}
    for w, kind, kc in _by_world_and_kind(cubes, worlds):
        v = [c.unknown_fraction for c in kc]
        out[w][kind] = {"n": len(v), "mean": float(np.mean(v)) if v else None,
                        "median": float(np.median(v)) if v else None, "values": [round(x, 5) for x in v]}
    return out


def _iou(a: npt.NDArray[np.bool_], b: npt.NDArray[np.bool_]) -> float:
    union = int(np.count_nonzero(a | b))
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def pairwise_iou(cubes: Iterable[CubeRecord], world: str | None, kind: str) -> dict[str, list[float]]:
    """IoU between predictions, two ways:

    - ``across``: the paper's Fig. 7, every prediction (its first sample, occupied voxels of the
      whole in-world cube) against every other prediction of the run, all pairs;
    - ``within``: the samples of one request against each other, on that cube's unobserved voxels
      (how much the model's samples for one pose disagree: what PMM has to negotiate).
    """
    sel = [c for c in cubes if (world is None or c.world == world) and c.kind == kind]
    firsts = [c.sample_cubes()[0] & (c.truth != UNKNOWN) for c in sel]
    across = [_iou(firsts[i], firsts[j]) for i in range(len(firsts)) for j in range(i + 1, len(firsts))]
    within: list[float] = []
    for c in sel:
        s = c.sample_cubes()
        region = (c.observed == UNKNOWN) & (c.truth != UNKNOWN)
        for i in range(len(s)):
            for j in range(i + 1, len(s)):
                within.append(_iou(s[i] & region, s[j] & region))
    return {"across": across, "within": within}


def pmf(values: Sequence[float], edges: Sequence[float]) -> list[float]:
    """Probability mass of ``values`` in the bins ``edges`` (values outside go to the end bins)."""
    if not values:
        return [0.0] * (len(edges) - 1)
    v = np.clip(np.asarray(values, dtype=np.float64), edges[0], edges[-1])
    counts, _ = np.histogram(v, bins=np.asarray(edges, dtype=np.float64))
    probs: list[float] = (counts / counts.sum()).tolist()
    return probs


def calibration_cells(cubes: Iterable[CubeRecord], worlds: Sequence[str]) -> dict[str, Any]:
    """Calibration of the samples' per-voxel frequency on the unobserved in-world voxels, per world and
    kind (and pooled, ``"all"``): ECE over 10 bins, Brier score and the reliability bins, beside the
    Brier score of the geometric completion (a 0/1 forecast) on the same voxels."""
    out: dict[str, Any] = {w: {} for w in [*worlds, "all"]}
    for w, kind, kc in _by_world_and_kind(cubes, worlds):
        freq, geo = Calibration(), Calibration()
        n = 0
        for c in kc:
            region = (c.observed == UNKNOWN) & (c.truth != UNKNOWN)
            if not region.any():
                continue
            n += 1
            truth = c.truth[region] == OCCUPIED
            freq.add(c.sample_cubes()[:, region].mean(axis=0), truth)
            geo.add(c.pred("geo")[region].astype(np.float64), truth)
        out[w][kind] = {"cubes": n, "samples": freq.result(),
                        "geometric": {k: v for k, v in geo.result().items() if k != "bins"}}
    return out
