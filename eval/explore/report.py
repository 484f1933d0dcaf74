"""The exploration comparison's report: ``results.json`` (every run's summary, per-variant aggregates and
the paired comparison against sensor-only), coverage curves with 95 % bands across worlds, a top-down
picture of every run's trajectory, and ``README.md`` whose first lines state the result."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.shared.machine import describe_machine

__all__ = ["building_of", "case_name", "paired", "write_report"]

LEVEL = "80"  # the coverage level the comparison is made at (percent)


def _ci(values: list[float]) -> tuple[float, float, float]:
    """Mean and its 95 % t interval."""
    from scipy import stats

    a = np.asarray(values, dtype=np.float64)
    m = float(a.mean())
    if len(a) < 2:
        return m, math.nan, math.nan
    h = float(stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a)))
    return m, m - h, m + h


def case_name(world: str, seed: int) -> str:
    """A run's case: its world, with ``-seedN`` for seeds other than 0 (run files ``<case>-<variant>.json``)."""
    return world if seed == 0 else f"{world}-seed{seed}"


def building_of(case: str) -> str:
    """The world of a :func:`case_name`."""
    head, sep, tail = case.rpartition("-seed")
    return head if sep and tail.isdigit() else case


def paired(runs: dict[tuple[str, str], dict[str, Any]], worlds: list[str], variant: str,
           level: str = LEVEL) -> dict[str, Any]:
    """Path to ``level`` % coverage of ``variant`` against sensor-only, paired by case (world and seed,
    :func:`case_name`): each case's saving ``1 - variant / sensor`` (positive: shorter). A building's saving
    is its cases' mean; the mean over buildings has a 95 % t interval over buildings, and the worst
    building and the worst single case are named. A case counts only where both runs reached the level;
    a case where only sensor-only did fails the comparison."""
    per: dict[str, Any] = {}
    failed = []  # cases where sensor-only reached the level and the variant did not
    sensor_failed = []  # and the other way round (not in the savings either)
    for w in worlds:
        a, b = runs.get((w, "sensor")), runs.get((w, variant))
        if a is None or b is None:
            continue
        pa, pb = a["path_to"][level], b["path_to"][level]
        per[w] = {"sensor_m": pa, "variant_m": pb, "saving": None if pa is None or pb is None else 1 - pb / pa}
        if pa is not None and pb is None:
            failed.append(w)
        elif pa is None and pb is not None:
            sensor_failed.append(w)
    by_building: dict[str, list[float]] = {}
    for w, c in per.items():
        if c["saving"] is not None:
            by_building.setdefault(building_of(w), []).append(c["saving"])
    buildings = {b: float(np.mean(v)) for b, v in by_building.items()}
    out: dict[str, Any] = {"variant": variant, "level_percent": int(level), "per_world": per,
                           "per_building": buildings, "n": len(buildings),
                           "cases": sum(len(v) for v in by_building.values()), "worlds_compared": len(per),
                           "failed_worlds": failed, "sensor_failed_worlds": sensor_failed}
    if buildings:
        m, lo, hi = _ci(list(buildings.values()))
        worst = min(buildings, key=lambda b: buildings[b])
        worst_case = min((w for w in per if per[w]["saving"] is not None), key=lambda w: per[w]["saving"])
        out.update(mean_saving=m, ci95=[lo, hi], worst_world=worst, worst_saving=buildings[worst],
                   worst_case=worst_case, worst_case_saving=per[worst_case]["saving"],
                   meets_10_percent=bool(m >= 0.10 and not failed),
                   never_worse_than_5_percent=bool(min(buildings.values()) >= -0.05 and not failed))
    return out


def _curves(runs: list[dict[str, Any]], axis: str, grid: np.ndarray) -> np.ndarray:
    """Coverage of each run on ``grid`` (path metres or seconds); a stopped run keeps its last value."""
    rows = []
    for r in runs:
        x = np.asarray(r["series"][axis], dtype=np.float64)
        y = np.asarray(r["series"]["coverage"], dtype=np.float64)
        rows.append(np.interp(grid, x, y, right=y[-1]) if len(x) else np.zeros_like(grid))
    return np.asarray(rows)


