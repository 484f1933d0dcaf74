"""The report's figures (PNG, matplotlib Agg through bare ``Figure`` objects: no display, no pyplot state).

- :func:`fig_pairwise_iou`: the paper's Fig. 7 (IoU of each prediction against every other, RC vs
  FC, as probability mass functions) beside the paper's bars, and the within-pose sample IoU;
- :func:`fig_unknown_share`: share of unknown voxels in RC and FC cubes (paper: 59.18% / 70.79%);
- :func:`fig_map_metrics`: map IoU / precision / recall over the run, BL vs OSMM vs PMM;
- :func:`fig_steps`: quality and time against step count per sampler;
- :func:`fig_table_ii`: Table II's IoU / F1 / Chamfer as bars;
- :func:`fig_examples`: Fig. 6-like renderings, sensor only vs merged (:mod:`occdiff.client.render`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.eval.paper.reference import FIG7_PMF, UNKNOWN_SHARE

__all__ = ["fig_examples", "fig_map_metrics", "fig_pairwise_iou", "fig_reliability", "fig_steps", "fig_table_ii",
           "fig_unknown_share"]

COLOURS = {"bl": "black", "geo": "#7f7f7f", "osmm": "#2b83ba", "pmm": "#d7191c"}
LABELS = {"bl": "BL (sensor only)", "geo": "GEO (geometric completion)", "osmm": "SS-OSMM", "pmm": "SS-PMM"}


def _figure(nrows: int, ncols: int, width: float, height: float) -> tuple[Any, Any]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    return fig, fig.subplots(nrows, ncols, squeeze=False)


def _save(fig: Any, path: Path, **margins: float) -> Path:
    """Lay out ``fig`` with ``margins`` (``subplots_adjust``'s arguments) and write it to ``path``."""
    fig.subplots_adjust(**margins)
    fig.savefig(path, metadata={"Software": None})  # no matplotlib version stamp: reruns give the same bytes
    return path


def fig_pairwise_iou(pairs: dict[str, dict[str, list[float]]], path: Path, *, world: str) -> Path:
    """``pairs[kind] = {"across": [...], "within": [...]}`` (see :func:`paper_tables.pairwise_iou`)."""
    fig, ax = _figure(2, 2, 10.0, 7.0)
    for j, kind in enumerate(("rc", "fc")):
        ref = FIG7_PMF[kind]
        edges = np.asarray(ref["edges"])
        for i, mode in enumerate(("across", "within")):
            a = ax[i][j]
            vals = pairs.get(kind, {}).get(mode, [])
            if mode == "across":
                a.stairs(ref["probability"], edges, color="black", lw=1.2, label="paper (real robot, env 2)")
            bins = np.linspace(0.0, 1.0, 21)
            if vals:
                w = np.full(len(vals), 1.0 / len(vals))
                a.hist(np.clip(vals, 0, 1), bins=bins, weights=w, color="#1f77b4", alpha=0.7,
                       label=f"occdiff ({len(vals)} pairs, mean {np.mean(vals):.2f})")
            what = "every prediction vs every other (Fig. 7)" if mode == "across" else "samples of one request, unobserved voxels"
            a.set_title(f"{kind.upper()}: {what}", fontsize=9)
            a.set_xlabel("IoU")
            a.set_ylabel("probability")
            a.set_xlim(0, 1)
            a.legend(fontsize=7)
            a.grid(alpha=0.3)
    fig.suptitle(f"Pairwise IoU between predictions, {world}", fontsize=10)
    return _save(fig, path, left=0.08, right=0.98, top=0.91, bottom=0.08, hspace=0.38, wspace=0.22)


def fig_unknown_share(shares: dict[str, Any], path: Path, *, worlds: Sequence[str]) -> Path:
    """Histogram of the per-cube unknown share, RC vs FC, all worlds; means and the paper's values."""
    fig, ax = _figure(1, 2, 10.0, 3.8)
    bins = np.linspace(0, 1, 26)
    for j, scope in enumerate(("all", worlds[-1] if "env2" not in worlds else "env2")):
        a = ax[0][j]
        for kind, colour in (("rc", "#1f77b4"), ("fc", "#ff7f0e")):
            cell = shares.get(scope, {}).get(kind, {})
            v = cell.get("values", [])
            if not v:
                continue
            a.hist(v, bins=bins, color=colour, alpha=0.55, label=f"{kind.upper()} (n={len(v)}, mean {np.mean(v):.1%})")
            a.axvline(float(np.mean(v)), color=colour, lw=1.5)
            a.axvline(UNKNOWN_SHARE[kind], color=colour, lw=1.5, ls="--")
        a.plot([], [], color="gray", ls="--", label="paper: RC 59.18%, FC 70.79%")
        a.set_title(f"share of unknown voxels per cube ({scope})", fontsize=9)
        a.set_xlabel("unknown share of the cube's in-world voxels")
        a.set_ylabel("cubes")
        a.legend(fontsize=7)
        a.grid(alpha=0.3)
    return _save(fig, path, left=0.07, right=0.98, top=0.9, bottom=0.15, wspace=0.22)


def fig_map_metrics(histories: dict[str, list[dict[str, Any]]], path: Path) -> Path:
    """Rows: worlds; columns: explored-region IoU, frontier-region IoU, precision and recall; BL/OSMM/PMM."""
    from occdiff.client.render import metric_series

    panels = (("explored", "iou"), ("frontier", "iou"), ("frontier", "precision"), ("frontier", "recall"))
    n = max(1, len(histories))
    fig, ax = _figure(n, len(panels), 15.0, 2.8 * n + 0.6)
    for i, (world, hist) in enumerate(histories.items()):
        for j, (region, metric) in enumerate(panels):
            a = ax[i][j]
            for method in ("bl", "osmm", "pmm"):
                xs, ys = metric_series(hist, region, method, metric)
                a.plot(xs, ys, color=COLOURS[method], ls="--" if method == "osmm" else "-", lw=1.4,
                       label=LABELS[method], marker="." if len(xs) < 30 else None)
            a.set_title(f"{world}: {metric}, {region} region", fontsize=8)
            a.set_xlabel("pose")
            a.grid(alpha=0.3)
    ax[0][0].legend(fontsize=7)
    return _save(fig, path, left=0.05, right=0.99, top=0.95, bottom=0.07, hspace=0.55, wspace=0.22)


def fig_steps(sweep: dict[str, Any], path: Path) -> Path:
    """Unobserved-part IoU (RC, FC) and seconds per sample against step count, one line per sampler."""
    fig, ax = _figure(1, 3, 14.0, 3.8)
    samplers = sorted({r["sampler"] for r in sweep["rows"]})
    names = {"ddpm": "DDPM", "ddim": "DDIM", "dpmsolver": "DPM-Solver++"}
    for s in samplers:
        rows = sorted((r for r in sweep["rows"] if r["sampler"] == s), key=lambda r: r["steps"])
        x = [r["steps"] for r in rows]
        for j, kind in enumerate(("rc", "fc")):
            y = [r[kind]["iou_unobserved"] if kind in r else np.nan for r in rows]
            ax[0][j].plot(x, y, marker="o", label=names.get(s, s))
        ax[0][2].plot(x, [r["seconds_per_sample"] for r in rows], marker="o", label=names.get(s, s))
    for j, kind in enumerate(("rc", "fc")):
        ax[0][j].set_title(f"{kind.upper()}: IoU of occupied voxels, unobserved part", fontsize=9)
        ax[0][j].set_ylabel("IoU")
        top = max((r[kind]["iou_unobserved"] for r in sweep["rows"] if kind in r), default=0.0)
        ax[0][j].set_ylim(0.0, max(0.05, 1.25 * top))  # from 0: differences of 0.005 must not look large
    ax[0][2].set_title("seconds per sample (batched, this CPU)", fontsize=9)
    for a in ax[0]:
        a.set_xlabel("diffusion steps")
        a.set_xscale("log")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    return _save(fig, path, left=0.06, right=0.99, top=0.9, bottom=0.15, wspace=0.25)


def fig_reliability(cells: dict[str, Any], path: Path) -> Path:
    """Reliability diagram of the samples' per-voxel frequency on unobserved voxels, RC and FC pooled over
    the worlds (``cells``: one world's entry of :func:`~occdiff.eval.paper.tables.calibration_cells`)."""
    fig, ax = _figure(1, 2, 9.0, 3.8)
    for kind, colour in (("rc", "tab:blue"), ("fc", "tab:red")):
        cal = cells[kind]["samples"]
        bins = [b for b in cal["bins"] if b["voxels"]]
        if bins:
            ax[0][0].plot([b["mean_p"] for b in bins], [b["freq"] for b in bins], "o-", color=colour,
                          label=f"{kind.upper()} (ECE {cal['ece']:.3f})")
            ax[0][1].bar([b["lo"] + (0.02 if kind == "fc" else -0.02) + 0.05 for b in bins],
                         [b["voxels"] for b in bins], width=0.04, color=colour, label=kind.upper())
    ax[0][0].plot([0, 1], [0, 1], "k:", lw=1)
    ax[0][0].set_xlabel("share of samples occupied (predicted probability)")
    ax[0][0].set_ylabel("observed frequency of occupied")
    ax[0][0].set_title("reliability on unobserved voxels", fontsize=9)
    ax[0][1].set_yscale("log")
    ax[0][1].set_xlabel("share of samples occupied")
    ax[0][1].set_ylabel("voxels")
    ax[0][1].set_title("voxels per bin", fontsize=9)
    for a in ax[0]:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    return _save(fig, path, left=0.08, right=0.99, top=0.9, bottom=0.15, wspace=0.3)


def fig_table_ii(table: dict[str, Any], path: Path, *, scope: str = "all") -> Path:
    """Bars of whole-cube IoU, unobserved-part IoU and Chamfer per method, RC and FC."""
    metrics = (("iou", "IoU (whole cube)"), ("iou_unobserved", "IoU (unobserved part)"), ("chamfer_m", "Chamfer [m]"))
    fig, ax = _figure(1, len(metrics), 13.0, 3.6)
    methods = ("bl", "geo", "osmm", "pmm")
    for j, (m, title) in enumerate(metrics):
        a = ax[0][j]
        for k, kind in enumerate(("rc", "fc")):
            cells = table.get(scope, {}).get(kind)
            if not cells:
                continue
            for i, meth in enumerate(methods):
                v = cells[meth][m]
                a.bar(k * (len(methods) + 1) + i, v if v is not None else 0, color=COLOURS[meth],
                      label=LABELS[meth] if k == 0 else None)
        a.set_xticks([1.5, len(methods) + 2.5], ["RC", "FC"])
        a.set_title(f"{title}, {scope}", fontsize=9)
        a.grid(alpha=0.3, axis="y")
    ax[0][0].legend(fontsize=7)
    return _save(fig, path, left=0.06, right=0.99, top=0.9, bottom=0.1, wspace=0.25)


def fig_examples(snapshots: Sequence[Any], path: Path) -> Path:
    """One row per snapshot: sensor only (oblique), merged with PMM (oblique), merged top-down with the
    trajectory (purple), the graph and frontiers (yellow) and the round's cubes (dashed)."""
    from occdiff.client.render import draw_oblique, draw_topdown

    n = max(1, len(snapshots))
    fig, ax = _figure(n, 3, 15.0, 4.6 * n + 0.4)
    for i, snap in enumerate(snapshots):
        draw_oblique(ax[i][0], snap, predicted=False)
        ax[i][0].set_title(f"{snap.title}: sensor only (BL)", fontsize=9)
        draw_oblique(ax[i][1], snap, predicted=True)
        ax[i][1].set_title(f"{snap.title}: merged with predictions (PMM), red = predicted", fontsize=9)
        draw_topdown(ax[i][2], snap, predicted=True)
        ax[i][2].set_title("top-down: trajectory, frontiers, cubes", fontsize=9)
    return _save(fig, path, left=0.04, right=0.99, top=0.96, bottom=0.04, hspace=0.15, wspace=0.12)
