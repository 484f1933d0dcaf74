"""Held-out evaluation: any predictor against ground truth on a dataset split, per cube kind.

A predictor is ``predict_fn(observed) -> occupied``: a batch ``(B, nz, nx, ny)`` of observed ternary
cubes (uint8 UNKNOWN / FREE / OCCUPIED) in, ``(B, nz, nx, ny)`` bool predicted occupancy out.
:func:`evaluate_predictor` streams a split's shards (format: ``occdiff.sim.dataset``), feeds the
predictor and scores, for each kind (``rc`` robot-centric, ``fc`` frontier-centric, ``random``):

- ``whole``: every voxel whose truth is known (UNKNOWN truth lies outside the world, or right under
  the floor's surface, see :attr:`occdiff.sim.world.World.hide_under_floor`, and is not scored), and
  ``unobserved``: those of them the robot had not observed;
- in each: IoU / precision / recall / F1 of occupied voxels ``pooled`` over all cubes of the kind
  and the ``mean`` over cubes, plus the mean Chamfer distance (metres);
- the KID-style kernel distance (x 1000) between the set of predicted and the set of true cubes;
- the share of unknown voxels (the paper's 59.18 % RC / 70.79 % FC), FID / KID when an
  Inception file is given.

``occdiff eval heldout --data DIR [--model DIR] --json PATH`` runs the two baselines and, with
``--model``, the model through ``occdiff.server.engine`` (imported only then).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.eval.baselines import GeoParams, geometric_completion, sensor_only
from occdiff.eval.fid import SKIP_MESSAGE
from occdiff.eval.metrics import chamfer_distance, occupancy_features, polynomial_mmd
from occdiff.shared.cube import OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import DataError, GeometryError
from occdiff.shared.metrics import counts_to_metrics, per_cube_metrics
from occdiff.sim.shards import KIND_CODES, iter_shards, kind_codes, read_manifest

__all__ = [
    "PredictFn",
    "add_arguments",
    "evaluate_predictor",
    "iter_cubes",
    "load_cubes",
    "model_predictor",
    "run",
]

PredictFn = Callable[[npt.NDArray[np.uint8]], npt.NDArray[np.bool_]]

_REQUIRED = ("truth", "observed", "kind")
_KIND_NAMES = {code: name for name, code in KIND_CODES.items()}


def _manifest_geometry(data_dir: Path) -> CubeGeometry | None:
    if not (data_dir / "manifest.json").is_file():
        return None
    manifest = read_manifest(data_dir)
    try:
        return CubeGeometry.from_dict(manifest["geometry"]) if "geometry" in manifest else None
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{data_dir}/manifest.json: unreadable geometry ({exc})", field="manifest") from None


def iter_cubes(data_dir: str | Path, split: str, *, kinds: Sequence[str] = ("rc", "fc"),
               limit: int | None = None) -> Iterator[dict[str, npt.NDArray[Any]]]:
    """Stream a split's shards in file order: per shard ``{"truth", "observed", "kind"}`` of the wanted kinds.

    ``limit`` caps the cubes *per kind* (the first ones in shard order, so reruns see the same cubes).

    Raises:
        DataError: the split folder has no shards, or a shard lacks an array or mismatches shapes
        (:func:`occdiff.sim.shards.iter_shards`).
    """
    codes = kind_codes(kinds) or []
    left = {c: (limit if limit is not None else -1) for c in codes}
    for shard in iter_shards(data_dir, split, arrays=_REQUIRED, required=_REQUIRED):
        if all(v == 0 for v in left.values()):
            return
        truth, observed, kind = shard["truth"], shard["observed"], shard["kind"]
        keep = np.zeros(len(kind), dtype=bool)
        for code in left:
            idx = np.flatnonzero(kind == code)
            if left[code] >= 0:
                idx = idx[:left[code]]
                left[code] -= len(idx)
            keep[idx] = True
        if keep.any():
            yield {"truth": truth[keep], "observed": observed[keep], "kind": kind[keep]}


def load_cubes(data_dir: str | Path, split: str, *, kinds: Sequence[str] = ("rc", "fc"),
               limit: int | None = None) -> dict[str, npt.NDArray[Any]]:
    """All of :func:`iter_cubes` concatenated (mind the memory: 94 kB per cube and array)."""
    parts = list(iter_cubes(data_dir, split, kinds=kinds, limit=limit))
    if not parts:
        raise DataError(f"no cubes of kinds {list(kinds)} in {Path(data_dir) / split}", field="kinds")
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


class _KindAccumulator:
    """Running sums for one cube kind."""

    def __init__(self, voxel_size: float, keep_cubes: bool) -> None:
        self.voxel_size = voxel_size
        self.n = 0
        self.unknown = 0
        self.voxels = 0
        self.unknown_occupied = 0
        self.counts = {part: np.zeros(3, dtype=np.int64) for part in ("whole", "unobserved")}
        self.per_cube: dict[str, dict[str, list[float]]] = {
            part: {m: [] for m in ("iou", "precision", "recall", "f1", "chamfer_m")}
            for part in ("whole", "unobserved")}
        self.feats_pred: list[npt.NDArray[np.float32]] = []
        self.feats_true: list[npt.NDArray[np.float32]] = []
        self.keep_cubes = keep_cubes
        self.packed_pred: list[npt.NDArray[np.uint8]] = []
        self.packed_true: list[npt.NDArray[np.uint8]] = []
        self.seconds = 0.0

    def add(self, pred: npt.NDArray[np.bool_], truth: npt.NDArray[np.uint8],
            observed: npt.NDArray[np.uint8]) -> None:
        true_occ = truth == OCCUPIED
        inside = truth != UNKNOWN
        regions = {"whole": inside, "unobserved": inside & (observed == UNKNOWN)}
        self.n += len(pred)
        self.voxels += int(inside.sum())
        self.unknown += int(regions["unobserved"].sum())
        self.unknown_occupied += int((regions["unobserved"] & true_occ).sum())
        for part, region in regions.items():
            p, t = pred & region, true_occ & region
            tp = int(np.count_nonzero(p & t))
            self.counts[part] += (tp, int(np.count_nonzero(p)) - tp, int(np.count_nonzero(t)) - tp)
            for m, v in per_cube_metrics(pred, true_occ, region=region).items():
                self.per_cube[part][m].extend(v.tolist())
            self.per_cube[part]["chamfer_m"].extend(
                chamfer_distance(pred[i], true_occ[i], voxel_size=self.voxel_size, region=region[i])
                for i in range(len(pred)))
        self.feats_pred.append(occupancy_features(pred & inside))
        self.feats_true.append(occupancy_features(true_occ))
        if self.keep_cubes:
            self.packed_pred.append(np.packbits(pred.reshape(len(pred), -1), axis=1))
            self.packed_true.append(np.packbits(true_occ.reshape(len(pred), -1), axis=1))

    def result(self, shape: tuple[int, ...], inception: str | Path | None, seed: int) -> dict[str, Any]:
        out: dict[str, Any] = {
            "n_cubes": self.n,
            "unknown_fraction": self.unknown / self.voxels if self.voxels else 0.0,
            "unknown_occupied_fraction": self.unknown_occupied / self.unknown if self.unknown else 0.0,
            "predict_seconds": self.seconds,
        }
        for part in ("whole", "unobserved"):
            tp, fp, fn = (int(c) for c in self.counts[part])
            out[part] = {
                "pooled": {**counts_to_metrics(tp, fp, fn), "tp": tp, "fp": fp, "fn": fn},
                "mean": {m: float(np.mean(v)) if v else 0.0 for m, v in self.per_cube[part].items()
                         if m != "chamfer_m"},
                "chamfer_m": float(np.mean(self.per_cube[part]["chamfer_m"])) if self.n else 0.0,
            }
        fa, fb = np.concatenate(self.feats_pred), np.concatenate(self.feats_true)
        out["kernel_distance_x1000"] = 1000.0 * polynomial_mmd(fa, fb, seed=seed) if self.n >= 2 else None
        if not self.keep_cubes:
            out["fid"] = {"skipped": SKIP_MESSAGE}
        else:
            from occdiff.eval.fid import slice_fid_kid

            n_vox = int(np.prod(shape))

            def unpack(chunks: list[npt.NDArray[np.uint8]]) -> npt.NDArray[np.bool_]:
                bits = np.unpackbits(np.concatenate(chunks), axis=1, count=n_vox)
                return bits.view(bool).reshape((-1, *shape))

            out["fid"] = slice_fid_kid(unpack(self.packed_pred), unpack(self.packed_true),
                                       inception=inception, seed=seed)
        return out


def evaluate_predictor(predict_fn: PredictFn, data_dir: str | Path, split: str = "test",
                       kinds: Sequence[str] = ("rc", "fc"), limit: int | None = None, *,
                       batch_size: int = 32, inception: str | Path | None = None, seed: int = 0,
                       progress: bool = True) -> dict[str, Any]:
    """Score ``predict_fn`` on a split, per cube kind; the result is JSON-able.

    Args:
        predict_fn: ``(B, nz, nx, ny)`` uint8 observed -> ``(B, nz, nx, ny)`` bool occupied.
        data_dir: a dataset folder (``manifest.json``, ``{split}/shard-*.npz``).
        split: ``"train"``, ``"val"`` or ``"test"``.
        kinds: which cube kinds to score (``"rc"``, ``"fc"``, ``"random"``).
        limit: at most this many cubes per kind (the first in shard order); all when ``None``.
        batch_size: cubes per ``predict_fn`` call.
        inception: clean-fid Inception file for FID / KID; without it the ``fid`` entry says skipped.
        seed: seeds the kernel distance's subset draws.
        progress: show a progress bar (plain lines when stderr is not a terminal).

    Returns:
        ``{"data", "split", "limit", "kinds": {kind: {"n_cubes", "unknown_fraction", "whole": {...},
        "unobserved": {...}, "kernel_distance_x1000", "fid", ...}}}``.

    Raises:
        DataError: unreadable or empty data. GeometryError: the predictor returned a wrong shape/dtype.
    """
    if batch_size < 1:
        raise DataError(f"batch_size must be >= 1, got {batch_size}", field="batch_size")
    codes = {_KIND_NAMES[c]: c for c in kind_codes(kinds) or []}
    geometry = _manifest_geometry(Path(data_dir))
    voxel_size = geometry.voxel_size if geometry is not None else 0.1
    acc = {k: _KindAccumulator(voxel_size, keep_cubes=inception is not None) for k in codes}
    shape: tuple[int, ...] | None = None
    bar = None
    if progress:
        from occdiff.shared.progress import progress_bar

        bar = progress_bar(desc=f"eval {split}", unit="cube")
    try:
        for shard in iter_cubes(data_dir, split, kinds=kinds, limit=limit):
            shape = shard["truth"].shape[1:]
            for s in range(0, len(shard["truth"]), batch_size):
                truth, observed = shard["truth"][s:s + batch_size], shard["observed"][s:s + batch_size]
                kind = shard["kind"][s:s + batch_size]
                t0 = time.perf_counter()
                pred = np.asarray(predict_fn(observed))
                dt = time.perf_counter() - t0
                if pred.shape != observed.shape or pred.dtype != np.bool_:
                    raise GeometryError(f"predict_fn returned {pred.dtype} {pred.shape}, expected bool "
                                        f"{observed.shape}", field="predict_fn")
                for name, code in codes.items():
                    sel = kind == code
                    if sel.any():
                        acc[name].add(pred[sel], truth[sel], observed[sel])
                        acc[name].seconds += dt * float(sel.mean())
                if bar is not None:
                    bar.update(len(truth))
    finally:
        if bar is not None:
            bar.close()
    if shape is None:
        raise DataError(f"no cubes of kinds {list(kinds)} in {Path(data_dir) / split}", field="kinds")
    return {
        "data": str(data_dir), "split": split, "limit": limit,
        "kinds": {k: a.result(shape, inception, seed) for k, a in acc.items() if a.n},
    }


def model_predictor(model_dir: str | Path, *, steps: int | None = None, sampler: str = "ddpm", seed: int = 0,
                    device: str = "auto", threads: int | None = None, precision: str | None = None) -> PredictFn:
    """A predictor running the diffusion model of ``model_dir`` (one inpainting sample per cube);
    ``precision`` ``"fp32"`` / ``"bf16"`` (None: the engine's default for the device).

    Cube ``i`` of the run (counted across calls) gets seed ``seed + i``, so a rerun over the same cubes
    gives the same predictions. Imports ``occdiff.server.engine`` (torch) when called.
    """
    from occdiff.server.engine import Engine
    from occdiff.server.jobs import Job
    from occdiff.shared.cube import FREE

    engine = Engine.from_dir(model_dir, device=device, threads=threads, precision=precision)
    n_steps = steps if steps is not None else engine.default_steps
    counter = [0]

    def predict(observed: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
        jobs = [Job(occupied=c == OCCUPIED, free=c == FREE, n_samples=1, steps=n_steps, sampler=sampler,
                    seed=seed + counter[0] + i) for i, c in enumerate(observed)]
        counter[0] += len(jobs)
        # the engine splits the batch into U-Net calls of at most max_batch_samples rows itself
        return np.stack([r[0] for r in engine.run(jobs)]).astype(bool)

    return predict


def add_arguments(parser: argparse.ArgumentParser) -> None:
    a = parser.add_argument
    a("--data", type=Path, required=True, help="dataset folder (manifest.json, test/shard-*.npz)")
    a("--model", type=Path, default=None, help="model folder: also score the diffusion model")
    a("--json", type=Path, default=None, help="write the results here (JSON)")
    a("--split", default="test", choices=("train", "val", "test"), help="which split (default: test)")
    a("--kinds", default="rc,fc", help="comma-separated cube kinds: rc, fc, random (default: rc,fc)")
    a("--limit", type=int, default=None, help="at most N cubes per kind (default: all)")
    a("--steps", type=int, default=None, help="diffusion steps for --model (default: the card's)")
    a("--sampler", default="ddpm", help="sampler for --model: ddpm, ddim, dpmsolver (default: ddpm)")
    a("--seed", type=int, default=0, help="seed of the model's sampling and of the kernel distance")
    a("--device", default="auto", help="device for --model (default: auto)")
    a("--threads", type=int, default=None, help="CPU threads for --model (default: torch's)")
    a("--inception", type=Path, default=None,
      help="clean-fid Inception-v3 torchscript file (inception-2015-12-05.pt): also compute FID / KID")


def _summary_line(method: str, kind: str, r: dict[str, Any]) -> str:
    w, u = r["whole"]["pooled"], r["unobserved"]["pooled"]
    return (f"{method:10s} {kind:6s} {r['n_cubes']:6d}  {w['iou']:.3f} {w['precision']:.3f} {w['recall']:.3f}"
            f"  {u['iou']:.3f} {u['precision']:.3f} {u['recall']:.3f}  {r['whole']['chamfer_m']:.3f}"
            f"  {r['kernel_distance_x1000'] if r['kernel_distance_x1000'] is None else round(r['kernel_distance_x1000'], 3)}")


def run(args: argparse.Namespace) -> int:
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    methods: dict[str, PredictFn] = {
        "sensor_only": sensor_only,
        "geometric": lambda obs: geometric_completion(obs, GeoParams()),
    }
    if args.model is not None:
        methods["model"] = model_predictor(args.model, steps=args.steps, sampler=args.sampler, seed=args.seed,
                                           device=args.device, threads=args.threads)
    results: dict[str, Any] = {"geo_params": asdict(GeoParams()), "methods": {}}
    for name, fn in methods.items():
        results["methods"][name] = evaluate_predictor(fn, args.data, args.split, kinds, args.limit,
                                                      inception=args.inception, seed=args.seed)
    if args.model is not None:
        results["model"] = {"dir": str(args.model), "steps": args.steps, "sampler": args.sampler, "seed": args.seed}
    print(f"{'method':10s} {'kind':6s} {'cubes':>6s}  whole: IoU  prec   rec   unobserved: IoU prec rec  "
          f"chamfer_m  kernel_x1000")
    for name, res in results["methods"].items():
        for kind, r in res["kinds"].items():
            print(_summary_line(name, kind, r))
    first = next(iter(results["methods"].values()))["kinds"]
    fid = next(iter(first.values()))["fid"]
    if "skipped" in fid:
        print(fid["skipped"])
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
