"""The robot runs behind Table II, Fig. 6, Fig. 7 and the map metrics: the online loop driven in lock-step.

Per world the simulated robot drives the first ``max_poses`` poses of the world's tour
(:meth:`occdiff.eval.paper.plan.PaperPlan.poses_for`)
through :class:`occdiff.client.robot.RobotLoop` with two maps fed the same scans and the same
predictions: PMM (Eq. 2, the primary map) and OSMM. Predictions come from a real prediction server
over loopback (Zenoh, HTTP as the fallback). The loop never waits on the network; here, to make
the run reproducible, every round is *drained* (its predictions merged) before the next scan, as if
the server answered at once. Then each cube of the round is scored against ground truth:

- ``bl``: the sensor-only cube the server was sent (the paper's BL);
- ``geo``: :func:`occdiff.eval.baselines.geometric_completion` of that cube (a reference that needs
  no learning);
- ``osmm``: the sensor cube with the prediction's last sample pasted into its unknown voxels (the
  one-shot merge, "current local map + a prediction"; the OSMM map's own layer at that moment);
- ``pmm``: the PMM map's merged view of the cube after the round (every sample of this and of
  earlier overlapping predictions, Eq. 2).

and the map as a whole is evaluated (:meth:`RobotLoop.evaluate`: the explored and frontier regions,
BL vs each merged map). Cubes are ``[z, x, y]`` ternary uint8 (``occdiff.shared.cube``); voxels
whose truth is UNKNOWN (outside the world, or right under the floor's surface: no sensor tells a one-voxel
floor slab from a two-voxel one, :attr:`occdiff.sim.world.World.hide_under_floor`) are never scored.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.client.in_order import InOrderClient
from occdiff.eval.baselines import GeoParams, geometric_completion
from occdiff.eval.metrics import chamfer_distance
from occdiff.eval.paper.plan import PaperPlan, heldout_world_seed
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import DataError, TransportError
from occdiff.shared.metrics import occupancy_counts

__all__ = ["METHODS", "CubeRecord", "WorldRun", "build_world", "run_world", "write_world_octomap"]

METHODS = ("bl", "geo", "osmm", "pmm")

U8 = npt.NDArray[np.uint8]
B = npt.NDArray[np.bool_]


@dataclass
class CubeRecord:
    """One predicted cube of a run and its scores.

    Attributes:
        world, kind: world name and ``"rc"`` / ``"fc"``.
        round, pose: the prediction round and the pose it was asked at.
        origin: lattice index ``(ix, iy, iz)`` of the cube's min corner.
        request_id, seed: the request and its diffusion seed.
        unknown_fraction: share of the cube's in-world voxels the sensor had not observed.
        observed, truth: ``[z, x, y]`` uint8 ternary cubes (what was sent; ground truth).
        samples: ``(S, nvox / 8)`` packed predicted occupancy, one row per sample (C order).
        preds: per method, packed ``[z, x, y]`` occupancy of the evaluated cube.
        scores: per method ``{"whole": counts, "unobserved": counts, "chamfer_m": float}``.
    """

    world: str
    kind: str
    round: int
    pose: int
    origin: tuple[int, int, int]
    request_id: str
    seed: int | None
    unknown_fraction: float
    observed: U8
    truth: U8
    samples: U8
    preds: dict[str, U8]
    scores: dict[str, dict[str, Any]]

    def unpack(self, packed: U8) -> B:
        """Unpack one packed cube (or ``(S, nbytes)`` samples) to bool of the cube's shape."""
        shape = self.truth.shape
        n = int(np.prod(shape))
        bits = np.unpackbits(np.atleast_2d(packed), axis=1, count=n).astype(bool)
        out = bits.reshape((-1, *shape))
        return out[0] if packed.ndim == 1 else out

    def pred(self, method: str) -> B:
        return self.unpack(self.preds[method])

    def sample_cubes(self) -> B:
        return self.unpack(self.samples)


