"""Training and evaluation cubes from simulated runs through procedural buildings, stored as shards.

Per world the simulated robot drives its trajectory (:mod:`occdiff.sim.trajectory`), scanning with the
OS1-64-like LiDAR at every pose and accumulating what it saw (:mod:`occdiff.sim.observe`). Cubes:

- kind 0, robot-centric (RC): centred on the sensor at a pose; ``observed`` = the map after that pose's scan
  (about 60% unknown, cf. the paper's 59%);
- kind 1, frontier-centric (FC): centred 3-5 m from the robot on a point of observed free space at sensor
  height whose cube is the most unknown (a GBPlanner-like frontier vertex; ~70-75% unknown, paper 71%);
- kind 2, random free-space points anywhere in the building (any room, closed ones too) at a sensor
  height of 0.9-1.1 m; ``observed`` = the map after the whole run (often all unknown).

The directory layout, the cube kinds and the one shard reader are :mod:`occdiff.sim.shards`.

Splits are by world: world ids ``0 .. n_train-1`` train, then val, then test; world id ``w`` is the
procedural building ``make_world(seed * 1_000_000 + w)``, so test buildings never appear in training.

Readers: :func:`load_split` (over :func:`occdiff.sim.shards.iter_shards`); :func:`augment` applies x-y 90° rotations and flips
(apply the same ``k, flip`` to truth and observed).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, UNKNOWN, CubeGeometry
from occdiff.shared.errors import DataError
from occdiff.sim.buildings import GENERATOR_VERSION, TRUTH_VERSION, make_world
from occdiff.sim.lidar import Lidar
from occdiff.sim.observe import Observer
from occdiff.sim.shards import ARRAYS, FORMAT, KIND_CODES, SPLITS, iter_shards, kind_codes
from occdiff.sim.trajectory import trajectory
from occdiff.sim.variants import (
    MAX_SHEAR_DEG,
    drop_returns,
    glass_panes,
    glass_returns,
    mislocalise,
    occupied_only,
    pose_error,
    resample_world,
    rotate_world,
    shear_world,
)

__all__ = [
    "DatasetParams",
    "augment",
    "generate",
    "load_split",
    "split_world_ids",
    "world_cubes",
    "world_seed",
    "write_shard",
]



@dataclass(frozen=True)
class DatasetParams:
    """How cubes are made. Fractions of ``cubes_per_world``: RC ``rc_fraction``, FC ``fc_fraction``, the rest
    random free-space points. ``max_poses`` caps the poses driven per world (the start of its tour)."""

    cubes_per_world: int = 60
    rc_fraction: float = 0.4
    fc_fraction: float = 0.4
    max_poses: int = 100
    fc_min_dist: float = 3.0
    fc_max_dist: float = 5.0
    fc_candidates: int = 48
    lidar_columns: int = 1024
    max_range: float = 7.0
    range_noise: float = 0.02
    # robustness by construction (occdiff.sim.variants); each (lo, hi) is drawn uniformly per world
    yaw_deg: tuple[float, float] = (0.0, 0.0)
    shear_deg: tuple[float, float] = (0.0, 0.0)  # non-Manhattan corners (occdiff.sim.variants.shear_world)
    sensor_height: tuple[float, float] = (0.9, 1.1)
    source_voxel: tuple[float, float] = (0.1, 0.1)
    dropout: tuple[float, float] = (0.0, 0.0)
    glass: tuple[float, float] = (0.0, 0.0)  # share of wall panes that are windows (occdiff.sim.variants.glass_panes)
    occupied_only: float = 0.0  # fraction of cubes whose observation loses its free space
    # localisation error per scan (occdiff.sim.variants.pose_error): shift std, metres, and heading std, degrees
    pose_noise: tuple[float, float] = (0.0, 0.0)
    angle_noise: tuple[float, float] = (0.0, 0.0)
    # cut every cube as if the sensor stood this many metres above the floor (the cube's centre at the floor's
    # surface plus this), whatever its real height; None: around the sensor (or the frontier at its height)
    cube_anchor_height: float | None = None
    geometry: tuple[tuple[int, int, int], float, float] = (DEFAULT_GEOMETRY.shape, DEFAULT_GEOMETRY.voxel_size,
                                                           DEFAULT_GEOMETRY.z_below)

    def __post_init__(self) -> None:
        if self.cubes_per_world < 1:
            raise DataError(f"cubes_per_world must be >= 1, got {self.cubes_per_world}")
        if not (0 <= self.rc_fraction and 0 <= self.fc_fraction and self.rc_fraction + self.fc_fraction <= 1):
            raise DataError(f"rc_fraction + fc_fraction must lie in [0, 1], got {self.rc_fraction}, {self.fc_fraction}")
        if self.max_poses < 2:
            raise DataError(f"max_poses must be >= 2, got {self.max_poses}")
        if not (0 < self.fc_min_dist <= self.fc_max_dist):
            raise DataError(f"need 0 < fc_min_dist <= fc_max_dist, got {self.fc_min_dist}, {self.fc_max_dist}")
        for name, lo, hi in (("yaw_deg", -360.0, 360.0), ("shear_deg", -MAX_SHEAR_DEG, MAX_SHEAR_DEG),
                             ("sensor_height", 0.1, 2.5), ("source_voxel", 0.025, 0.4),
                             ("dropout", 0.0, 0.95), ("glass", 0.0, 1.0), ("pose_noise", 0.0, 0.5),
                             ("angle_noise", 0.0, 10.0)):
            a, b = getattr(self, name)
            if not (lo <= a <= b <= hi):
                raise DataError(f"{name} must be a range (low, high) with {lo:g} <= low <= high <= {hi:g}, "
                                f"got {(a, b)}")
        if not 0.0 <= self.occupied_only <= 1.0:
            raise DataError(f"occupied_only must lie in [0, 1], got {self.occupied_only}")
        if self.cube_anchor_height is not None and not 0.1 <= self.cube_anchor_height <= 2.5:
            raise DataError(f"cube_anchor_height must lie in [0.1, 2.5] m (or be None), got {self.cube_anchor_height}")

    @property
    def cube_geometry(self) -> CubeGeometry:
        shape, vs, zb = self.geometry
        return CubeGeometry(shape=(int(shape[0]), int(shape[1]), int(shape[2])), voxel_size=float(vs), z_below=float(zb))


def world_seed(seed: int, world_id: int) -> int:
    """The procedural building seed of world ``world_id`` in a dataset generated with ``seed``."""
    return int(seed) * 1_000_000 + int(world_id)


def split_world_ids(n_worlds: int, val_fraction: float = 0.1, test_fraction: float = 0.1) -> dict[str, list[int]]:
    """World ids per split: train first, then val, then test (each non-empty split gets >= 1 world).
    Fractions adding up to 1 or more make an evaluation-only dataset (no training worlds)."""
    if n_worlds < 1:
        raise DataError(f"need at least one world, got {n_worlds}")
    n_val = int(round(n_worlds * val_fraction)) if val_fraction > 0 else 0
    n_test = int(round(n_worlds * test_fraction)) if test_fraction > 0 else 0
    if n_worlds >= 3:
        n_val, n_test = max(n_val, 1 if val_fraction > 0 else 0), max(n_test, 1 if test_fraction > 0 else 0)
    if val_fraction + test_fraction >= 1.0:  # an evaluation-only dataset: no training split, asked for
        n_val = min(n_val, n_worlds - 1) if test_fraction > 0 else n_worlds
        n_test = n_worlds - n_val
    n_train = n_worlds - n_val - n_test
    if n_train < 1 and val_fraction + test_fraction < 1.0:
        raise DataError(f"{n_worlds} worlds leave none for training (val {n_val}, test {n_test}); for an "
                        f"evaluation-only dataset ask for it: val + test fractions of 1")
    ids = list(range(n_worlds))
    return {"train": ids[:n_train], "val": ids[n_train:n_train + n_val], "test": ids[n_train + n_val:]}


def _unknown_fraction(cube: npt.NDArray[np.uint8]) -> float:
    return float(np.mean(cube == UNKNOWN))


def world_cubes(world_id: int, seed: int, params: DatasetParams) -> dict[str, npt.NDArray[Any]]:
    """All cubes of one world (see the module docstring), as the shard arrays."""
    geo = params.cube_geometry
    wseed = world_seed(seed, world_id)
    rng = np.random.default_rng([int(seed), int(world_id), 7])
    world = make_world(wseed)
    # the variants draw from their own stream, so the defaults reproduce datasets made before they existed
    vrng = np.random.default_rng([int(seed), int(world_id), 11])
    yaw = float(vrng.uniform(*params.yaw_deg))
    source_voxel = float(vrng.uniform(*params.source_voxel))
    dropout = float(vrng.uniform(*params.dropout))
    # (its own stream too: datasets made before shearing existed reproduce)
    shear = float(np.random.default_rng([int(seed), int(world_id), 13]).uniform(*params.shear_deg))
    world = shear_world(world, shear) if shear else world
    world = rotate_world(world, yaw) if yaw else world
    world = resample_world(world, source_voxel) if abs(source_voxel - world.voxel_size) > 1e-9 else world
    grng = np.random.default_rng([int(seed), int(world_id), 17])  # (its own stream: older datasets reproduce)
    glass = float(grng.uniform(*params.glass))
    panes = glass_panes(world, glass, grng) if glass else None
    prng = np.random.default_rng([int(seed), int(world_id), 19])  # (its own stream: older datasets reproduce)
    pose_sigma, angle_sigma = float(prng.uniform(*params.pose_noise)), float(prng.uniform(*params.angle_noise))
    poses = trajectory(world, seed=wseed)[: params.max_poses]
    lidar = Lidar(columns=params.lidar_columns, mount_height=float(rng.uniform(*params.sensor_height)),
                  max_range=params.max_range, range_noise=params.range_noise, seed=wseed)
    obs = Observer(world)
    n_rc = int(round(params.cubes_per_world * params.rc_fraction))
    n_fc = int(round(params.cubes_per_world * params.fc_fraction))
    n_rand = params.cubes_per_world - n_rc - n_fc
    first = min(2, len(poses) - 1)  # a couple of scans in, so the robot has a map to speak of
    pick = np.arange(first, len(poses))
    rc_at = np.sort(rng.choice(pick, size=n_rc, replace=n_rc > len(pick))) if n_rc else np.zeros(0, int)
    fc_at = np.sort(rng.choice(pick, size=n_fc, replace=n_fc > len(pick))) if n_fc else np.zeros(0, int)
    out: dict[str, list[Any]] = {k: [] for k in ARRAYS}

    def emit(origin: tuple[int, int, int], kind: int, center: npt.ArrayLike) -> None:
        out["truth"].append(world.cube(origin, geo))
        seen = obs.cube(origin, geo)
        out["observed"].append(occupied_only(seen) if vrng.random() < params.occupied_only else seen)
        out["origin"].append(origin)
        out["world"].append(world_id)
        out["kind"].append(kind)
        out["center"].append(center)

    free_cells = np.argwhere(world.free_2d) if world.free_2d is not None else np.zeros((0, 2), int)
    vs = world.voxel_size
    lo2 = np.asarray(world.lo[:2])
    for p, pose in enumerate(poses):
        scan = lidar.cast(world, pose, rng=rng)
        scan = drop_returns(scan, dropout, vrng) if dropout else scan
        scan = glass_returns(scan, world, panes) if panes is not None else scan
        if pose_sigma or angle_sigma:
            scan = mislocalise(scan, *pose_error(prng, pose_sigma, angle_sigma))
        obs.integrate(scan.endpoints, scan.origin, hit=scan.hit)
        for _ in range(int(np.sum(rc_at == p))):
            c = _anchored(scan.origin, world.floor_z, params.cube_anchor_height)
            emit(geo.origin_for_center(c), 0, c)
        for _ in range(int(np.sum(fc_at == p))):
            c = _frontier_center(obs, geo, free_cells, lo2, vs, scan.origin, params, rng)
            if c is not None:
                c = _anchored(c, world.floor_z, params.cube_anchor_height)
                emit(geo.origin_for_center(c), 1, c)
    for _ in range(n_rand):
        if len(free_cells) == 0:
            break
        cell = free_cells[int(rng.integers(len(free_cells)))]
        xy = (cell + lo2 + rng.random(2)) * vs
        c = np.array([xy[0], xy[1], world.floor_z + rng.uniform(*params.sensor_height)])
        c = _anchored(c, world.floor_z, params.cube_anchor_height)
        emit(geo.origin_for_center(c), 2, c)
    if not out["truth"]:
        shape = (0, *geo.shape)
        return {"truth": np.zeros(shape, np.uint8), "observed": np.zeros(shape, np.uint8),
                "origin": np.zeros((0, 3), np.int64), "world": np.zeros(0, np.int32),
                "kind": np.zeros(0, np.uint8), "center": np.zeros((0, 3), np.float32)}
    return {"truth": np.stack(out["truth"]).astype(np.uint8), "observed": np.stack(out["observed"]).astype(np.uint8),
            "origin": np.asarray(out["origin"], dtype=np.int64), "world": np.asarray(out["world"], dtype=np.int32),
            "kind": np.asarray(out["kind"], dtype=np.uint8), "center": np.asarray(out["center"], dtype=np.float32)}


def _anchored(center: npt.NDArray[np.float64], floor_z: float, height: float | None) -> npt.NDArray[np.float64]:
    """``center`` with its z at ``floor_z + height`` (``height`` None: unchanged)."""
    if height is None:
        return center
    out = np.array(center, dtype=np.float64)
    out[2] = floor_z + height
    return out


def _frontier_center(obs: Observer, geo: CubeGeometry, free_cells: npt.NDArray[np.int64], lo2: npt.NDArray[np.int64],
                     vs: float, sensor: npt.NDArray[np.float64], params: DatasetParams,
                     rng: np.random.Generator) -> npt.NDArray[np.float64] | None:
    """A point 3-5 m from the sensor, in observed free space at sensor height, whose cube is most unknown."""
    if len(free_cells) == 0:
        return None
    xy = (free_cells + lo2 + 0.5) * vs
    d = np.hypot(xy[:, 0] - sensor[0], xy[:, 1] - sensor[1])
    ring = np.nonzero((d >= params.fc_min_dist) & (d <= params.fc_max_dist))[0]
    if len(ring) == 0:
        return None
    cand = rng.choice(ring, size=min(params.fc_candidates, len(ring)), replace=False)
    k = int(np.floor(sensor[2] / vs))
    best, best_u = None, -1.0
    fallback = None
    for n in cand:
        c = np.array([xy[n, 0], xy[n, 1], sensor[2]])
        i, j = int(free_cells[n, 0] + lo2[0]), int(free_cells[n, 1] + lo2[1])
        seen_free = obs.ternary_block((i, j, k), (1, 1, 1))[0, 0, 0] == FREE
        if not seen_free:
            fallback = c if fallback is None else fallback
            continue
        u = _unknown_fraction(obs.cube(geo.origin_for_center(c), geo))
        if u > best_u:
            best, best_u = c, u
    return best if best is not None else fallback


# ---- shards -------------------------------------------------------------------------------------------

def write_shard(path: str | os.PathLike[str], arrays: dict[str, npt.NDArray[Any]]) -> None:
    """Write one shard (np.savez_compressed) atomically: to a temporary name, then renamed."""
    missing = [k for k in ARRAYS if k not in arrays]
    if missing:
        raise DataError(f"shard arrays missing {missing}")
    n = len(arrays["truth"])
    if any(len(arrays[k]) != n for k in ARRAYS):
        raise DataError(f"shard arrays disagree on length: { {k: len(arrays[k]) for k in ARRAYS} }")
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp.npz")
    np.savez_compressed(tmp, **{k: arrays[k] for k in ARRAYS})  # type: ignore[arg-type]
    os.replace(tmp, p)


def load_split(data_dir: str | os.PathLike[str], split: str, *, kinds: Sequence[str | int] | None = None,
               limit: int | None = None) -> dict[str, npt.NDArray[Any]]:
    """Concatenated arrays of ``split`` (optionally only ``kinds``, at most ``limit`` cubes, in shard order)."""
    codes = kind_codes(kinds)
    parts: dict[str, list[npt.NDArray[Any]]] = {}
    n = 0
    for sh in iter_shards(data_dir, split):
        if codes is not None:
            m = np.isin(sh["kind"], codes)
            sh = {k: v[m] for k, v in sh.items()}
        if limit is not None:
            sh = {k: v[: max(limit - n, 0)] for k, v in sh.items()}
        for k, v in sh.items():
            parts.setdefault(k, []).append(v)
        n += len(sh["truth"])
        if limit is not None and n >= limit:
            break
    if not parts:
        raise DataError(f"{data_dir}: split {split!r} has no shards")
    return {k: np.concatenate(v) for k, v in parts.items()}


def augment(cube: npt.NDArray[Any], k: int, flip: bool) -> npt.NDArray[Any]:
    """Rotate ``[..., z, x, y]`` arrays by ``k`` x 90° in the x-y plane (x towards y), then flip x if ``flip``.

    Apply the same ``(k, flip)`` to truth and observed; the 8 combinations are the square's symmetries.
    """
    a = np.asarray(cube)
    if a.ndim < 3:
        raise DataError(f"augment needs [..., z, x, y] arrays, got shape {a.shape}")
    out = np.rot90(a, k=int(k) % 4, axes=(-2, -1))
    if flip:
        out = out[..., ::-1, :]
    return np.ascontiguousarray(out)


# ---- generation -------------------------------------------------------------------------------------

def _world_job(job: tuple[int, int, DatasetParams]) -> tuple[int, dict[str, npt.NDArray[Any]], float]:
    t = time.perf_counter()
    wid, seed, params = job
    return wid, world_cubes(wid, seed, params), time.perf_counter() - t


def generate(out_dir: str | os.PathLike[str], n_worlds: int, *, seed: int = 0, params: DatasetParams | None = None,
             workers: int = 1, val_fraction: float = 0.1, test_fraction: float = 0.1, shard_size: int = 256,
             progress: bool = True) -> dict[str, Any]:
    """Generate a dataset directory (see the module docstring); returns the manifest.

    Output is the same for any ``workers`` (worlds are produced independently and written in id order).
    """
    params = params or DatasetParams()
    if shard_size < 1:
        raise DataError(f"shard_size must be >= 1, got {shard_size}")
    if workers < 1:
        raise DataError(f"workers must be >= 1, got {workers}")
    out = Path(out_dir)
    if (out / "manifest.json").exists():
        raise DataError(f"{out} already holds a dataset (manifest.json); choose another --out")
    splits = split_world_ids(n_worlds, val_fraction, test_fraction)
    split_of = {w: s for s, ids in splits.items() for w in ids}
    for s in SPLITS:
        (out / s).mkdir(parents=True, exist_ok=True)
    buffers: dict[str, list[dict[str, npt.NDArray[Any]]]] = {s: [] for s in SPLITS}
    shard_files: dict[str, list[str]] = {s: [] for s in SPLITS}
    counts = {s: {name: 0 for name in KIND_CODES} for s in SPLITS}
    unknown = {s: {name: [] for name in KIND_CODES} for s in SPLITS}  # type: dict[str, dict[str, list[float]]]
    seconds: list[float] = []

    def flush(split: str, final: bool) -> None:
        buf = buffers[split]
        while buf and (final or sum(len(b["truth"]) for b in buf) >= shard_size):
            merged = {k: np.concatenate([b[k] for b in buf]) for k in ARRAYS}
            take = {k: v[:shard_size] for k, v in merged.items()}
            rest = {k: v[shard_size:] for k, v in merged.items()}
            name = f"shard-{len(shard_files[split]):05d}.npz"
            write_shard(out / split / name, take)
            shard_files[split].append(f"{split}/{name}")
            buffers[split] = buf = [rest] if len(rest["truth"]) else []

    jobs = [(w, seed, params) for w in range(n_worlds)]
    from occdiff.shared.progress import progress_bar

    bar = progress_bar(total=n_worlds, desc="worlds", unit="world", disable=not progress)
    t0 = time.perf_counter()
    try:
        if workers == 1:
            results: Iterator[tuple[int, dict[str, npt.NDArray[Any]], float]] = map(_world_job, jobs)
            pool = None
        else:
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
            results = pool.map(_world_job, jobs)
        for wid, arrays, dt in results:
            split = split_of[wid]
            seconds.append(dt)
            for name, code in KIND_CODES.items():
                m = arrays["kind"] == code
                counts[split][name] += int(m.sum())
                unknown[split][name] += [float(v) for v in np.mean(arrays["observed"][m] == UNKNOWN, axis=(1, 2, 3))]
            buffers[split].append(arrays)
            flush(split, final=False)
            bar.update(1)
            bar.set_postfix(cubes=sum(sum(c.values()) for c in counts.values()))
        for s in SPLITS:
            flush(s, final=True)
    finally:
        bar.close()
        if workers > 1 and pool is not None:
            pool.shutdown(cancel_futures=True)
    geo = params.cube_geometry
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "generator_version": GENERATOR_VERSION,
        "truth_version": TRUTH_VERSION,
        "seed": int(seed),
        "n_worlds": int(n_worlds),
        "params": {**asdict(params), "val_fraction": val_fraction, "test_fraction": test_fraction,
                   "shard_size": shard_size},
        "geometry": geo.to_dict(),
        "kinds": {"0": "rc (robot-centric)", "1": "fc (frontier-centric)", "2": "random free-space point"},
        "world_seed_rule": "world_seed = seed * 1000000 + world_id; make_world(world_seed)",
        "splits": {s: {"world_ids": splits[s], "world_seeds": [world_seed(seed, w) for w in splits[s]],
                       "counts": counts[s], "n": int(sum(counts[s].values())), "shards": shard_files[s],
                       "unknown_fraction_mean": {k: (float(np.mean(v)) if v else None) for k, v in unknown[s].items()}}
                   for s in SPLITS},
        "seconds": {"total": time.perf_counter() - t0, "per_world_median": float(np.median(seconds)) if seconds else None},
    }
    text = json.dumps(manifest, indent=1)
    tmp = out / "manifest.json.tmp"
    tmp.write_text(text)
    os.replace(tmp, out / "manifest.json")
    return dict(json.loads(text))