def _plot_curves(by_variant: dict[str, list[dict[str, Any]]], axis: str, label: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import stats

    top = max(max(r["series"][axis][-1] for r in rs) for rs in by_variant.values() if rs)
    grid = np.linspace(0.0, top, 200)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for v, rs in by_variant.items():
        if not rs:
            continue
        c = _curves(rs, axis, grid)
        m = c.mean(axis=0)
        line = ax.plot(grid, m, label=f"{v} (n={len(rs)})")[0]
        if len(rs) > 1:
            h = stats.t.ppf(0.975, len(rs) - 1) * c.std(axis=0, ddof=1) / math.sqrt(len(rs))
            ax.fill_between(grid, np.clip(m - h, 0, 1), np.clip(m + h, 0, 1), color=line.get_color(), alpha=0.15)
    for lv in (0.5, 0.8, 0.9):
        ax.axhline(lv, color="0.8", lw=0.8, zorder=0)
    ax.set_xlabel(label)
    ax.set_ylabel("coverage (observed share of the explorable volume)")
    ax.set_ylim(0, 1)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title("mean over worlds, 95 % band")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_trajectories(world: str, runs: list[dict[str, Any]], path: Path, title: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from occdiff.eval.explore.world import explore_world

    ew = explore_world(world)
    w = ew.world
    vs = w.voxel_size
    lo = np.asarray(w.lo)
    nx, ny = w.hi[0] - w.lo[0], w.hi[1] - w.lo[1]
    k = int(math.floor(1.0 / vs))
    walls = w.occupied_block((w.lo[0], w.lo[1], k - 3), (nx, ny, 7)).any(axis=2)
    ext = [lo[0] * vs, w.hi[0] * vs, lo[1] * vs, w.hi[1] * vs]
    fig, axes = plt.subplots(1, len(runs), figsize=(3.6 * len(runs), 3.8), squeeze=False)
    for ax, r in zip(axes[0], runs, strict=True):
        ax.imshow(np.where(walls, 0.0, np.where(ew.region, 0.95, 0.75)).T, origin="lower", extent=ext, cmap="gray",
                  vmin=0, vmax=1)
        t = np.asarray(r["trajectory"])
        if len(t):
            ax.plot(t[:, 0], t[:, 1], lw=1.0, color="tab:red")
            ax.plot(t[0, 0], t[0, 1], "o", color="tab:green", ms=5)
            ax.plot(t[-1, 0], t[-1, 1], "s", color="tab:blue", ms=4)
        p80 = r["path_to"]["80"]
        ax.set_title(f"{r['variant']}: {r['path_m']:.0f} m, {100 * r['coverage_final']:.0f} %\n80 % at "
                     f"{'-' if p80 is None else f'{p80:.0f} m'}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{title or world}: trajectories (start green, end blue)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _fmt(v: Any, unit: str = "", pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if pct:
        return f"{100 * v:+.1f} %"
    return f"{v:.1f}{unit}"


def write_report(out: Path, worlds: list[str], variants: list[str], *, settings: dict[str, Any],
                 server: dict[str, Any], command: str | None, wall_s: float,
                 pictures: bool = True, seeds: tuple[int, ...] = (0,)) -> dict[str, Any]:
    """Read ``out/runs/*.json`` for ``worlds`` x ``seeds`` x ``variants`` and write the report; returns
    results.json's content (its ``worlds`` are the cases, :func:`case_name`; ``buildings`` the worlds)."""
    buildings = list(worlds)
    worlds = [case_name(w, sd) for w in buildings for sd in seeds]
    runs: dict[tuple[str, str], dict[str, Any]] = {}
    for w in worlds:
        for v in variants:
            f = out / "runs" / f"{w}-{v}.json"
            if f.is_file():
                runs[(w, v)] = json.loads(f.read_text())
    summary_keys = ("stop_reason", "poses", "path_m", "coverage_final", "path_to", "time_to_s", "collisions",
                    "dead_end_entries", "replans", "blocked_replans", "goals", "prediction_requests",
                    "predictions_merged", "plan_ms", "wall_s", "explorable_m3")
    per_run = [{"world": w, "variant": v, **{k: r[k] for k in summary_keys}} for (w, v), r in runs.items()]
    by_variant = {v: [runs[(w, v)] for w in worlds if (w, v) in runs] for v in variants}
    aggregate = {}
    for v, rs in by_variant.items():
        if not rs:
            continue
        agg: dict[str, Any] = {"runs": len(rs), "collisions": sum(r["collisions"] for r in rs)}
        for key in ("path_m", "coverage_final", "dead_end_entries", "replans", "prediction_requests", "wall_s"):
            agg[key] = float(np.mean([r[key] for r in rs]))
        for lv in ("50", "80", "90"):
            got = [r["path_to"][lv] for r in rs if r["path_to"][lv] is not None]
            agg[f"reached_{lv}"] = len(got)
            agg[f"path_to_{lv}_mean_m"] = float(np.mean(got)) if got else None
        agg["plan_ms_max"] = max(r["plan_ms"]["max"] for r in rs)
        agg["plan_ms_median"] = float(np.median([r["plan_ms"]["median"] for r in rs]))
        aggregate[v] = agg
    servers = []  # as each prediction-aware run recorded it (a report rewritten from runs/ starts no server)
    for (_, v), r in runs.items():
        desc = dict(r.get("server") or {})
        if v != "sensor" and desc.get("model"):
            m = Path(str(desc["model"]))
            desc["model"] = str(m.relative_to(Path.cwd())) if m.is_absolute() and m.is_relative_to(Path.cwd()) else str(m)
        if v != "sensor" and desc and desc not in servers:
            servers.append(desc)
    if servers:
        server = servers[0] if len(servers) == 1 else {"servers": servers}
    comparisons = {v: paired(runs, worlds, v) for v in variants if v != "sensor" and by_variant.get(v)}
    best = max((c for c in comparisons.values() if "mean_saving" in c),
               key=lambda c: (not c["failed_worlds"], c["mean_saving"]), default=None)
    complete = [w for w in worlds if all((w, v) in runs for v in variants)]
    complete_buildings = [b for b in buildings if all(case_name(b, sd) in complete for sd in seeds)]
    results = {"worlds": worlds, "worlds_complete": complete, "buildings": buildings, "seeds": list(seeds),
               "buildings_complete": complete_buildings, "variants": variants, "settings": settings,
               "server": server, "command": command, "machine": describe_machine(),
               "aggregate": aggregate, "comparisons": comparisons, "best": best, "runs": per_run,
               "report_wall_s": round(wall_s, 1)}
    (out / "results.json").write_text(json.dumps(results, indent=1))
    if pictures and runs:
        _plot_curves(by_variant, "path_m", "path length (m)", out / "coverage_vs_path.png")
        _plot_curves(by_variant, "wall_s", "wall time (s, this machine, predictions included)",
                     out / "coverage_vs_time.png")
        (out / "trajectories").mkdir(exist_ok=True)
        for w in worlds:
            rs = [runs[(w, v)] for v in variants if (w, v) in runs]
            if rs:
                _plot_trajectories(building_of(w), rs, out / "trajectories" / f"{w}.png", title=w)
    (out / "README.md").write_text(_readme(results, runs))
    return results


def _readme(res: dict[str, Any], runs: dict[tuple[str, str], dict[str, Any]]) -> str:
    worlds, variants, best = res["worlds"], res["variants"], res["best"]
    buildings, seeds, complete_buildings = res["buildings"], res["seeds"], res["buildings_complete"]
    per = "building" if len(seeds) > 1 else "world"
    collisions = sum(r["collisions"] for r in runs.values())
    lines = ["# Does prediction make the robot explore faster?", ""]
    if best is None:
        lines.append("**No result yet**: no world has both a sensor-only and a prediction-aware run that reached "
                     f"{LEVEL} % coverage.")
    else:
        verdict = ("meets" if best.get("meets_10_percent") and best.get("never_worse_than_5_percent")
                   and collisions == 0 and len(complete_buildings) >= 10 else "does not meet")
        over = (f"{best['n']} building(s), each the mean of its {len(seeds)} seeds" if len(seeds) > 1
                else f"{best['n']} world(s)")
        worst_run = (f" (worst single run {best['worst_case']} at {_fmt(best['worst_case_saving'], pct=True)})"
                     if len(seeds) > 1 and "worst_case" in best else "")
        lines.append(
            f"**Result: the best prediction-aware variant, `{best['variant']}`, reaches {LEVEL} % coverage with a "
            f"path {abs(100 * best['mean_saving']):.1f} % {'shorter' if best['mean_saving'] >= 0 else 'longer'} "
            f"than sensor-only on average (saving {_fmt(best['mean_saving'], pct=True)}, 95 % CI "
            f"{_fmt(best['ci95'][0], pct=True)} to {_fmt(best['ci95'][1], pct=True)}, paired over {over}); "
            f"worst {per} {best['worst_world']} at {_fmt(best['worst_saving'], pct=True)}{worst_run}"
            + (f"; it never reached {LEVEL} % on {', '.join(best['failed_worlds'])}, where sensor-only did"
               if best["failed_worlds"] else "") + ". "
            f"Collisions: {collisions}. This {verdict} the target (at least 10 % shorter on average, never "
            f"more than 5 % longer on any building, 0 collisions, 8 held-out buildings + env1 + env2).**")
    lines += ["", f"Worlds run with every variant{' and seed (' + ', '.join(map(str, seeds)) + ')' if len(seeds) > 1 else ''}: "
              f"{len(complete_buildings)} of {len(buildings)} ({', '.join(complete_buildings) or 'none'})."
              + ("" if len(complete_buildings) == len(buildings) else " The rest did not fit the time this comparison had: "
                 "the numbers above are partial."), ""]
    lines += ["## Paired comparison (path to 80 % coverage, saving = 1 - variant / sensor)", "",
              f"| variant | {per}s paired | mean saving | 95 % CI | worst {per} |"
              + (" worst single run |" if len(seeds) > 1 else "") + " did not reach 80 % (sensor did) |",
              "|---|---|---|---|---|" + ("---|" if len(seeds) > 1 else "") + "---|"]
    for v, c in res["comparisons"].items():
        lines.append(f"| {v} | {c['n']} | {_fmt(c.get('mean_saving'), pct=True)} | "
                     f"{_fmt((c.get('ci95') or [None])[0], pct=True)} .. {_fmt((c.get('ci95') or [None, None])[1], pct=True)} | "
                     f"{c.get('worst_world', '-')} {_fmt(c.get('worst_saving'), pct=True)} | "
                     + (f"{c.get('worst_case', '-')} {_fmt(c.get('worst_case_saving'), pct=True)} | " if len(seeds) > 1 else "")
                     + f"{', '.join(c['failed_worlds']) or 'none'} |")
    lines += ["", "## Per variant (means over runs)", "",
              "| variant | runs | path to 50 / 80 / 90 % (m; runs reaching) | final coverage | dead-end entries | "
              "replans | prediction requests | collisions | planner step median / max (ms) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for v, a in res["aggregate"].items():
        pt = " / ".join(f"{_fmt(a[f'path_to_{lv}_mean_m'])} ({a[f'reached_{lv}']})" for lv in ("50", "80", "90"))
        lines.append(f"| {v} | {a['runs']} | {pt} | {a['coverage_final']:.3f} | {a['dead_end_entries']:.1f} | "
                     f"{a['replans']:.1f} | {a['prediction_requests']:.0f} | {a['collisions']} | "
                     f"{a['plan_ms_median']:.0f} / {a['plan_ms_max']:.0f} |")
    if len(seeds) > 1:
        shown = [v for v in variants if v in res["comparisons"]]
        lines += ["", "## Per building: saving, mean over its seeds", "", "| building | " + " | ".join(shown) + " |",
                  "|---" * (len(shown) + 1) + "|"]
        for b in buildings:
            lines.append(f"| {b} | " + " | ".join(
                _fmt(res["comparisons"][v]["per_building"].get(b), pct=True) for v in shown) + " |")
    lines += ["", "## Per world: path to 80 % coverage (m)", "", "| world | " + " | ".join(variants) + " |",
              "|---" * (len(variants) + 1) + "|"]
    for w in worlds:
        cells = []
        for v in variants:
            r = runs.get((w, v))
            cells.append("not run" if r is None else _fmt(r["path_to"]["80"]) + f" ({r['stop_reason']})")
        lines.append(f"| {w} | " + " | ".join(cells) + " |")
    s = res["settings"]
    same = {v: sum(1 for w in worlds if (w, v) in runs and (w, "blocked") in runs
                   and runs[(w, v)]["trajectory"] == runs[(w, "blocked")]["trajectory"])
            for v in variants if v not in ("sensor", "blocked")}
    lines += ["", "## Caveats", "",
              (f"- One seed per world ({len(worlds)} worlds): the interval is over worlds, not over seeds; one route "
               "choice can change a world's saving by tens of percent (`--seeds` runs more)." if len(seeds) == 1 else
               f"- {len(seeds)} seeds (LiDAR noise, frontier sampling, diffusion) per building: a building's saving is "
               "the mean of its seeds'; the interval is over buildings."),
              "- The planner step's time inside these runs (table above) includes buildings larger than a "
              "40 m x 15 m floor, the in-process server's engine thread competing for the same CPU and, when no "
              "goal was left, a second try at a smaller clearance; the 200 ms target is measured on its own by "
              "`bench/explore.py` (`bench/results/explore-planner-cpu.json`)."]
    if same:
        lines.append("- Runs that drove exactly the path of `blocked`: " + ", ".join(
            f"`{v}` {n} of {len(worlds)}" for v, n in same.items()) + " (its weighting never changed which "
            "frontier ranked first there).")
    beaten = {v: c.get("sensor_failed_worlds") for v, c in res["comparisons"].items() if c.get("sensor_failed_worlds")}
    if beaten:
        lines.append(f"- Not in the savings: runs where sensor-only did not reach {LEVEL} % within the path budget and "
                     "the variant did (" + "; ".join(f"`{v}`: {', '.join(ws)}" for v, ws in beaten.items()) + ").")
    lines += ["- Settings of the planner and what the variants do are in [docs/explore.md](../../docs/explore.md), "
              "with how they were chosen."]
    lines += ["", "## Pictures", "", "- `coverage_vs_path.png`, `coverage_vs_time.png`: coverage curves, mean "
              "over worlds with a 95 % band (a run that stopped keeps its last coverage).",
              "- `trajectories/<world>.png` (`<world>-seedN.png` for seed N): each run's path, top down, over the "
              "truth's walls (for the picture only).",
              "", "## How it was run", "",
              f"- Command: `{res['command'] or 'occdiff eval explore'}` (runs are kept in `runs/`; the same command "
              "goes on where it stopped, `--report-only` rewrites this report).",
              f"- Server: {res['server']}.",
              f"- Budgets: path {s.get('budget')} m, stop at {s.get('coverage_target')} coverage; LiDAR 64 x "
              f"{s.get('columns')}; a prediction round every {s.get('predict_every')} poses (0.5 m apart): RC + up to 2 "
              f"FC cubes, {s.get('samples')} samples each, the model card's default steps; seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}.",
              "- Variants (`occdiff.client.explore.gain`): `sensor` (GBPlanner-style gain on the sensor's map), "
              "`blocked` (predicted-occupied voxels stop gain rays and block frontier-graph vertices), `expected` "
              "(also: unknown voxels weighted by their predicted probability of being free), `information` (also: "
              "plus the samples' disagreement, MapEx-style). A predicted wall is "
              + ("an unknown voxel the merged map's PMM belief calls occupied" if s.get("block_agreement") is None
                 else f"an unknown voxel at least {s.get('block_agreement')} of the newest cube's samples call occupied")
              + ". Paths are planned on observed free space only, never through voxels that are only predicted free.",
              "- Coverage: observed share of the free truth voxels 0.1-2.0 m above the floor over the part of the "
              "building the robot can reach (`occdiff.eval.explore.world`); truth is used for coverage and "
              "collisions only.",
              "- Dead-end entries: turnarounds (a move whose heading differs from the previous move's by more than "
              "135 degrees).",
              f"- Machine: {res['machine'].get('cpu', '?')} ({res['machine'].get('cpu_count', '?')} cores), "
              f"{res['machine']['platform']}, Python {res['machine']['python']}; wall time of this "
              f"invocation {res['report_wall_s']} s; the {len(runs)} runs took {sum(r['wall_s'] for r in runs.values()):.0f} s "
              "in all (each run's own wall time, summed).", ""]
    return "\n".join(lines)