@dataclass
class WorldRun:
    """Everything one world's run produced (JSON-able parts in :meth:`summary`)."""

    kind: str
    name: str
    info: dict[str, Any]
    cubes: list[CubeRecord] = field(default_factory=list)
    history: list[dict[str, Any]] = field(default_factory=list)
    snapshots: list[Any] = field(default_factory=list)  # occdiff.client.render.MapSnapshot
    failed: dict[str, int] = field(default_factory=dict)
    osmm_checked: int = 0
    osmm_mismatch: int = 0
    rounds: int = 0
    poses: int = 0
    wall_s: float = 0.0
    loop_summary: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        return {"kind": self.kind, "name": self.name, "info": self.info, "poses": self.poses, "rounds": self.rounds,
                "cubes": {k: sum(1 for c in self.cubes if c.kind == k) for k in ("rc", "fc")},
                "failed": self.failed, "osmm_layer_checks": self.osmm_checked,
                "osmm_layer_mismatches": self.osmm_mismatch, "wall_s": round(self.wall_s, 2)}


# ------------------------------------------------------------------------------------------ worlds

def write_world_octomap(world: Any, path: str | Path, voxels: Any = None) -> Path:
    """Write the occupied voxels of ``world`` that a LiDAR map of it holds (:meth:`World.map_voxels`, or
    ``voxels`` when the caller has them already) as an OctoMap binary ``.bt`` file (pyoctomap)."""
    import pyoctomap

    p = Path(path)
    vox = world.map_voxels() if voxels is None else np.asarray(voxels)
    centres = (vox.astype(np.float64) + 0.5) * world.voxel_size
    tree = pyoctomap.OcTree(world.voxel_size)
    tree.updateNodes(centres, 2.0, True)  # log-odds +2 (p = 0.88): occupied after one update
    tree.updateInnerOccupancy()
    if not tree.writeBinary(str(p)):
        raise DataError(f"pyoctomap could not write {p}", field="path")
    return p


def build_world(kind: str, seed: int, workdir: Path) -> tuple[Any, dict[str, Any]]:
    """The world of ``kind`` (see :mod:`occdiff.eval.paper.plan`) and a description of where it came from.

    ``"file"`` writes ``workdir/heldout-<seed>.bt`` and loads it back through the map loaders.
    """
    from occdiff.sim.buildings import make_world
    from occdiff.sim.loaders import load_world

    if kind in ("env1", "env2"):
        w = make_world(kind)
        return w, {"source": f"make_world({kind!r})", "n_occupied": w.n_occupied}
    wseed = heldout_world_seed(kind, seed)
    w = make_world(wseed)
    if kind == "heldout":
        return w, {"source": f"make_world({wseed}) (procedural, held-out seed)", "n_occupied": w.n_occupied}
    workdir.mkdir(parents=True, exist_ok=True)
    voxels = w.map_voxels()
    path = write_world_octomap(w, workdir / f"heldout-{wseed}.bt", voxels)
    loaded = load_world(path)
    written = len(voxels)
    same = loaded.n_occupied == written
    info = {"source": f"make_world({wseed}) written to {path.name} (OctoMap .bt, {path.stat().st_size} bytes) "
                      "and loaded back with occdiff.sim.loaders.load_world",
            "n_occupied": loaded.n_occupied, "n_occupied_before_file": w.n_occupied,
            "n_map_voxels_written": int(written), "roundtrip_exact": same,
            "plan": loaded.meta.get("plan", "")}
    return loaded, info


# ------------------------------------------------------------------------------------------ scoring

def _score(pred: B, truth: U8, observed: U8, voxel_size: float) -> dict[str, Any]:
    inside = truth != UNKNOWN
    true_occ = truth == OCCUPIED
    return {
        "whole": occupancy_counts(pred, true_occ, region=inside),
        "unobserved": occupancy_counts(pred, true_occ, region=inside & (observed == UNKNOWN)),
        "chamfer_m": chamfer_distance(pred, true_occ, voxel_size=voxel_size, region=inside),
        # occupied where the sensor's map now says free: only a merged map can do that (PMM: an earlier
        # prediction's belief not yet outweighed by the misses since)
        "occupied_on_observed_free": int(np.count_nonzero(pred & inside & (observed == FREE))),
    }


def _pack(a: B) -> U8:
    return np.packbits(a.reshape(-1))


