"""The robot's occupancy map: OctoMap's log-odds semantics on a chunked voxel grid, plus the merged
layer that predictions feed (paper, Eq. 2) and the one-shot layer of the earlier method (OSMM).

Frames and units: everything is in the map frame, metres. The lattice is OctoMap's at
``resolution`` (default 0.1 m): voxel ``(ix, iy, iz)`` spans ``[i, i + 1) * resolution`` and holds
point ``p`` when ``i = floor(p / resolution)``. Cubes are arrays ``[z, x, y]`` whose min corner sits
on a lattice index ``origin = (ix, iy, iz)`` (:class:`~occdiff.shared.cube.CubeGeometry`).

Two views of the same voxels:

- ``"sensor"``: what the LiDAR alone says, voxel for voxel OctoMap's map after the same
  ``insertPointCloud`` calls (unknown = never observed). Cubes sent to a server are cut from this.
- ``"merged"``: the running merged map: observed voxels by their merged log-odds (a voxel first
  predicted and later observed continues from its merged value); unobserved voxels a PMM merge
  touched by their merged log-odds; unobserved voxels in the OSMM layer occupied; the rest unknown.
"""

from __future__ import annotations

import functools
import json
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Concatenate, Literal, NamedTuple, ParamSpec, TypeVar

import numpy as np
import numpy.typing as npt

from occdiff.client.mapping import merge as _merge
from occdiff.client.mapping.log_odds import probability as _probability
from occdiff.client.mapping.sensor_model import PredictionModel, SensorModel
from occdiff.client.mapping.storage import CHUNK, OBSERVED, OSMM, PREDICTED, SHIFT, ChunkStore
from occdiff.shared.cube import DEFAULT_GEOMETRY, CubeGeometry
from occdiff.shared.errors import ConfigError, DataError, GeometryError

__all__ = ["MAP_FORMAT", "OccupancyMap", "ScanStats", "View"]

View = Literal["sensor", "merged"]
MergeMethod = Literal["pmm", "osmm"]
MAP_FORMAT = "occdiff-map-v1"
KEY_LIMIT = 32768  # OctoMap's 16-level tree spans lattice indices [-32768, 32768)
MAX_BOX_VOXELS = 1 << 27  # one cut: 128 MB of uint8, a 100 m x 100 m x 13 m block at 0.1 m

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U8 = npt.NDArray[np.uint8]
B = npt.NDArray[np.bool_]


class ScanStats(NamedTuple):
    """What one :meth:`OccupancyMap.insert_scan` did."""

    points: int  # finite points used
    hits: int  # voxels that got a hit update
    misses: int  # voxels that got a miss update


def _points(points: Any) -> npt.NDArray[np.float32]:
    try:
        arr = np.asarray(points)
        if arr.dtype != np.float32:
            arr = arr.astype(np.float32)
    except (TypeError, ValueError):
        raise GeometryError("points must be an (N, 3) array of numbers", field="points") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise GeometryError(f"points must have shape (N, 3), got {arr.shape}", field="points")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        # LiDAR drivers report "no return" as NaN: such beams carry no information, skip them
        arr = arr[finite]
    return np.ascontiguousarray(arr)


def _xyz(xyz: Any, field: str = "xyz") -> F64:
    try:
        arr = np.asarray(xyz, dtype=np.float64)
    except (TypeError, ValueError):
        raise GeometryError(f"{field} must be an (N, 3) array of numbers", field=field) from None
    if arr.ndim == 1 and arr.shape == (3,):
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise GeometryError(f"{field} must have shape (N, 3), got {arr.shape}", field=field)
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{field} must be finite", field=field)
    return arr


P = ParamSpec("P")
R = TypeVar("R")


def _locked(fn: Callable[Concatenate[OccupancyMap, P], R]) -> Callable[Concatenate[OccupancyMap, P], R]:
    """Run a method under the map's lock."""

    @functools.wraps(fn)
    def wrapper(self: OccupancyMap, *args: P.args, **kwargs: P.kwargs) -> R:
        with self._lock:
            return fn(self, *args, **kwargs)

    return wrapper


