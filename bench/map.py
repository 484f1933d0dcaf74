"""``occdiff bench map``: the robot-side map against OctoMap (pyoctomap), side by side in one run.

Measured, medians over repeats on the same scans (OS1-64-like, 65,536 beams, box room with a door,
``max_range`` 7 m):

- inserting a scan: ours vs ``pyoctomap.OcTree.insertPointCloud`` (default ``lazy_eval=False``, and
  ``lazy_eval=True``), into maps built from the same scan sequence, alternating which goes first;
  the voxel states are checked identical (every voxel, bit-identical log-odds) at the end;
- cutting a 23 x 64 x 64 ternary cube (ours; OctoMap per-voxel ``search`` for reference);
- merging a predicted cube (PMM with 1 and 5 samples, OSMM; OctoMap per-voxel ``updateNode``);
- frontier selection on a 40 m x 15 m office floor mapped from ten corridor scans;
- ``import occdiff.client`` (fresh interpreters; wall and CPU time; torch must stay unimported).

Writes JSON (with the machine: platform, CPU count, load, numpy/numba/torch versions) and the
markdown summary ``map.md`` next to it. pyoctomap comes with the ``maps`` extra.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.bench import module_main, write_json
from occdiff.shared.machine import describe_machine

__all__ = ["add_arguments", "bench_map", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=Path("bench/results/map-cpu.json"),
                        help="where to write the results (a .md summary goes next to it)")
    parser.add_argument("--repeats", type=int, default=5, help="rounds of the scan sequence (default 5)")
    parser.add_argument("--scans", type=int, default=4, help="scans per round (default 4)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats everywhere (a smoke run)")


def _version(pkg: str) -> str | None:
    try:
        return importlib.metadata.version(pkg)
    except importlib.metadata.PackageNotFoundError:
        return None




def _machine() -> dict[str, Any]:
    m = describe_machine(("numba", "torch", "pyoctomap"))
    m["load_avg_1min_start"] = m.pop("load_avg_1min")
    return m


def _stats(ts: list[float]) -> dict[str, float]:
    ms = sorted(t * 1e3 for t in ts)
    return {"median_ms": statistics.median(ms), "min_ms": ms[0], "max_ms": ms[-1], "n": len(ms)}


def _timed(fn: Any, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def _bench_insert(scans: list[tuple[np.ndarray, np.ndarray]], repeats: int, bar: Any) -> dict[str, Any]:
    import pyoctomap

    from occdiff.client.mapping import OccupancyMap

    ours: list[float] = []
    octo: list[float] = []
    octo_lazy: list[float] = []
    last: tuple[Any, Any] = (None, None)
    for r in range(repeats):
        m, tree, lazy = OccupancyMap(0.1), pyoctomap.OcTree(0.1), pyoctomap.OcTree(0.1)
        for i, (pts, o) in enumerate(scans):
            order = ["ours", "octo", "lazy"] if (r + i) % 2 == 0 else ["lazy", "octo", "ours"]
            for name in order:  # alternate who goes first (caches, turbo, other load)
                t = time.perf_counter()
                if name == "ours":
                    m.insert_scan(pts, o, max_range=7.0)
                elif name == "octo":
                    tree.insertPointCloud(pts, o, max_range=7.0)
                else:
                    lazy.insertPointCloud(pts, o, max_range=7.0, lazy_eval=True)
                {"ours": ours, "octo": octo, "lazy": octo_lazy}[name].append(time.perf_counter() - t)
            bar.update(1)
        last = (m, tree)
    m, tree = last
    identical, n_voxels = _identical(m, tree)
    us, b, lz = _stats(ours), _stats(octo), _stats(octo_lazy)
    return {"ours": us, "pyoctomap": b, "pyoctomap_lazy_eval": lz,
            "speedup_vs_pyoctomap": b["median_ms"] / us["median_ms"],
            "speedup_vs_pyoctomap_lazy": lz["median_ms"] / us["median_ms"],
            "paired_speedup_median": statistics.median(x / y for x, y in zip(octo, ours, strict=True)),
            "identical_voxel_states": identical, "voxels_compared": n_voxels,
            "points_per_scan": int(len(scans[0][0])), "scans_per_round": len(scans), "rounds": repeats}


def _identical(m: Any, tree: Any) -> tuple[bool, int]:
    """Every voxel of the two maps, with bit-identical float32 log-odds."""
    res = tree.getResolution()
    rows = [(*leaf.getCoordinate(), leaf.getSize(), leaf.current_node.getLogOdds()) for leaf in tree.begin_leafs()]
    a = np.asarray(rows, dtype=np.float64)
    n = np.rint(a[:, 3] / res).astype(np.int64)
    base = np.floor((a[:, :3] - a[:, 3:4] / 2) / res + 0.5).astype(np.int64)
    ijk, vals = [base[n == 1]], [a[n == 1, 4]]
    for j in np.flatnonzero(n > 1):  # pruned nodes stand for n^3 voxels of one value
        g = np.stack(np.meshgrid(*(np.arange(n[j]),) * 3, indexing="ij"), -1).reshape(-1, 3)
        ijk.append(base[j] + g)
        vals.append(np.full(len(g), a[j, 4]))

    def key(v: np.ndarray) -> np.ndarray:
        v = v + (1 << 20)
        return (v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2]

    ref_k, ref_v = key(np.concatenate(ijk)), np.concatenate(vals).astype(np.float32)
    ours_ijk = m.observed_voxels()
    ours_v, _ = m.log_odds(ours_ijk, "sensor")
    ours_k = key(ours_ijk)
    oa, ob = np.argsort(ref_k), np.argsort(ours_k)
    same = np.array_equal(ref_k[oa], ours_k[ob]) and np.array_equal(ref_v[oa].view(np.int32), ours_v[ob].view(np.int32))
    return bool(same), int(len(ref_k))


def _bench_cubes(m: Any, tree: Any, center: np.ndarray, n: int, n_ref: int) -> dict[str, Any]:
    from occdiff.shared.cube import DEFAULT_GEOMETRY as g

    cube, origin = m.extract_cube(center, g)
    cut = _timed(lambda: m.extract_cube(center, g), n)
    cut_merged = _timed(lambda: m.extract_cube(center, g, view="merged"), n)
    # OctoMap reference: one search per voxel of the cube
    ijk = np.stack(np.meshgrid(np.arange(g.nx), np.arange(g.ny), np.arange(g.nz), indexing="ij"), -1).reshape(-1, 3)
    centers = (ijk + np.asarray(origin) + 0.5) * 0.1

    def octo_cut() -> None:
        thr = tree.getOccupancyThresLog()
        for c in centers:
            node = tree.search(c)
            _ = None if node is None else node.getLogOdds() >= thr

    octo_cut_t = _timed(octo_cut, n_ref)
    rng = np.random.default_rng(0)
    pred5 = rng.random((5, *g.shape)) < 0.05
    pred1 = pred5[0]
    work = m.copy()
    merge5 = _timed(lambda: work.merge(origin, g, pred5, method="pmm"), n)
    merge1 = _timed(lambda: work.merge(origin, g, pred1, method="pmm"), n)
    osmm = _timed(lambda: work.merge(origin, g, pred5, method="osmm"), n)
    unknown = (cube == 0).reshape(-1)
    flat_pred = np.transpose(pred1, (1, 2, 0)).reshape(-1)  # to the (x, y, z) order of `centers`
    unknown_xyz = np.transpose(cube == 0, (1, 2, 0)).reshape(-1)
    todo = centers[unknown_xyz]
    occ_todo = flat_pred[unknown_xyz]
    inc_o, inc_f = float(m.prediction.occupied_increment), float(m.prediction.free_increment)

    def octo_merge() -> None:
        for c, occ in zip(todo, occ_todo, strict=True):
            tree.updateNode(c, inc_o if occ else inc_f, True)

    octo_merge_t = _timed(octo_merge, n_ref)
    return {"cube_shape": list(g.shape), "unknown_voxels": int(unknown.sum()),
            "cut": _stats(cut), "cut_merged_view": _stats(cut_merged), "pyoctomap_cut_per_voxel_search": _stats(octo_cut_t),
            "merge_pmm_5_samples": _stats(merge5), "merge_pmm_1_sample": _stats(merge1), "merge_osmm": _stats(osmm),
            "pyoctomap_merge_1_sample_per_voxel_updateNode": _stats(octo_merge_t)}


def _bench_frontiers(n: int, bar: Any) -> dict[str, Any]:
    from occdiff.client.frontiers import select_frontiers
    from occdiff.client.mapping import OccupancyMap
    from occdiff.client.mapping.synthetic import office_floor

    scene = office_floor()
    m = OccupancyMap(0.1)
    xs = np.arange(2.0, 21.0, 2.0)
    for x in xs:
        o = np.array([x, 7.5, 1.0])
        m.insert_scan(scene.scan(o), o, max_range=7.0)
        bar.update(1)
    robot = np.array([xs[-1], 7.5, 1.0])
    select_frontiers(m, robot, exploration_direction=0.0)  # warm-up (kernels load from the cache)
    results = []
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        results.append(select_frontiers(m, robot, exploration_direction=0.0))
        ts.append(time.perf_counter() - t)
    r = results[-1]
    parts = {k: statistics.median(x.timings_ms[k] for x in results) for k in r.timings_ms}
    return {"floor_m": [40.0, 15.0], "scans": len(xs), "observed_voxels": m.n_observed,
            "map_memory_mb": m.store.nbytes / 1e6, "robot": robot.tolist(), "select": _stats(ts),
            "parts_median_ms": parts, "vertices": len(r.vertices), "edges": len(r.edges),
            "reachable": int(np.isfinite(r.path_length).sum()), "frontier_candidates": int(r.is_frontier.sum()),
            "frontiers": [{"position": f.position.round(2).tolist(), "exploration_gain": round(f.exploration_gain, 1),
                           "unknown_fraction": round(f.unknown_fraction, 3)} for f in r.frontiers]}


def _bench_import(n: int) -> dict[str, Any]:
    code = ("import sys, time; t = time.perf_counter(); c = time.process_time(); import occdiff.client; "
            "import occdiff.client.mapping, occdiff.client.mapping.merge, occdiff.client.frontiers; "
            "print(time.perf_counter() - t, time.process_time() - c, 'torch' in sys.modules, 'numba' in sys.modules)")
    wall, cpu, torch, numba = [], [], False, False
    for _ in range(n):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
        wall.append(float(out[0]))
        cpu.append(float(out[1]))
        torch |= out[2] == "True"
        numba |= out[3] == "True"
    return {"wall": _stats(wall), "cpu": _stats(cpu), "imports_torch": torch, "imports_numba": numba}


def bench_map(*, repeats: int = 5, n_scans: int = 4, quick: bool = False) -> dict[str, Any]:
    """Run every measurement; returns the JSON-ready record."""
    from occdiff.client.mapping import OccupancyMap
    from occdiff.client.mapping.synthetic import box_room
    from occdiff.shared.cube import DEFAULT_GEOMETRY
    from occdiff.shared.progress import progress_bar

    if quick:
        repeats = 2
    n_small, n_ref, n_front = (10, 1, 3) if quick else (50, 3, 15)
    rec: dict[str, Any] = {"benchmark": "map", "machine": _machine(), "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
    scene = box_room()
    origins = [np.array([4.3, 3.6, 1.0]) + np.array([0.41, -0.23, 0.02]) * i for i in range(n_scans)]
    scans = []
    for i, o in enumerate(origins):
        pts = scene.scan(o, noise_m=0.01, seed=i)
        scans.append((np.ascontiguousarray(pts[np.isfinite(pts).all(axis=1)]), o))
    warm = OccupancyMap(0.1)
    warm.insert_scan(scans[0][0], scans[0][1], max_range=7.0)  # compile / load the kernels before timing
    for method in ("pmm", "osmm"):
        warm.merge((0, 0, 0), DEFAULT_GEOMETRY, np.zeros(DEFAULT_GEOMETRY.shape, bool), method=method)
    warm.extract_cube(scans[0][1])
    with progress_bar(total=repeats * n_scans + 10, desc="bench map", unit="step") as bar:
        rec["insert"] = _bench_insert(scans, repeats, bar)
        import pyoctomap

        m, tree = OccupancyMap(0.1), pyoctomap.OcTree(0.1)
        for pts, o in scans:
            m.insert_scan(pts, o, max_range=7.0)
            tree.insertPointCloud(pts, o, max_range=7.0)
        rec["cubes"] = _bench_cubes(m, tree, scans[0][1], n_small, n_ref)
        rec["frontiers"] = _bench_frontiers(n_front, bar)
    rec["import"] = _bench_import(3 if quick else 7)
    rec["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    rec["targets"] = {
        "insert_speedup_>=4x_identical": rec["insert"]["speedup_vs_pyoctomap"] >= 4 and rec["insert"]["identical_voxel_states"],
        "cut_<=1ms": rec["cubes"]["cut"]["median_ms"] <= 1.0,
        "merge_<=2ms": rec["cubes"]["merge_pmm_5_samples"]["median_ms"] <= 2.0,
        "frontiers_<=100ms": rec["frontiers"]["select"]["median_ms"] <= 100.0,
        "import_<0.5s_no_torch": rec["import"]["wall"]["median_ms"] < 500 and not rec["import"]["imports_torch"],
    }
    return rec


def summary(rec: dict[str, Any]) -> str:
    i, c, f, im, mach = rec["insert"], rec["cubes"], rec["frontiers"], rec["import"], rec["machine"]
    lines = [
        "# Map benchmark (`occdiff bench map`)", "",
        f"Machine: {mach['platform']}, {mach['cpu_count']} CPUs, load average {mach['load_avg_1min_start']:.1f} at the "
        f"start and {mach['load_avg_1min_end']:.1f} at the end (shared machine); numpy {mach['numpy']}, numba "
        f"{mach['numba']}, pyoctomap {mach['pyoctomap']}. Run {rec['started']}. Medians.", "",
        "| measurement | occdiff | OctoMap (pyoctomap) | ratio |", "|---|---|---|---|",
        f"| insert one scan ({i['points_per_scan']:,} points, 7 m), {i['rounds']} x {i['scans_per_round']} scans | "
        f"{i['ours']['median_ms']:.1f} ms | {i['pyoctomap']['median_ms']:.1f} ms (lazy_eval: "
        f"{i['pyoctomap_lazy_eval']['median_ms']:.1f} ms) | {i['speedup_vs_pyoctomap']:.1f}x "
        f"({i['speedup_vs_pyoctomap_lazy']:.1f}x vs lazy; paired {i['paired_speedup_median']:.1f}x) |",
        f"| identical voxel states after the sequence | {i['identical_voxel_states']} ({i['voxels_compared']:,} voxels) | | |",
        f"| cut a {'x'.join(map(str, c['cube_shape']))} cube | {c['cut']['median_ms']:.3f} ms "
        f"(merged view {c['cut_merged_view']['median_ms']:.3f} ms) | {c['pyoctomap_cut_per_voxel_search']['median_ms']:.0f} ms "
        f"(per-voxel search) | {c['pyoctomap_cut_per_voxel_search']['median_ms'] / c['cut']['median_ms']:.0f}x |",
        f"| merge a predicted cube, PMM 5 samples | {c['merge_pmm_5_samples']['median_ms']:.3f} ms | | |",
        f"| merge, PMM 1 sample ({c['unknown_voxels']:,} unknown voxels) | {c['merge_pmm_1_sample']['median_ms']:.3f} ms | "
        f"{c['pyoctomap_merge_1_sample_per_voxel_updateNode']['median_ms']:.0f} ms (per-voxel updateNode) | "
        f"{c['pyoctomap_merge_1_sample_per_voxel_updateNode']['median_ms'] / c['merge_pmm_1_sample']['median_ms']:.0f}x |",
        f"| merge, OSMM | {c['merge_osmm']['median_ms']:.3f} ms | | |",
        f"| frontier selection, 40 m x 15 m floor ({f['vertices']} vertices, {f['edges']} edges) | "
        f"{f['select']['median_ms']:.1f} ms | | |",
        f"| `import occdiff.client` (+ mapping, merge, frontiers) | {im['wall']['median_ms']:.0f} ms wall, "
        f"{im['cpu']['median_ms']:.0f} ms CPU; torch imported: {im['imports_torch']}, numba: {im['imports_numba']} | | |",
        "", "Frontier parts (median ms): " + ", ".join(f"{k} {v:.1f}" for k, v in f["parts_median_ms"].items()), "",
        "Targets: " + ", ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in rec["targets"].items()), "",
        "Reproduce: `occdiff bench map --json bench/results/map-cpu.json` "
        "(or `python -m occdiff.bench.map --json ...`).", "",
    ]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    rec = bench_map(repeats=args.repeats, n_scans=args.scans, quick=args.quick)
    path = Path(args.json)
    write_json(path, rec, indent=2, end="\n")
    md = path.parent / "map.md"
    md.write_text(summary(rec))
    print(summary(rec))
    print(f"wrote {path} and {md}")
    return 0 if all(rec["targets"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, (__doc__ or "").splitlines()[0]))