def score_cube(observed: U8, truth: U8, samples: B, pmm_cube: U8, *, geo: GeoParams,
               voxel_size: float) -> tuple[dict[str, B], dict[str, dict[str, Any]]]:
    """The four methods' occupancy of one cube and their scores (see the module docstring).

    Args:
        observed: ``[z, x, y]`` ternary sensor cube sent to the server.
        truth: ``[z, x, y]`` ternary ground truth.
        samples: ``(S, nz, nx, ny)`` bool predicted occupancy returned.
        pmm_cube: ``[z, x, y]`` ternary merged view of the PMM map at the cube.
    """
    unknown = observed == UNKNOWN
    bl = observed == OCCUPIED
    preds = {
        "bl": bl,
        "geo": np.asarray(geometric_completion(observed, geo), dtype=bool),
        "osmm": bl | (unknown & samples[-1]),  # OSMM keeps the newest sample (client.merge.osmm_layer)
        "pmm": pmm_cube == OCCUPIED,
    }
    scores = {m: _score(p, truth, observed, voxel_size) for m, p in preds.items()}
    # PMM's history: false occupied voxels that the newest prediction (OSMM's cube) does not have
    wrong = preds["pmm"] & (truth == FREE)
    scores["pmm"]["fp_not_in_newest"] = int(np.count_nonzero(wrong & ~preds["osmm"]))
    return preds, scores


# ------------------------------------------------------------------------------------------ the run

class _CapturingClient(InOrderClient):
    """A :class:`~occdiff.client.transports.client.PredictionClient` seen through, results in submission order
    (:class:`~occdiff.client.in_order.InOrderClient`): every result the loop polls is also kept here
    (request and response), so the cubes can be scored afterwards."""

    def __init__(self, inner: Any) -> None:
        super().__init__(inner)
        self.results: dict[str, Any] = {}  # request id -> PredictionResult, in merge order

    def on_result(self, result: Any) -> None:
        self.results[result.request_id] = result