class OccupancyMap:
    """Log-odds occupancy map with sensor and merged layers.

    Args:
        resolution: voxel edge, metres.
        sensor: the LiDAR's inverse sensor model (OctoMap's defaults).
        prediction: the prediction branch of Eq. 2 (see :class:`PredictionModel`).
    """

    def __init__(self, resolution: float = 0.1, sensor: SensorModel | None = None,
                 prediction: PredictionModel | None = None, *, initial_chunks: int = 64) -> None:
        if not (isinstance(resolution, float | int) and not isinstance(resolution, bool)
                and math.isfinite(resolution) and resolution > 0):
            raise ConfigError(f"resolution must be a positive number of metres, got {resolution!r}",
                              field="resolution")
        self.resolution = float(resolution)
        self.sensor = sensor if sensor is not None else SensorModel()
        self.prediction = prediction if prediction is not None else PredictionModel()
        if not isinstance(self.sensor, SensorModel) or not isinstance(self.prediction, PredictionModel):
            raise ConfigError("sensor must be a SensorModel and prediction a PredictionModel", field="sensor")
        self.prediction.check_within(self.sensor)
        self._rf = 1.0 / self.resolution  # OctoMap's resolution_factor
        self.store = ChunkStore(initial_chunks)
        self._stamp = 0
        self.scans = 0
        # the kernels release the GIL (so transports keep running during a scan); the lock keeps two
        # threads from working on the store at once (e.g. a merge from a prediction callback)
        self._lock = threading.RLock()

    # ------------------------------------------------------------------ lattice
    def voxel_index(self, xyz: Any) -> I64:
        """Lattice index ``(N, 3)`` int64 of map-frame points ``(N, 3)`` metres."""
        return np.floor(_xyz(xyz) * self._rf).astype(np.int64)

    def voxel_center(self, ijk: Any) -> F64:
        """Map-frame centres ``(N, 3)`` metres of lattice voxels ``(N, 3)``."""
        return (np.asarray(ijk, dtype=np.float64).reshape(-1, 3) + 0.5) * self.resolution

    # ------------------------------------------------------------------ sensor
    @_locked
    def insert_scan(self, points: Any, origin: Any, max_range: float | None = None, *,
                    discretize: bool = False) -> ScanStats:
        """Integrate one LiDAR scan exactly as OctoMap's ``insertPointCloud`` would.

        Args:
            points: ``(N, 3)`` beam end points, metres, map frame (cast to float32 like OctoMap's
                point clouds; rows with NaN or inf are skipped as "no return").
            origin: ``(3,)`` sensor origin, metres, map frame.
            max_range: metres; beams longer are cut there and leave no hit. ``None`` uses
                ``sensor.max_range`` (``None`` there: whole beams).
            discretize: OctoMap's ``discretize``: first replace the points by the centres of the
                distinct voxels they fall in (fewer beams, slightly different free space).
        """
        pts = _points(points)
        if discretize and len(pts):
            keys = np.unique(np.floor(pts.astype(np.float64) * self._rf).astype(np.int64), axis=0)
            pts = np.ascontiguousarray((keys + 0.5) * self.resolution, dtype=np.float32)
        o = _xyz(origin, "origin")[0].astype(np.float32)
        mr = max_range if max_range is not None else self.sensor.max_range
        if mr is not None and not (isinstance(mr, float | int) and math.isfinite(mr) and mr > 0):
            raise GeometryError(f"max_range must be a positive number of metres, got {mr!r}", field="max_range")
        mr_f = float(mr) if mr is not None else -1.0
        if len(pts) == 0:
            self.scans += 1
            return ScanStats(0, 0, 0)
        lo = np.minimum(pts.min(axis=0), o).astype(np.float64)
        hi = np.maximum(pts.max(axis=0), o).astype(np.float64)
        self._check_keys(lo, hi)
        self._pregrow(lo, hi, o, mr_f)
        self._stamp += 1
        if self._stamp > 255:  # the byte stamp wrapped: old stamps could equal the new one
            self.store.reset_stamps()
            self._stamp = 1
        from occdiff.client.mapping import raycast

        s = self.sensor
        progress = np.zeros(8, dtype=np.int64)
        st = self.store
        while True:
            raycast.insert_scan_kernel(pts, o, mr_f, self.resolution, self._rf, st.table, st.table_lo,
                                       st.n_chunks, st.chunk_coords, st.sensor, st.merged, st.flags, st.stamp,
                                       np.uint8(self._stamp), s.hit_log, s.miss_log, s.clamp_min_log,
                                       s.clamp_max_log, progress)
            status = int(progress[2])
            if status == raycast.DONE:
                break
            if status == raycast.NEED_TABLE:
                c = progress[3:6]
                st.ensure_table(c, c)
            else:
                st.ensure_capacity(max(64, st.capacity // 2))
        self.scans += 1
        return ScanStats(len(pts), int(progress[6]), int(progress[7]))

    def _check_keys(self, lo: F64, hi: F64) -> None:
        if np.floor(lo.min() * self._rf) < -KEY_LIMIT or np.floor(hi.max() * self._rf) >= KEY_LIMIT:
            raise GeometryError(f"points and origin must lie within +/-{KEY_LIMIT / self._rf:g} m of the map "
                                "origin (OctoMap's key range at this resolution)", field="points")

    def _pregrow(self, lo: F64, hi: F64, o: npt.NDArray[np.float32], mr: float) -> None:
        # grow the table and pools once for the scan's bounding box, so the kernel rarely restarts
        if mr > 0:
            lo = np.maximum(lo, o - mr)
            hi = np.minimum(hi, o + mr)
        vlo = np.floor(lo * self._rf).astype(np.int64) - 1
        vhi = np.floor(hi * self._rf).astype(np.int64) + 1
        clo, chi = vlo >> SHIFT, vhi >> SHIFT
        st = self.store
        st.ensure_table(clo, chi)
        a, b = clo - st.table_lo, chi - st.table_lo + 1
        missing = int(np.count_nonzero(st.table[a[0]:b[0], a[1]:b[1], a[2]:b[2]] < 0))
        st.ensure_capacity(min(missing, 4096))

    # ------------------------------------------------------------------ cubes
    def _check_geometry(self, geometry: CubeGeometry) -> None:
        if not isinstance(geometry, CubeGeometry):
            raise GeometryError(f"geometry must be a CubeGeometry, got {type(geometry).__name__}", field="geometry")
        if not math.isclose(geometry.voxel_size, self.resolution, rel_tol=1e-9, abs_tol=0.0):
            raise GeometryError(f"cube voxel size {geometry.voxel_size} m differs from the map's resolution "
                                f"{self.resolution} m (cubes are cut without resampling)", field="geometry")

    @staticmethod
    def _origin(origin: Any) -> I64:
        try:
            o = np.asarray(origin)
        except (TypeError, ValueError):
            o = np.zeros(0)
        if o.shape != (3,) or not np.issubdtype(o.dtype, np.integer):
            raise GeometryError(f"origin must be three integer lattice indices (ix, iy, iz), got {origin!r}",
                                field="origin")
        if np.any(np.abs(o) > KEY_LIMIT):
            raise GeometryError(f"origin {tuple(int(v) for v in o)} is outside the map's key range", field="origin")
        return o.astype(np.int64)

    @_locked
    def cut_box(self, lo: Any, shape: tuple[int, int, int], view: View = "sensor") -> U8:
        """Ternary uint8 array ``[z, x, y]`` of ``shape = (nz, nx, ny)`` voxels whose min corner is
        lattice index ``lo = (ix, iy, iz)``; UNKNOWN / FREE / OCCUPIED as in :mod:`occdiff.shared.cube`."""
        lo_a = self._origin(lo)
        nz, nx, ny = (int(v) for v in shape)
        if min(nz, nx, ny) < 1:
            raise GeometryError(f"box shape must be positive, got {shape}", field="shape")
        if nz * nx * ny > MAX_BOX_VOXELS:
            raise GeometryError(f"a box of {nz * nx * ny} voxels is over the {MAX_BOX_VOXELS} limit", field="shape")
        from occdiff.client.mapping import blocks

        out = np.empty((nz, nx, ny), dtype=np.uint8)
        st = self.store
        blocks.cut_ternary(st.table, st.table_lo, st.sensor, st.merged, st.flags, lo_a, self._view_code(view),
                           self.sensor.threshold_log, out)
        return out

    def cut(self, origin: Any, geometry: CubeGeometry = DEFAULT_GEOMETRY, view: View = "sensor") -> U8:
        """The ternary cube ``[z, x, y]`` of ``geometry`` at lattice ``origin``."""
        self._check_geometry(geometry)
        return self.cut_box(origin, geometry.shape, view)

    def extract_cube(self, center: Any, geometry: CubeGeometry = DEFAULT_GEOMETRY,
                     view: View = "sensor") -> tuple[U8, tuple[int, int, int]]:
        """The cube nearest ``center`` (metres, map frame): ``(ternary [z, x, y] uint8, origin)``.

        ``origin`` is the lattice index ``(ix, iy, iz)`` of its min corner
        (:meth:`CubeGeometry.origin_for_center`). ``view="sensor"`` (what a server is sent) or
        ``"merged"`` (observed voxels plus merged predictions).
        """
        self._check_geometry(geometry)
        origin = geometry.origin_for_center(center)
        return self.cut_box(origin, geometry.shape, view), origin

    @staticmethod
    def _view_code(view: str) -> int:
        if view == "sensor":
            return 0
        if view == "merged":
            return 1
        raise ConfigError(f"view must be 'sensor' or 'merged', got {view!r}", field="view")

    # ------------------------------------------------------------------ merging
    @_locked
    def merge(self, origin: Any, geometry: CubeGeometry, predicted_occupied: Any,
              method: MergeMethod = "pmm", *, probability: Any = None) -> int:
        """Merge a predicted cube at lattice ``origin`` into the map; returns the voxels changed.

        ``predicted_occupied``: ``(S, nz, nx, ny)`` or ``(nz, nx, ny)`` bool, ``S`` samples of one
        prediction. ``"pmm"``: Eq. 2 for each sample in turn, on never-observed voxels only
        (:func:`occdiff.client.mapping.merge.merge_pmm`). ``"osmm"``: the cube's never-observed voxels of the
        one-shot layer become the last sample's occupied ones; the layer outside the cube is kept
        (:func:`occdiff.client.mapping.merge.merge_osmm`); returns how many of the cube's voxels are in the layer.

        ``probability``: ``(nz, nx, ny)`` per-voxel probability of occupancy in [0, 1] of this
        prediction (the server's probability cube, or :func:`occdiff.client.mapping.merge.sample_frequency` of
        the samples); with ``"pmm"`` it is ``P(m | d)`` of one update in place of the fixed
        per-sample pair (:func:`occdiff.client.mapping.merge.pmm_probability_update`). ``"osmm"`` takes none.
        """
        self._check_geometry(geometry)
        o = self._origin(origin)
        pred = _merge.as_samples(predicted_occupied, geometry.shape)
        if method == "pmm":
            prob = None if probability is None else _merge.as_probability(probability, geometry.shape)
            return _merge.merge_pmm(self.store, o, pred, self.prediction, probability=prob)
        if method == "osmm":
            if probability is not None:
                raise ConfigError("OSMM takes no probability (it keeps the last sample)", field="probability")
            return _merge.merge_osmm(self.store, o, pred)
        raise ConfigError(f"method must be 'pmm' or 'osmm', got {method!r}", field="method")

    @_locked
    def clear_osmm(self) -> None:
        """Drop the one-shot prediction layer."""
        u = self.store.used()
        self.store.flags[u] &= np.uint8(255 - OSMM)

    # ------------------------------------------------------------------ point queries
    def _flat(self, xyz: Any) -> I64:
        return self.store.flat_index(self.voxel_index(xyz))

    @_locked
    def probability(self, xyz: Any, view: View = "merged") -> F64:
        """Occupancy probability ``(N,)`` at map-frame points ``(N, 3)`` metres.

        Unknown voxels give the prior 0.5; in the merged view a voxel of the OSMM layer gives 1.0
        (the one-shot method sets predicted cells to 1).
        """
        self._view_code(view)
        f = self._flat(xyz)
        out = np.full(len(f), 0.5)
        ok = f >= 0
        fl = self.store.flags[f[ok]]
        obs = (fl & OBSERVED) != 0
        if view == "sensor":
            vals = np.where(obs, _probability(self.store.sensor[f[ok]]), 0.5)
        else:
            osmm = ~obs & ((fl & OSMM) != 0)
            pred = ~obs & ~osmm & ((fl & PREDICTED) != 0)
            p = _probability(self.store.merged[f[ok]])
            vals = np.where(obs | pred, p, np.where(osmm, 1.0, 0.5))
        out[ok] = vals
        return out

    @_locked
    def is_observed(self, xyz: Any) -> B:
        """``(N,)`` bool: has the sensor ever updated the voxel of each point ``(N, 3)`` metres?"""
        f = self._flat(xyz)
        out = np.zeros(len(f), dtype=bool)
        ok = f >= 0
        out[ok] = (self.store.flags[f[ok]] & OBSERVED) != 0
        return out

    # ------------------------------------------------------------------ voxel sets
    @_locked
    def _state(self, view: View) -> tuple[B, B]:
        """(occupied, free) masks over the used pool for ``view``."""
        self._view_code(view)
        st, u = self.store, self.store.used()
        fl = st.flags[u]
        thr = self.sensor.threshold_log
        obs = (fl & OBSERVED) != 0
        if view == "sensor":
            occ = st.sensor[u] >= thr
            return obs & occ, obs & ~occ
        occ_m = st.merged[u] >= thr
        osmm = ~obs & ((fl & OSMM) != 0)
        pred = ~obs & ~osmm & ((fl & PREDICTED) != 0)
        return (obs & occ_m) | osmm | (pred & occ_m), (obs | pred) & ~occ_m & ~osmm

    def occupied_voxels(self, view: View = "sensor") -> I64:
        """Lattice indices ``(M, 3)`` ``(ix, iy, iz)`` of the voxels ``view`` calls occupied."""
        return self.store.lattice_of(np.flatnonzero(self._state(view)[0]))

    def free_voxels(self, view: View = "sensor") -> I64:
        """Lattice indices ``(M, 3)`` of the voxels ``view`` calls free."""
        return self.store.lattice_of(np.flatnonzero(self._state(view)[1]))

    @_locked
    def observed_voxels(self) -> I64:
        """Lattice indices ``(M, 3)`` of every voxel the sensor has updated."""
        return self.store.lattice_of(np.flatnonzero(self.store.flags[self.store.used()] & OBSERVED))

    @_locked
    def predicted_voxels(self) -> I64:
        """Lattice indices ``(M, 3)`` of never-observed voxels the merged view calls occupied (the
        "red" voxels of the paper's figures: PMM beliefs above the threshold and the OSMM layer)."""
        u = self.store.used()
        occ, _ = self._state("merged")
        return self.store.lattice_of(np.flatnonzero(occ & ((self.store.flags[u] & OBSERVED) == 0)))

    @_locked
    def log_odds(self, ijk: Any, layer: View = "sensor") -> tuple[npt.NDArray[np.float32], B]:
        """Raw float32 log-odds of lattice voxels ``(N, 3)`` in ``layer`` and whether each exists
        (a chunk holds it and the sensor or a merge has touched it)."""
        self._view_code(layer)
        f = self.store.flat_index(ijk)
        ok = f >= 0
        vals = np.zeros(len(f), dtype=np.float32)
        src = self.store.sensor if layer == "sensor" else self.store.merged
        vals[ok] = src[f[ok]]
        known = np.zeros(len(f), dtype=bool)
        mask = OBSERVED if layer == "sensor" else (OBSERVED | PREDICTED)
        known[ok] = (self.store.flags[f[ok]] & mask) != 0
        return vals, known

    @property
    def n_observed(self) -> int:
        return int(np.count_nonzero(self.store.flags[self.store.used()] & OBSERVED))

    @_locked
    def bounds(self) -> tuple[tuple[int, int, int], tuple[int, int, int]] | None:
        """Lattice box ``(lo, hi)`` (half-open) of the allocated chunks, or ``None`` for an empty map."""
        n = self.store.count
        if n == 0:
            return None
        c = self.store.chunk_coords[:n]
        lo = c.min(axis=0) * CHUNK
        hi = (c.max(axis=0) + 1) * CHUNK
        return (tuple(int(v) for v in lo), tuple(int(v) for v in hi))  # type: ignore[return-value]

    # ------------------------------------------------------------------ persistence
    @_locked
    def copy(self) -> OccupancyMap:
        """A deep copy."""
        other = OccupancyMap(self.resolution, self.sensor, self.prediction, initial_chunks=1)
        other.store = ChunkStore.from_arrays(self.store.to_arrays())
        other.scans = self.scans
        return other

    @_locked
    def save(self, path: str | Path) -> Path:
        """Write the whole map, losslessly, to an ``.npz`` file; returns the path written."""
        p = Path(path)
        if p.suffix != ".npz":
            p = p.with_suffix(p.suffix + ".npz") if p.suffix else p.with_suffix(".npz")
        meta = {"format": MAP_FORMAT, "resolution": self.resolution, "sensor": self.sensor.to_dict(),
                "prediction": self.prediction.to_dict(), "scans": self.scans}
        # the layer lives in the flags; its flat indices are written too, as format v1 has them
        osmm = np.flatnonzero(self.store.flags[self.store.used()] & OSMM).astype(np.int64)
        np.savez_compressed(p, meta=np.array(json.dumps(meta)), osmm=osmm, **self.store.to_arrays())
        return p

    @classmethod
    def load(cls, path: str | Path) -> OccupancyMap:
        """Read a map written by :meth:`save`; raises :class:`DataError` on anything else."""
        p = Path(path)
        try:
            with np.load(p, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise DataError(f"no map file at {p}", field="path") from None
        except (OSError, ValueError) as exc:
            raise DataError(f"{p} is not a readable .npz map: {exc}", field="path") from None
        try:
            meta = json.loads(str(arrays["meta"]))
            if meta.get("format") != MAP_FORMAT:
                raise DataError(f"{p}: format {meta.get('format')!r}, expected {MAP_FORMAT!r}", field="format")
            m = cls(meta["resolution"], SensorModel.from_dict(meta["sensor"]),
                    PredictionModel.from_dict(meta["prediction"]), initial_chunks=1)
            m.store = ChunkStore.from_arrays(arrays)
            m.scans = int(meta["scans"])
            osmm = np.asarray(arrays["osmm"], dtype=np.int64)
        except DataError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise DataError(f"{p} is not a valid occdiff map: {exc}", field="path") from None
        if len(osmm) and (osmm.min() < 0 or osmm.max() >= m.store.count * 4096):
            raise DataError(f"{p}: OSMM layer indices out of range", field="osmm")
        return m

    def export_octomap(self, path: str | Path, view: View = "sensor") -> Path:
        """Write an OctoMap file via pyoctomap: ``.bt`` (binary, max-likelihood) or ``.ot`` (full
        log-odds). See :func:`occdiff.client.mapping.export.to_octree`."""
        from occdiff.client.mapping.export import write_octomap

        return write_octomap(self, path, view)

    def export_ply(self, path: str | Path, view: View = "merged") -> Path:
        """Write occupied voxel centres as a binary PLY point cloud, observed green, predicted red."""
        from occdiff.client.mapping.export import write_ply

        return write_ply(self, path, view)
