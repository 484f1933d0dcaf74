"""Baselines that need no learning: the sensor-only map and a geometric completion.

Both take observed ternary cubes ``[z, x, y]`` (UNKNOWN=0, FREE=1, OCCUPIED=2), one ``(nz, nx, ny)``
or a batch ``(N, nz, nx, ny)``, and return the boolean occupied mask of the same shape.

:func:`geometric_completion` is meant as a fair, strong reference (docs/training.md, "Earlier model-type
comparison": a naive rule that copies wall profiles everywhere scores worse than the sensor alone). It only ever
turns UNKNOWN voxels occupied, never overrides an observation, and works in the cube's own axes
(cubes are axis-aligned with the map, as the buildings' walls mostly are):

1. **Floor** (and ceiling): the layer with the most "floor evidence" (observed occupied with observed
   free right above; for a ceiling, free right below) is the floor surface if it has at least
   ``floor_min_cells`` such cells. It is grown into unknown cells of that layer up to ``floor_grow``
   4-connected steps from the observed floor, ``floor_thickness`` layers deep; unless
   ``floor_through_walls``, the growth does not cross columns with observed occupied voxels above the
   floor (beyond an outer wall there is often no floor) nor cells observed free at floor level.
2. **Walls**: a column whose observed occupied voxels above the floor number at least
   ``wall_min_voxels``, reach at least ``wall_min_top`` voxels above it (furniture boxes are lower)
   and make at least ``wall_min_share`` of the column's observed voxels (noisy returns beside a wall
   do not) is a wall column. Wall lines are optionally extended along x / y by up to ``wall_extend`` voxels
   into columns with no observed free voxel (a run of ``wall_min_run`` wall columns along the axis
   first, so a wall's thickness is not mistaken for a wall across), and thickened by
   ``wall_thicken`` voxels into such columns (the hidden back of a two-voxel wall).
3. Every unknown voxel of a wall column from the floor slab's bottom to the ceiling slab's top (or
   the cube's bottom and top where none was found) becomes occupied.

:func:`tune_geometric` picks the parameters on validation cubes (coordinate-wise or full grid search
over :data:`DEFAULT_GRID`, maximising mean whole-cube IoU over the kinds present).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import DataError, GeometryError

__all__ = [
    "DEFAULT_GRID",
    "GeoParams",
    "geometric_completion",
    "sensor_only",
    "tune_geometric",
]

BoolArray = npt.NDArray[np.bool_]
TernaryArray = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class GeoParams:
    """Parameters of :func:`geometric_completion`; lengths in voxels (0.1 m by default).

    The defaults are the values tuned on a validation split (see the comment at their definition).
    """

    # Defaults tuned on data/v1 (seed 0, 50 worlds), val split (5 worlds) plus the first 25 train worlds:
    #   occdiff eval tune-geo --data data/v1 --split train,val --limit 600
    # (coordinate search, 2 passes, 32 settings, 720 RC + 720 FC cubes): mean whole-cube IoU 0.5895; RC 0.6620,
    # FC 0.5170 against sensor-only RC 0.5460, FC 0.3966. val alone (--split val --limit 200) picked
    # floor_grow 32 (val RC 0.7134, FC 0.5504), which scores 0.5706 on train against 0.5850 for 16: five
    # worlds are too few to tune on. floor_thickness 2 is a bet on unobservable slab thickness (1 or 2 voxels,
    # drawn per world): over all 40 train worlds the added layer is 47% (RC) / 38% (FC) right and raises
    # IoU from 0.591 to 0.633 (RC), 0.467 to 0.490 (FC); on data/v1's test split it is only 23-25% right.
    floor_min_cells: int = 20
    floor_grow: int = 16
    floor_thickness: int = 2
    floor_through_walls: bool = False
    ceiling: bool = False
    wall_min_voxels: int = 2
    wall_min_top: int = 6
    wall_min_share: float = 0.3
    wall_extend: int = 0
    wall_min_run: int = 4
    wall_thicken: int = 0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.type in (bool, "bool"):
                if not isinstance(v, bool):
                    raise GeometryError(f"GeoParams.{f.name} must be a bool, got {v!r}", field=f.name)
            elif f.type in (float, "float"):
                if not isinstance(v, float | int) or isinstance(v, bool) or not 0.0 <= v <= 1.0:
                    raise GeometryError(f"GeoParams.{f.name} must be a number in [0, 1], got {v!r}", field=f.name)
            elif not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise GeometryError(f"GeoParams.{f.name} must be an int >= 0, got {v!r}", field=f.name)
        if self.floor_thickness < 1:
            raise GeometryError("GeoParams.floor_thickness must be >= 1", field="floor_thickness")
        if self.wall_min_run < 1:
            raise GeometryError("GeoParams.wall_min_run must be >= 1", field="wall_min_run")


# Grid for tune_geometric: a few values per parameter, spanning "off" to "aggressive".
DEFAULT_GRID: dict[str, tuple[Any, ...]] = {
    "floor_grow": (0, 4, 8, 16, 32, 64),
    "floor_thickness": (1, 2),
    "floor_through_walls": (False, True),
    "wall_min_top": (6, 12, 16),
    "wall_min_voxels": (2, 3, 5, 10),
    "wall_min_share": (0.0, 0.3, 0.5, 0.7),
    "wall_extend": (0, 8, 32),
    "wall_thicken": (0, 1),
    "ceiling": (False, True),
}

# a ceiling must lie this far above the floor (1 m): anything lower is a table or box top
_MIN_FLOOR_TO_CEILING = 10


def _as_ternary(observed: npt.ArrayLike) -> tuple[TernaryArray, bool]:
    arr = np.asarray(observed)
    if arr.ndim not in (3, 4):
        raise GeometryError(f"observed must be a cube (nz, nx, ny) or a batch (N, nz, nx, ny), got shape "
                            f"{arr.shape}", field="observed")
    if arr.dtype != np.uint8:
        raise GeometryError(f"observed must be a uint8 ternary cube, got dtype {arr.dtype}", field="observed")
    if arr.size and arr.max() > OCCUPIED:
        raise GeometryError(f"observed values must be 0 (unknown), 1 (free) or 2 (occupied); found {arr.max()}",
                            field="observed")
    single = arr.ndim == 3
    return (arr[None] if single else arr), single


def sensor_only(observed: npt.ArrayLike) -> BoolArray:
    """The sensor-only map: occupied exactly where the robot observed occupied. Same shape as ``observed``."""
    arr, single = _as_ternary(observed)
    out: BoolArray = arr == OCCUPIED
    return out[0] if single else out


def _horizontal_surface(evidence: BoolArray, min_cells: int, offset: int) -> int | None:
    """Layer index (``+ offset``) with the most evidence cells, if it has at least ``min_cells``."""
    if evidence.shape[0] == 0:
        return None
    counts = evidence.sum(axis=(1, 2))
    z = int(np.argmax(counts))
    return z + offset if counts[z] >= max(min_cells, 1) else None


def _grow_plane(seed: BoolArray, distance: int, passable: BoolArray) -> BoolArray:
    """Cells within ``distance`` 4-connected steps of a seed cell, moving through ``passable`` cells only."""
    if not seed.any() or distance == 0:
        return seed.copy()
    from scipy.ndimage import binary_dilation, generate_binary_structure

    # iterations=0 means "until nothing changes": the whole reachable region
    steps = distance if distance < sum(seed.shape) else 0
    return np.asarray(binary_dilation(seed, structure=generate_binary_structure(2, 1), iterations=steps,
                                      mask=passable | seed))


def _extend_lines(wall: BoolArray, open_: BoolArray, length: int, min_run: int) -> BoolArray:
    """Columns reached by extending runs of ``wall`` along +x, -x, +y, -y through ``open_`` columns.

    A run of at least ``min_run`` wall columns along the scan axis arms ``length`` voxels of
    extension; it stops at the first column that is not open (observed free at wall height).
    """
    out = np.zeros_like(wall)
    if length == 0:
        return out
    for axis, flip in itertools.product((0, 1), (False, True)):
        w = wall if axis == 0 else wall.T
        o = open_ if axis == 0 else open_.T
        if flip:
            w, o = w[::-1], o[::-1]
        new = np.zeros_like(w)
        run = np.zeros(w.shape[1], dtype=np.int32)
        carry = np.zeros(w.shape[1], dtype=np.int32)
        for i in range(w.shape[0]):
            run = np.where(w[i], run + 1, 0)
            step = ~w[i] & o[i] & (carry > 0)
            new[i] = step
            carry = np.where(w[i], np.where(run >= min_run, length, 0), np.where(step, carry - 1, 0))
        if flip:
            new = new[::-1]
        out |= new if axis == 0 else new.T
    return out


def _wall_columns(occ: BoolArray, free: BoolArray, p: GeoParams) -> BoolArray:
    """Wall columns ``(nx, ny)`` from the observed layers between floor and ceiling ``(h, nx, ny)``."""
    count = occ.sum(axis=0)
    seen = count + free.sum(axis=0)
    # highest observed occupied layer, 1-based from the bottom of the slab (0: none)
    top = np.where(occ.any(axis=0), occ.shape[0] - np.argmax(occ[::-1], axis=0), 0)
    # a real wall column is mostly occupied where seen; beside a wall, noisy returns leave a few
    # occupied voxels among many free ones
    share_ok = count >= p.wall_min_share * np.maximum(seen, 1)
    wall: BoolArray = (count >= max(p.wall_min_voxels, 1)) & (top >= p.wall_min_top) & share_ok
    return wall


def _complete_one(obs: TernaryArray, p: GeoParams) -> BoolArray:
    occ: BoolArray = obs == OCCUPIED
    free: BoolArray = obs == FREE
    unk: BoolArray = obs == UNKNOWN
    nz = obs.shape[0]
    pred: BoolArray = occ.copy()

    z_floor = _horizontal_surface(occ[:-1] & free[1:], p.floor_min_cells, 0)
    z_ceil = None
    if p.ceiling:
        z_ceil = _horizontal_surface(occ[1:] & free[:-1], p.floor_min_cells, 1)
        if z_ceil is not None and z_floor is not None and z_ceil < z_floor + _MIN_FLOOR_TO_CEILING:
            z_ceil = None

    # walls first: observed walls bound the floor's growth
    lo = z_floor + 1 if z_floor is not None else 0
    hi = z_ceil if z_ceil is not None else nz
    wall = np.zeros(obs.shape[1:], dtype=bool)
    if hi > lo:
        wall = _wall_columns(occ[lo:hi], free[lo:hi], p)
        open_ = ~free[lo:hi].any(axis=0) & ~wall
        if p.wall_extend:
            wall = wall | _extend_lines(wall, open_, p.wall_extend, p.wall_min_run)
        if p.wall_thicken:
            from scipy.ndimage import binary_dilation

            wall = wall | (binary_dilation(wall, iterations=p.wall_thicken) & open_)
    barrier = occ[lo:hi].any(axis=0) if hi > lo and not p.floor_through_walls else np.zeros_like(wall)

    bottom, top = 0, nz
    for z_surf, down in ((z_floor, True), (z_ceil, False)):
        if z_surf is None:
            continue
        seed = occ[z_surf] & (free[z_surf + 1] if down else free[z_surf - 1])
        plane = _grow_plane(seed, p.floor_grow, ~barrier & ~free[z_surf])
        if down:
            bottom = max(z_surf - p.floor_thickness + 1, 0)
            layers = slice(bottom, z_surf + 1)
        else:
            top = min(z_surf + p.floor_thickness, nz)
            layers = slice(z_surf, top)
        pred[layers] |= unk[layers] & plane

    # walls stand on the floor slab and reach the ceiling slab: fill the whole height between
    pred[bottom:top] |= unk[bottom:top] & wall[None]
    return pred


def geometric_completion(observed: npt.ArrayLike, params: GeoParams | None = None) -> BoolArray:
    """Complete observed cubes with floor planes and wall columns (see the module docstring).

    Args:
        observed: uint8 ternary ``(nz, nx, ny)`` or ``(N, nz, nx, ny)``.
        params: :class:`GeoParams`; the tuned defaults when ``None``.

    Returns:
        bool occupied mask, same shape; every observed occupied voxel stays occupied and every observed
        free voxel stays free.
    """
    p = params if params is not None else GeoParams()
    arr, single = _as_ternary(observed)
    out = np.stack([_complete_one(c, p) for c in arr]) if len(arr) else np.zeros(arr.shape, dtype=bool)
    return out[0] if single else out


def _score(params: GeoParams, groups: Sequence[tuple[TernaryArray, BoolArray, BoolArray]]) -> float:
    from occdiff.shared.metrics import occupancy_metrics

    return float(np.mean([occupancy_metrics(geometric_completion(obs, params), true, region=inside)["iou"]
                          for obs, true, inside in groups]))


def tune_geometric(val_data: Mapping[str, npt.ArrayLike], *, grid: Mapping[str, Sequence[Any]] | None = None,
                   start: GeoParams | None = None, method: Literal["coordinate", "full"] = "coordinate",
                   passes: int = 2, progress: bool = False) -> tuple[GeoParams, list[dict[str, Any]]]:
    """Pick :class:`GeoParams` that maximise whole-cube IoU on validation cubes.

    The score is the mean over cube kinds present (robot-centric, frontier-centric, random) of the
    IoU of occupied voxels pooled over that kind's cubes, so RC and FC weigh alike. Voxels outside
    the world (truth UNKNOWN) are not scored, as in :func:`occdiff.eval.heldout.evaluate_predictor`.

    Args:
        val_data: ``{"observed": (N, nz, nx, ny) uint8, "truth": (N, nz, nx, ny) uint8,
            "kind": (N,) uint8 (optional)}``, as ``occdiff.sim.dataset.load_split`` returns.
        grid: parameter name -> candidate values (:data:`DEFAULT_GRID` when ``None``).
        start: where the coordinate search starts (the defaults when ``None``).
        method: ``"coordinate"``: for each parameter in turn try its values with the others fixed,
            keep the best, ``passes`` times over; ``"full"``: every combination.

    Returns:
        The best parameters and every evaluated ``{"params": dict, "score": float}``, in order.
    """
    if "observed" not in val_data or "truth" not in val_data:
        raise DataError("val_data needs 'observed' and 'truth' arrays", field="val_data")
    obs = np.asarray(val_data["observed"])
    truth = np.asarray(val_data["truth"])
    true, inside = truth == OCCUPIED, truth != UNKNOWN
    if obs.shape != true.shape or obs.ndim != 4 or len(obs) == 0:
        raise DataError(f"observed {obs.shape} and truth {true.shape} must be one non-empty (N, nz, nx, ny) shape",
                        field="val_data")
    kinds = np.asarray(val_data["kind"]) if "kind" in val_data else np.zeros(len(obs), dtype=np.uint8)
    groups = [(obs[kinds == k], true[kinds == k], inside[kinds == k]) for k in np.unique(kinds)]
    g = dict(grid if grid is not None else DEFAULT_GRID)
    known = {f.name for f in fields(GeoParams)}
    if unknown := set(g) - known:
        raise GeometryError(f"unknown GeoParams field(s) in grid: {sorted(unknown)}", field="grid")
    best = start if start is not None else GeoParams()
    history: list[dict[str, Any]] = []
    cache: dict[GeoParams, float] = {}

    def evaluate(p: GeoParams) -> float:
        if p not in cache:
            cache[p] = _score(p, groups)
            history.append({"params": asdict(p), "score": cache[p]})
        return cache[p]

    if method == "full":
        combos: list[GeoParams] = [replace(best, **dict(zip(g, vals, strict=True)))
                                   for vals in itertools.product(*g.values())]
        best = max(_progress(combos, progress, len(combos)), key=evaluate)
    elif method == "coordinate":
        total = passes * sum(len(v) for v in g.values())
        bar = _progress(None, progress, total)
        for _ in range(passes):
            for name, values in g.items():
                scored = []
                for v in values:
                    scored.append((evaluate(replace(best, **{name: v})), replace(best, **{name: v})))
                    if bar is not None:
                        bar.update(1)
                best = max(scored, key=lambda sp: sp[0])[1]
        if bar is not None:
            bar.close()
    else:
        raise GeometryError(f"method must be 'coordinate' or 'full', got {method!r}", field="method")
    evaluate(best)
    return best, history


def _progress(items: Any, enabled: bool, total: int) -> Any:
    if not enabled:
        return items
    from occdiff.shared.progress import progress_bar

    return progress_bar(items, total=total, desc="tune geometric", unit="params")