def _wait_for_model(loop: Any, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while loop.geometry is None:
        loop.drain(0.0)  # fetches the model description; nothing is in flight yet
        if loop.status == "disabled":
            raise TransportError("the robot loop disabled predictions: " + str(loop.events[-1]["reason"]))
        if time.monotonic() > end:
            raise TransportError(f"the prediction server did not describe its model within {timeout_s:g} s")
        time.sleep(0.05)


def run_world(kind: str, world: Any, info: dict[str, Any], client: Any, plan: PaperPlan, *, seed: int,
              geometry: CubeGeometry, steps: int, sampler: str, max_poses: int, snapshot_rounds: int = 3,
              deadline_s: float = 600.0, progress: bool = True) -> WorldRun:
    """Drive ``world`` in lock-step (see the module docstring) and score every predicted cube.

    Args:
        kind: the world kind (``"env1"``, ...); ``world``: its :class:`occdiff.sim.world.World`.
        client: a :class:`~occdiff.client.transports.client.PredictionClient` connected to a server.
        seed: seeds the LiDAR noise, the tour's tie-breaks, the frontier sampling and the diffusion.
        geometry: the served model's cube geometry.
        steps, sampler: asked of the server for every prediction.
        max_poses: poses of the tour driven (fewer when the tour is shorter).
        snapshot_rounds: map snapshots (for Fig. 6) taken at rounds spread over the run.
        deadline_s: the most one request or round may take, seconds; a failed request stops the run
            (TransportError): the report holds only complete runs.
    """
    from occdiff.client.frontiers import FrontierConfig
    from occdiff.client.robot import RobotConfig, RobotLoop
    from occdiff.client.scans import LidarSettings

    t0 = time.monotonic()
    geo_params = GeoParams()
    cfg = RobotConfig(merge=("pmm", "osmm"), predict_every=plan.predict_every, rc_samples=plan.rc_samples,
                      fc_samples=plan.fc_samples, frontier=FrontierConfig(n_max=plan.n_frontiers, seed=seed),
                      steps=steps, sampler=sampler, deadline_s=deadline_s, max_rounds_in_flight=1,
                      metrics_every=0, drain_s=0.0, snapshots=0, region_geometry=geometry,
                      lidar=LidarSettings(columns=plan.lidar_columns, seed=seed), max_poses=max_poses, seed=seed)
    capture = _CapturingClient(client)
    out = WorldRun(kind=kind, name=world.name, info=info)
    bar = None
    scored: set[str] = set()
    try:
        with RobotLoop(world, capture, cfg) as loop:
            n_poses = len(loop.source)  # the tour, cut to max_poses
            rounds_expected = max(1, -(-n_poses // plan.predict_every))
            if snapshot_rounds == 1:
                snap_at = [(rounds_expected - 1) // 2]  # one picture: mid-run, with predictions accumulated
            else:
                snap_at = sorted({int(round(i * (rounds_expected - 1) / max(1, snapshot_rounds - 1)))
                                  for i in range(snapshot_rounds)})
            if progress:
                from occdiff.shared.progress import progress_bar

                bar = progress_bar(total=n_poses, desc=f"paper: {kind}", unit="pose")
            _wait_for_model(loop, 120.0)
            for frame in loop.frames():
                loop.process(frame)
                if loop.in_flight():
                    if not loop.drain(deadline_s):
                        raise TransportError(f"{kind}: a prediction round did not finish within {deadline_s:g} s")
                new = [r for r in loop.predictions.values() if r.request_id not in scored]
                bad = [r for r in new if not r.ok]
                if bad:  # lock-step with generous deadlines: a failure means the server broke; stop, say why
                    raise TransportError(f"{kind}: prediction {bad[0].request_id} failed at pose {frame.index}: "
                                         f"{bad[0].error}")
                if new:
                    _score_round(out, loop, capture, new, world, geometry, geo_params)
                    scored.update(r.request_id for r in new)
                    out.history.append(loop.evaluate())
                    if out.rounds in snap_at:
                        cubes = [(r.origin, geometry.shape, r.kind) for r in new if r.ok]
                        out.snapshots.append(loop.snapshot(SimpleNamespace(frontiers=None, cubes=cubes),
                                                           title=f"{kind}, pose {frame.index}"))
                    out.rounds += 1
                out.poses += 1
                if bar is not None:
                    bar.update(1)
            out.loop_summary = loop.summary()
    finally:
        if bar is not None:
            bar.close()
    out.wall_s = time.monotonic() - t0
    return out


def _score_round(out: WorldRun, loop: Any, capture: _CapturingClient, records: list[Any], world: Any,
                 geometry: CubeGeometry, geo_params: GeoParams) -> None:
    pmm_map = loop.maps["pmm"]
    last_ok = None
    for rec in records:
        res = capture.results.get(rec.request_id)
        if not rec.ok or res is None or res.response is None:
            key = rec.error or "no result"
            out.failed[key] = out.failed.get(key, 0) + 1
            continue
        observed = res.request.cube()
        truth = world.cube(rec.origin, geometry)
        samples = res.response.occupied()
        pmm_cube = pmm_map.cut(rec.origin, geometry, "merged")
        preds, scores = score_cube(observed, truth, samples, pmm_cube, geo=geo_params,
                                   voxel_size=geometry.voxel_size)
        inside = truth != UNKNOWN
        n_in = int(inside.sum())
        out.cubes.append(CubeRecord(
            world=out.kind, kind=rec.kind, round=rec.round, pose=rec.submitted_pose, origin=rec.origin,
            request_id=rec.request_id, seed=res.request.seed,
            unknown_fraction=float(np.count_nonzero(inside & (observed == UNKNOWN)) / n_in) if n_in else 0.0,
            observed=observed, truth=truth, samples=np.packbits(samples.reshape(len(samples), -1), axis=1),
            preds={m: _pack(p) for m, p in preds.items()}, scores=scores))
        last_ok = (rec, preds["osmm"])  # records are in submission order = merge order (_CapturingClient)
    if last_ok is not None:
        # the OSMM map holds the round's last prediction as its layer: it must equal the cube scored as OSMM
        rec, osmm = last_ok
        layer = loop.maps["osmm"].cut(rec.origin, geometry, "merged") == OCCUPIED
        out.osmm_checked += 1
        out.osmm_mismatch += int(not np.array_equal(layer, osmm))
