"""The online robot loop (paper, III and Fig. 1): map every scan, ask a prediction server for
robot-centric (RC) and frontier-centric (FC) predictions at a configurable rate, merge what comes
back with PMM (Eq. 2) or OSMM, and log map quality against ground truth over time.

One pose of :meth:`RobotLoop.process`:

1. **Map.** Insert the scan into the occupancy map (one map per merge method compared; the sensor
   layer of each is the same OctoMap-exact map).
2. **Merge.** Pick up finished predictions (:meth:`PredictionClient.poll`, never waiting) and
   merge each sample into the unobserved voxels of its cube (several samples per cube: the
   paper's multi-prediction refinement).
3. **Predict.** When a round is due (every ``predict_every`` poses) and fewer than
   ``max_rounds_in_flight`` rounds are unanswered: cut the RC cube around the sensor, select
   frontiers (GBPlanner-style, :func:`~occdiff.client.frontiers.select_frontiers`) and cut an FC
   cube around each; submit them (``rc_samples`` / ``fc_samples`` samples each) without
   blocking. The server's model description sets two limits the loop keeps to: a cube's samples
   go in requests of at most ``max_samples`` each (:func:`split_samples`), and requests wait on
   the robot until their samples fit beside those in flight in the server's queue
   (``max_queue_samples``; one request is always allowed). A due round that finds the server
   busy goes out at the first pose with room; after a shed request (``overloaded``) no round
   goes out until its ``Retry-After`` has passed.
4. **Evaluate** every ``metrics_every`` poses (:mod:`occdiff.client.scoring`): IoU / precision /
   recall of occupied voxels against the ground truth, for the sensor-only map (BL) and each merged map, in the *explored region*
   (the union of the RC cube boxes at every pose so far) and the *frontier region* (the union of
   the FC cubes requested), each also restricted to its still-unobserved voxels.

Nothing here waits on the network. The cube geometry comes from the server's model description,
fetched in a background thread; until it is known, and whenever requests fail (server killed,
unreachable, deadline passed), predictions are marked *unavailable* in :attr:`RobotLoop.status`
and :attr:`RobotLoop.events` while mapping goes on; the next round that succeeds marks them
available again. Errors of the tree from the network never reach the caller.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import Counter, defaultdict, deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
import numpy.typing as npt

from occdiff.client.checks import check_fields, instance_of, number_in, one_of, positive
from occdiff.client.frontiers import FrontierConfig, FrontierResult, select_frontiers
from occdiff.client.mapping import OccupancyMap, PredictionModel, SensorModel
from occdiff.client.mapping.merge import sample_frequency
from occdiff.client.render import MapSnapshot, take_snapshot
from occdiff.client.scans import Frame, LidarSettings, ScanSource, SimulatedSource
from occdiff.client.scoring import RegionTracker, TruthScorer
from occdiff.client.summary import PoseRecord, PredictionRecord, run_summary
from occdiff.shared.calibration import OCCUPIED_ONLY, CalibrationMap, is_occupied_only
from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN, CubeGeometry
from occdiff.shared.errors import ConfigError, GeometryError, OccdiffError, Overloaded
from occdiff.shared.protocol import SAMPLERS, PredictRequest

if TYPE_CHECKING:
    from occdiff.client.transports.client import PredictionClient, PredictionResult

__all__ = ["CUBE_ANCHOR_RANGE_M", "RobotConfig", "RobotLoop", "floor_below", "split_samples"]

log = logging.getLogger(__name__)

MAX_HOLD_S = 30.0  # the longest a Retry-After holds the next round back

MergeMethod = Literal["pmm", "osmm"]
Status = Literal["disabled", "waiting", "available", "unavailable"]
Pacing = Literal["unpaced", "realtime", "lockstep"]
PmmProbability = Literal["fixed", "model", "frequency"]


CUBE_ANCHOR_RANGE_M = (0.1, 2.5)  # what RobotConfig.cube_anchor_m may be, metres above the floor


@dataclass(frozen=True)
class RobotConfig:
    """Settings of the online loop. Built once at the entry point.

    Attributes:
        merge: merge methods, ``"pmm"`` and/or ``"osmm"``; the first is the primary map (the one
            cubes are cut from and pictures show); a second keeps its own map fed with the same
            scans and the same predictions, for a side-by-side comparison.
        pmm_probability: ``P(m | d)`` of a PMM update (:meth:`OccupancyMap.merge`): ``"fixed"`` (the
            prediction model's pair, one update per sample), ``"model"`` (the server's probability cube,
            asked for when its model description offers it, one update per prediction; fixed where it
            does not) or ``"frequency"`` (the samples' occupied fraction, through the model card's
            frequency calibration when the server offers one, one update per prediction).
        predict_every: poses between prediction rounds (0: never predict, BL only).
        robot_centric: ask for an RC prediction in every round.
        frontier_centric: ask for FC predictions at the selected frontiers in every round.
        rc_samples, fc_samples: samples per RC / FC cube (the paper merges 3-5 per pose; 5 by default: the
            default model's samples differ, and its PMM vote gains from the fourth and fifth).
        frontier: the frontier search (``n_max`` frontiers per round, 7 m range, ...).
        steps, sampler: diffusion steps and sampler asked for (None: the server's defaults).
        deadline_s: budget of one request, seconds; a request unanswered past it fails.
        max_rounds_in_flight: rounds submitted and not finished at once.
        metrics_every: poses between evaluations against ground truth (0: only at the end).
        drain_s: seconds :meth:`RobotLoop.run` waits at the end for predictions in flight.
        geometry_retry_s: seconds between tries to fetch the server's model description.
        snapshots: map snapshots for pictures, spread over the run (each after a round merged).
        snapshot_half_extent: metres; a snapshot box reaches this far from the robot in x and y.
        region_geometry: the box around each pose that makes up the explored region.
        max_range: metres; beams longer are cut (None: the sensor model's, i.e. whole beams).
        sensor, prediction: the map's inverse sensor model and Eq. 2's prediction model.
        lidar: the simulated LiDAR and driving (only for a world source).
        max_poses: stop after this many poses (None: the whole source).
        pace_s: least seconds per pose in :meth:`RobotLoop.run`, as a robot driving at ``spacing /
            pace_s`` m/s would take (finished predictions are merged while it waits); None: as fast
            as the loop goes.
        pacing: how :meth:`RobotLoop.run` times the source's frames: ``"unpaced"`` (as fast as the
            loop goes; a round due while one is in flight is deferred), ``"realtime"`` (frame ``i``
            is processed ``(stamp_i - stamp_0) / rate`` seconds after the first: a recording replayed
            at its own speed; a frame already late is processed at once and counted) or
            ``"lockstep"`` (after each pose, wait until that pose's round has been answered and any
            Retry-After has passed, and before the first pose for the model description: every due
            round goes out and the run does not depend on how fast the machine or the server is).
        rate: speed-up of ``"realtime"`` pacing (2: twice the recording's speed).
        seed: seeds the diffusion requests (request ``k`` uses ``seed * 1_000_003 + k``).
        cube_anchor_m: cut every cube as if the sensor stood this many metres above the floor under the
            robot (estimated from the map each round, :func:`floor_below`): the cube's centre at the
            floor's surface plus this, so the floor lies in the cube layer the model knows best whatever the
            sensor's mounting height; around the sensor while no floor is found yet. None: always around
            the sensor (RC) or the frontier at the sensor's height (FC).
    """

    merge: tuple[MergeMethod, ...] = ("pmm",)
    pmm_probability: PmmProbability = one_of("fixed", get_args(PmmProbability))
    predict_every: int = positive(4, integer=True, allow_zero=True)
    robot_centric: bool = True
    frontier_centric: bool = True
    rc_samples: int = positive(5, integer=True)
    fc_samples: int = positive(5, integer=True)
    frontier: FrontierConfig = instance_of(FrontierConfig, default_factory=FrontierConfig)
    steps: int | None = positive(None, integer=True, optional=True)
    sampler: str | None = one_of(None, SAMPLERS, optional=True)
    deadline_s: float = positive(15.0)
    max_rounds_in_flight: int = positive(1, integer=True)
    metrics_every: int = positive(10, integer=True, allow_zero=True)
    drain_s: float = positive(30.0, allow_zero=True)
    geometry_retry_s: float = positive(2.0)
    snapshots: int = positive(4, integer=True, allow_zero=True)
    snapshot_half_extent: float = positive(8.0)
    region_geometry: CubeGeometry = instance_of(CubeGeometry, default=DEFAULT_GEOMETRY)
    max_range: float | None = positive(None, optional=True)
    sensor: SensorModel = instance_of(SensorModel, default_factory=SensorModel)
    prediction: PredictionModel = instance_of(PredictionModel, default_factory=PredictionModel)
    lidar: LidarSettings = instance_of(LidarSettings, default_factory=LidarSettings)
    max_poses: int | None = positive(None, integer=True, optional=True)
    pace_s: float | None = positive(None, optional=True)
    pacing: Pacing = one_of("unpaced", get_args(Pacing))
    rate: float = positive(1.0)
    seed: int = 0
    cube_anchor_m: float | None = number_in(1.0, *CUBE_ANCHOR_RANGE_M, unit=" m", optional=True)

    def __post_init__(self) -> None:
        merge = (self.merge,) if isinstance(self.merge, str) else tuple(self.merge)
        object.__setattr__(self, "merge", merge)
        if not merge or any(m not in ("pmm", "osmm") for m in merge) or len(set(merge)) != len(merge):
            raise ConfigError(f"merge must name 'pmm' and/or 'osmm' once each, got {self.merge!r}", field="merge")
        check_fields(self)
        if self.rate != 1.0 and self.pacing != "realtime":
            raise ConfigError(f"rate {self.rate!r} applies to realtime pacing only (pacing is {self.pacing!r})",
                              field="rate")
        if self.pace_s is not None and self.pacing == "realtime":
            raise ConfigError("pace_s and realtime pacing both set the time between poses: give one", field="pace_s")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------------------ requests

def split_samples(n: int, max_per_request: int | None) -> list[int]:
    """``n`` samples of one cube as request sizes of at most ``max_per_request`` (None: one request),
    as even as they go: ``split_samples(5, 2) == [2, 2, 1]``."""
    if max_per_request is None or n <= max_per_request:
        return [n]
    k = -(-n // max_per_request)
    return [n // k + (1 if i < n % k else 0) for i in range(k)]


# ------------------------------------------------------------------------------------ sensor height

def floor_below(column_box: npt.NDArray[np.uint8], *, min_voxels: int = 30) -> int | None:
    """The floor layer of a ternary box ``[z, x, y]`` of the map under and around the sensor: the layer
    with the most occupied voxels, when it holds at least ``min_voxels`` and three times the median
    layer's (walls fill every layer alike; a floor fills one). None when no layer stands out."""
    counts = np.count_nonzero(column_box == OCCUPIED, axis=(1, 2))
    if counts.size == 0:
        return None
    k = int(np.argmax(counts))
    if counts[k] < min_voxels or counts[k] < 3 * float(np.median(counts)):
        return None
    return k


@dataclass
class _Round:
    id: int
    pose: int
    pending: set[str]
    frontiers: FrontierResult | None
    cubes: list[tuple[tuple[int, int, int], tuple[int, int, int], str]]
    ok: int = 0
    failed: int = 0


# ------------------------------------------------------------------------------------ the loop

class RobotLoop:
    """The online loop over a world (simulated robot) or a recording.

    Args:
        source: an :class:`occdiff.sim.world.World` (driven with the simulated LiDAR along its
            tour; it is also the ground truth) or a :class:`~occdiff.client.scans.ScanSource`
            (:class:`~occdiff.client.recordings.FolderRecording`, :class:`~occdiff.client.recordings.BagRecording`).
        client: the :class:`~occdiff.client.transports.client.PredictionClient` to ask (None: no
            predictions, the sensor-only map). The loop does not close it.
        config: settings.
        truth: ground truth for the metrics: anything with ``occupied_block(lo, shape) -> bool
            [i, j, k]`` (a World); default the world of a world source, else none (no metrics).
    """

    def __init__(self, source: Any, client: PredictionClient | None = None, config: RobotConfig | None = None,
                 *, truth: Any = None) -> None:
        self.config = cfg = config if config is not None else RobotConfig()
        if isinstance(source, ScanSource):
            self.source: ScanSource = source
        elif hasattr(source, "occupied_block") and hasattr(source, "bounds"):
            self.source = SimulatedSource(source, cfg.lidar, max_frames=cfg.max_poses)
            truth = source if truth is None else truth
        else:
            raise ConfigError(f"source must be a World or a ScanSource (recording), got {type(source).__name__}",
                              field="source")
        if truth is not None and not hasattr(truth, "occupied_block"):
            raise ConfigError("truth must offer occupied_block(lo, shape) (e.g. an occdiff.sim World)", field="truth")
        self.truth = truth
        self.client = client
        res = cfg.region_geometry.voxel_size
        self.maps: dict[str, OccupancyMap] = {m: OccupancyMap(res, cfg.sensor, cfg.prediction) for m in cfg.merge}
        self.primary = self.maps[cfg.merge[0]]
        self.explored = RegionTracker()
        self.frontier_region = RegionTracker()
        self.trajectory: list[tuple[float, float, float]] = []
        self.poses: list[PoseRecord] = []
        self.predictions: dict[str, PredictionRecord] = {}
        self.history: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self.snapshots: list[MapSnapshot] = []
        self.timings: defaultdict[str, list[float]] = defaultdict(list)
        self.counts: Counter[str] = Counter()
        self.status: Status = "disabled" if client is None or cfg.predict_every == 0 else "waiting"
        self.geometry: CubeGeometry | None = None
        self.model_id: str | None = None
        self._rounds: dict[int, _Round] = {}
        self._round_ids = 0
        self._request_seq = 0
        self._next_round_pose = 0
        self._hold_until = 0.0  # monotonic time before which no round goes out (a server's Retry-After)
        self.max_samples: int | None = None  # the server's samples per request (model description)
        self.serves_probability = False  # the server returns a probability cube (model description)
        self.max_in_flight_samples: int | None = None  # the server's queue (max_queue_samples), if it says
        self._backlog: deque[tuple[PredictRequest, int]] = deque()  # cut, not yet sent: (request, round id)
        self._samples_in_flight = 0
        self._unsent: deque[tuple[str, int, OccdiffError]] = deque()  # refused by the client at send time
        self._send_lock = threading.RLock()  # backlog and samples in flight: the client's thread sends too
        self.first_failure: dict[str, Any] | None = None
        self.trained_sensor_height: tuple[float, float] | None = None  # the model card's, from the server
        # the card's map from the samples' occupied fraction to a calibrated probability (pmm_probability
        # "frequency"), from the server's model description; None: the fraction as it is
        self.frequency_calibration: CalibrationMap | None = None
        self.frequency_calibration_occupied_only: CalibrationMap | None = None  # cubes with no free voxel
        self.sensor_height: dict[str, Any] | None = None  # the latest estimate and whether it warned
        self._pace_origin: tuple[float, float] | None = None  # (monotonic time, stamp) of the first frame
        self._pace_lag_s = 0.0
        self._lockstep_wait_s = 0.0
        self._pose = -1
        self._t0 = time.monotonic()
        self._last_frontiers: FrontierResult | None = None
        self._snapshot_every = 0
        self._next_snapshot_pose = 0
        self._scorer = TruthScorer(truth) if truth is not None else None
        self._fetch_lock = threading.Lock()
        self._fetch_thread: threading.Thread | None = None
        self._fetched: Any = None  # ModelInfo or OccdiffError, handed over by the fetch thread
        self._next_fetch = 0.0
        # told after each pose (``on_pose(loop, record)``) and each round whose requests have all ended
        # (``on_round(loop, round)``), on the loop's thread: a live view (occdiff.client.view)
        self.observers: list[Any] = []
        self._event(self.status, "no prediction client" if self.status == "disabled" else "fetching the model")
        if self.status == "waiting":
            self._start_fetch()

    # ------------------------------------------------------------------ availability
    def _event(self, status: str, reason: str) -> None:
        self.events.append({"pose": self._pose, "t_s": round(time.monotonic() - self._t0, 3), "status": status,
                            "reason": reason})

    def _set_status(self, status: Status, reason: str) -> None:
        if status != self.status:
            log.info("predictions %s at pose %d: %s", status, self._pose, reason)
            self.status = status
            self._event(status, reason)

    def _start_fetch(self) -> None:
        assert self.client is not None
        client = self.client

        def fetch() -> None:
            try:
                out: Any = client.model_info(timeout_s=min(5.0, self.config.deadline_s), refresh=True)
            except OccdiffError as exc:
                out = exc
            except Exception as exc:  # never let a transport bug escape a thread silently
                out = OccdiffError(f"model description failed: {type(exc).__name__}: {exc}")
            with self._fetch_lock:
                self._fetched = out

        self._next_fetch = time.monotonic() + self.config.geometry_retry_s
        self._fetch_thread = threading.Thread(target=fetch, name="occdiff-robot-model", daemon=True)
        self._fetch_thread.start()

    def _check_fetch(self) -> None:
        if self.geometry is not None or self.client is None or self.status == "disabled":
            return
        with self._fetch_lock:
            got, self._fetched = self._fetched, None
        if got is None:
            if (self._fetch_thread is None or not self._fetch_thread.is_alive()) and time.monotonic() >= self._next_fetch:
                self._start_fetch()
            return
        if isinstance(got, OccdiffError):
            self._set_status("unavailable", f"no model description: {got.message}")
            return
        geo = got.geometry
        if not math.isclose(geo.voxel_size, self.primary.resolution, rel_tol=1e-9):
            self._set_status("disabled", f"the server's cubes have {geo.voxel_size} m voxels, the map "
                             f"{self.primary.resolution} m (cubes are cut without resampling)")
            return
        self.geometry, self.model_id = geo, got.model_id
        self.max_samples = got.max_samples
        self.serves_probability = got.probability
        ranges = got.raw.get("training_ranges")
        h = ranges.get("sensor_height_m") if isinstance(ranges, dict) else None
        if isinstance(h, list | tuple) and len(h) == 2 and all(isinstance(v, int | float) for v in h):
            self.trained_sensor_height = (float(h[0]), float(h[1]))
        self.frequency_calibration, self.frequency_calibration_occupied_only = _frequency_maps(
            got.raw.get("calibration"))
        queue = got.raw.get("max_queue_samples")
        self.max_in_flight_samples = queue if type(queue) is int and queue >= 1 else None
        self._set_status("waiting", f"model {got.model_id}, cube {geo.shape}, at most {got.max_samples} "
                         f"sample(s) per request, queue {self.max_in_flight_samples or 'unstated'}")

    def _frequency(self, occupied: Any, *, occupied_only: bool = False) -> npt.NDArray[np.float32]:
        """The samples' occupied fraction, through the model's frequency calibration when it has one (its
        occupied-only map for a cube sent with no free voxel, when it has that)."""
        freq: npt.NDArray[np.float32] = sample_frequency(occupied)
        cmap = self.frequency_calibration
        if occupied_only and self.frequency_calibration_occupied_only is not None:
            cmap = self.frequency_calibration_occupied_only
        return freq if cmap is None else cmap(freq)

    # ------------------------------------------------------------------ one pose
    def process(self, frame: Frame) -> PoseRecord:
        """Map one scan, merge finished predictions, submit a round when due, evaluate when due."""
        cfg = self.config
        self._pose = frame.index if frame.index > self._pose else self._pose + 1
        tm: dict[str, float] = {}
        t_pose = t = time.perf_counter()
        for name, m in self.maps.items():
            t1 = time.perf_counter()
            m.insert_scan(frame.points, frame.origin, max_range=cfg.max_range)
            tm[f"insert_{name}"] = (time.perf_counter() - t1) * 1e3
        self.trajectory.append((float(frame.origin[0]), float(frame.origin[1]), float(frame.origin[2])))
        rg = cfg.region_geometry
        self.explored.add(rg.origin_for_center(frame.origin), rg.shape)
        tm["insert"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        self._check_fetch()
        self.poll()
        tm["merge"] = (time.perf_counter() - t) * 1e3
        if cfg.predict_every and self._pose >= self._next_round_pose and self.geometry is not None:
            if time.monotonic() < self._hold_until:  # shed: the server asked us to wait
                self.counts["rounds_deferred_overloaded"] += 1
            elif len(self._rounds) < cfg.max_rounds_in_flight:
                self._submit_round(frame, tm)
                self._next_round_pose = self._pose + cfg.predict_every
            else:
                self.counts["rounds_deferred_busy"] += 1
        if cfg.metrics_every and self.truth is not None and self._pose % cfg.metrics_every == 0:
            t = time.perf_counter()
            self.history.append(self.evaluate())
            tm["metrics"] = (time.perf_counter() - t) * 1e3
        tm["total"] = (time.perf_counter() - t_pose) * 1e3
        for k, v in tm.items():
            self.timings[k].append(v)
        rec = PoseRecord(self._pose, float(frame.stamp), self.trajectory[-1], len(frame.points), self.status,
                         self.in_flight(), {k: round(v, 3) for k, v in tm.items()})
        self.poses.append(rec)
        for o in self.observers:
            o.on_pose(self, rec)
        return rec

    def _submit_round(self, frame: Frame, tm: dict[str, float]) -> None:
        cfg, geo, client = self.config, self.geometry, self.client
        assert geo is not None and client is not None
        floor_top = self._check_sensor_height(frame.origin)
        centres: list[tuple[str, Any, int]] = []
        if cfg.robot_centric:
            centres.append(("rc", frame.origin, cfg.rc_samples))
        frontiers = None
        if cfg.frontier_centric:
            t = time.perf_counter()
            try:
                frontiers = select_frontiers(self.primary, frame.origin, cfg.frontier, exploration_direction=frame.yaw)
            except GeometryError as exc:  # e.g. the robot stands outside anything mapped yet
                log.warning("frontier selection failed at pose %d: %s", self._pose, exc.message)
            tm["frontiers"] = (time.perf_counter() - t) * 1e3
            if frontiers is not None:
                self._last_frontiers = frontiers
                centres += [("fc", f.position, cfg.fc_samples) for f in frontiers.frontiers]
        if not centres:
            return
        t = time.perf_counter()
        rnd = _Round(self._round_ids, self._pose, set(), frontiers, [])
        self._round_ids += 1
        for kind, centre, n in centres:
            if cfg.cube_anchor_m is not None and floor_top is not None:
                centre = np.array([centre[0], centre[1], floor_top + cfg.cube_anchor_m], dtype=np.float64)
            cube, origin = self.primary.extract_cube(centre, geo, view="sensor")
            unknown = float(np.count_nonzero(cube == UNKNOWN)) / cube.size
            occupied_only = is_occupied_only(cube == FREE)
            # a cube's samples in requests the server accepts (its max_samples), merged one by one as they come
            for part in split_samples(n, self.max_samples):
                seed = (cfg.seed * 1_000_003 + self._request_seq) % (1 << 31)
                self._request_seq += 1
                try:
                    req = PredictRequest.from_cube(cube, request_id=client.new_request_id(),
                                                   robot_id=client.config.robot_id, geometry=geo, origin=origin,
                                                   n_samples=part, steps=cfg.steps, sampler=cfg.sampler,
                                                   seed=seed, probability=cfg.pmm_probability == "model"
                                                   and self.serves_probability)
                except OccdiffError as exc:  # the request itself is wrong (a bug or a bad model geometry)
                    self.counts["submit_errors"] += 1
                    self._set_status("unavailable", f"request rejected before sending: {exc.message}")
                    continue
                rec = PredictionRecord(req.request_id, rnd.id, kind, tuple(int(v) for v in origin), part,  # type: ignore[arg-type]
                                       self._pose, unknown, occupied_only=occupied_only)
                self.predictions[req.request_id] = rec
                rnd.pending.add(req.request_id)
                with self._send_lock:
                    self._backlog.append((req, rnd.id))
                self.counts[f"submitted_{kind}"] += 1
            rnd.cubes.append((tuple(int(v) for v in origin), geo.shape, kind))  # type: ignore[arg-type]
            if kind == "fc":
                self.frontier_region.add(tuple(int(v) for v in origin), geo.shape)  # type: ignore[arg-type]
        if rnd.pending:
            self._rounds[rnd.id] = rnd
            self.counts["rounds"] += 1
        self._send_backlog()
        tm["submit"] = (time.perf_counter() - t) * 1e3

    def _check_sensor_height(self, origin: npt.NDArray[np.float64], *, radius_m: float = 7.0,
                             depth_m: float = 2.5) -> float | None:
        """Estimate the floor under the robot from the map (:func:`floor_below` in a box ``radius_m``
        around and ``depth_m`` below the sensor: a LiDAR sees the floor only some metres away, not
        under itself); returns its surface's z (None: no floor found). Warn once when the sensor's
        height above it lies outside the model card's ``sensor_height_m`` (by more than half a voxel):
        with cubes cut around the sensor (``cube_anchor_m`` None) the floor would sit where the model never
        saw one; with cubes cut from the floor the view is still one it never saw."""
        res = self.primary.resolution
        r, d = int(math.ceil(radius_m / res)), int(math.ceil(depth_m / res))
        c = np.floor(np.asarray(origin) / res).astype(np.int64)
        lo = (int(c[0]) - r, int(c[1]) - r, int(c[2]) - d)
        k = floor_below(self.primary.cut_box(lo, (d, 2 * r + 1, 2 * r + 1), "sensor"))
        if k is None:
            return None
        floor_top = (lo[2] + k + 1) * res
        trained = self.trained_sensor_height
        if trained is None or (self.sensor_height is not None and self.sensor_height["warned"]):
            return floor_top
        height = float(origin[2]) - floor_top
        outside = not (trained[0] - res / 2 <= height <= trained[1] + res / 2)
        self.sensor_height = {"estimate_m": round(height, 3), "floor_top_z_m": round(floor_top, 3),
                              "pose": self._pose, "trained_m": list(trained), "warned": outside}
        if outside:
            z_below = self.geometry.z_below if self.geometry is not None else None
            if self.config.cube_anchor_m is None:
                why = (f"and the cube is cut from {z_below} m below the sensor, so the floor falls where the model "
                       "never saw one: predictions will be poor")
            else:
                why = (f"; cubes are cut as if the sensor stood {self.config.cube_anchor_m} m above the floor, but "
                       "the model never saw the scene from this height: predictions may be poorer")
            log.warning("the sensor is %.2f m above the floor under the robot (pose %d: sensor at z = %.2f m, floor "
                        "top at z = %.2f m, from the map); the model was trained with the sensor %.2f-%.2f m above "
                        "the floor, %s", height, self._pose, float(origin[2]), floor_top, trained[0], trained[1], why)
            self._event(self.status, f"sensor {height:.2f} m above the floor, trained {trained[0]:.2f}-"
                        f"{trained[1]:.2f} m")
        return floor_top

    def _send_backlog(self) -> None:
        """Send cut requests while their samples fit beside those in flight in the server's queue (one
        request at least). Runs on the loop's thread and, as answers come, on the client's."""
        client, limit = self.client, self.max_in_flight_samples
        assert client is not None
        with self._send_lock:
            while self._backlog:
                req, round_id = self._backlog[0]
                if limit is not None and self._samples_in_flight and self._samples_in_flight + req.n_samples > limit:
                    return  # the server holds no more: the rest waits for answers
                self._backlog.popleft()
                self._samples_in_flight += req.n_samples
                try:
                    client.submit(req, deadline_s=self.config.deadline_s, callback=self._on_result,
                                  tag=("occdiff-robot", id(self), round_id))
                except OccdiffError as exc:  # recorded by the loop's thread, in poll()
                    self._samples_in_flight -= req.n_samples
                    self._unsent.append((req.request_id, round_id, exc))

    def _on_result(self, res: PredictionResult) -> None:
        """The client's callback (its thread): free the samples' room and send what waits for it; the
        result itself is merged by :meth:`poll` on the loop's thread."""
        with self._send_lock:
            self._samples_in_flight = max(0, self._samples_in_flight - res.request.n_samples)
        self._send_backlog()

    # ------------------------------------------------------------------ results
    def poll(self) -> int:
        """Merge every finished prediction (never waits); returns how many results were handled."""
        if self.client is None:
            return 0
        n = 0
        while self._unsent:
            req_id, round_id, exc = self._unsent.popleft()
            self.counts["submit_errors"] += 1
            self._fail(self.predictions[req_id], round_id, exc.code, exc.message)
        for res in self.client.poll():
            tag = res.tag
            if not (isinstance(tag, tuple) and len(tag) == 3 and tag[0] == "occdiff-robot" and tag[1] == id(self)):
                continue  # someone else's request on a shared client
            self._handle(res, tag[2])
            n += 1
        return n

    def _handle(self, res: PredictionResult, round_id: int) -> None:
        rec = self.predictions.get(res.request_id)
        if rec is None:
            return
        rec.transport, rec.server, rec.attempts = res.transport, res.server, res.attempts
        rec.latency_s = round(res.latency_s, 4)
        if not res.ok:
            err = res.error
            if isinstance(err, Overloaded) and err.retry_after_s:  # honour Retry-After: the next round waits
                self._hold_until = max(self._hold_until, time.monotonic() + min(err.retry_after_s, MAX_HOLD_S))
            self._fail(rec, round_id, err.code if err is not None else "unknown", err.message if err is not None else "")
            return
        resp = res.response
        assert resp is not None and self.geometry is not None
        t = time.perf_counter()
        try:
            occupied = resp.occupied()
            prob = (resp.probability_cube() if self.config.pmm_probability == "model"
                    else self._frequency(occupied, occupied_only=rec.occupied_only)
                    if self.config.pmm_probability == "frequency" else None)
            for name, m in self.maps.items():
                rec.merged_voxels[name] = m.merge(resp.origin, resp.geometry, occupied, method=name,
                                                  probability=prob if name == "pmm" else None)
        except OccdiffError as exc:  # a reply that does not fit the map: count it, keep mapping
            self._fail(rec, round_id, exc.code, exc.message)
            return
        rec.ok = True
        rec.merge_ms = round((time.perf_counter() - t) * 1e3, 3)
        rec.queued_s, rec.compute_s = resp.timings.queued_s, resp.timings.compute_s
        rec.batch_size = resp.timings.batch_size
        self.timings["merge_cube"].append(rec.merge_ms)
        self.counts[f"ok_{rec.kind}"] += 1
        self._set_status("available", f"prediction {res.request_id} merged")
        self._finish(rec, round_id)

    def _fail(self, rec: PredictionRecord, round_id: int, code: str, message: str) -> None:
        rec.ok, rec.error, rec.message = False, code, message
        self.counts[f"failed_{code}"] += 1
        if self.first_failure is None:
            self.first_failure = {"request_id": rec.request_id, "pose": self._pose, "code": code, "message": message}
        self._set_status("unavailable", f"{code}: {message}")
        self._finish(rec, round_id)

    def _finish(self, rec: PredictionRecord, round_id: int) -> None:
        rec.merged_pose = self._pose
        rnd = self._rounds.get(round_id)
        if rnd is None:
            return
        rnd.pending.discard(rec.request_id)
        if rec.ok:
            rnd.ok += 1
        else:
            rnd.failed += 1
        if not rnd.pending:
            del self._rounds[round_id]
            if rnd.ok:
                self._maybe_snapshot(rnd)
            for o in self.observers:
                o.on_round(self, rnd)

    # ------------------------------------------------------------------ snapshots
    def _maybe_snapshot(self, rnd: _Round | None, *, final: bool = False) -> None:
        cfg = self.config
        if cfg.snapshots == 0 or (not final and len(self.snapshots) >= cfg.snapshots):
            return
        if not final:
            if not self._snapshot_every:
                total = max(1, len(self.source))
                self._snapshot_every = max(1, total // cfg.snapshots)
                self._next_snapshot_pose = self._snapshot_every // 2
            if self._pose < self._next_snapshot_pose:
                return
            self._next_snapshot_pose = self._pose + self._snapshot_every
        title = f"pose {self._pose}" + (" (end of the run)" if final else "")
        if rnd is not None:
            title += f": the round sent at pose {rnd.pose} merged ({rnd.ok} cube(s))"
        self.snapshots.append(self.snapshot(rnd, title=title))

    def snapshot(self, rnd: Any = None, *, title: str = "") -> MapSnapshot:
        """The primary map around the robot now, with the frontiers and cubes of round ``rnd``."""
        cfg, res = self.config, self.primary.resolution
        robot = np.asarray(self.trajectory[-1])
        h = int(math.ceil(cfg.snapshot_half_extent / res))
        oz = cfg.region_geometry.origin_for_center(robot)[2]
        c = np.floor(robot / res).astype(int)
        lo = (int(c[0]) - h, int(c[1]) - h, oz)
        fr = rnd.frontiers if rnd is not None and rnd.frontiers is not None else self._last_frontiers
        return take_snapshot(self.primary, lo, (cfg.region_geometry.nz, 2 * h, 2 * h), robot=robot,
                             trajectory=np.asarray(self.trajectory), title=title, pose_index=self._pose,
                             frontiers=fr.positions if fr is not None else np.zeros((0, 3)),
                             vertices=fr.vertices if fr is not None else np.zeros((0, 3)),
                             cubes=list(rnd.cubes) if rnd is not None else [])

    # ------------------------------------------------------------------ evaluation
    def evaluate(self) -> dict[str, Any]:
        """Map quality now (:meth:`TruthScorer.score <occdiff.client.scoring.TruthScorer.score>` over the
        ``explored`` and ``frontier`` regions), stamped with the pose and the run's time."""
        out: dict[str, Any] = {"pose": self._pose, "t_s": round(time.monotonic() - self._t0, 3)}
        if self._scorer is not None:
            out.update(self._scorer.score({"explored": self.explored, "frontier": self.frontier_region},
                                          self.primary, self.maps))
        return out

    # ------------------------------------------------------------------ whole runs
    def in_flight(self) -> int:
        """Requests of this loop submitted and not finished."""
        return sum(len(r.pending) for r in self._rounds.values())

    def drain(self, timeout_s: float) -> bool:
        """Merge what is still in flight, waiting up to ``timeout_s``; True when nothing is left."""
        end = time.monotonic() + timeout_s
        while True:
            self._check_fetch()
            self.poll()
            if not self._rounds or time.monotonic() >= end:
                return not self._rounds
            time.sleep(0.05)

    def _wait_until(self, when: float) -> None:
        """Sleep until ``when`` (monotonic seconds), merging predictions as they arrive."""
        while True:
            left = when - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(0.05, left))
            self.poll()

    def _pace_realtime(self, stamp: float) -> None:
        """Wait until ``stamp`` is due on the wall clock (the first frame's stamp is due at once)."""
        now = time.monotonic()
        if self._pace_origin is None:
            self._pace_origin = (now, float(stamp))
        due = self._pace_origin[0] + (float(stamp) - self._pace_origin[1]) / self.config.rate
        if now > due + 0.005:
            self.counts["poses_late"] += 1
            self._pace_lag_s = max(self._pace_lag_s, now - due)
        else:
            self._wait_until(due)

    def _wait_for_model(self) -> None:
        """Lockstep: wait (up to ``deadline_s``) for the model description before the first pose."""
        if self.client is None or self.status == "disabled" or self.config.predict_every == 0:
            return
        t = time.monotonic()
        end = t + self.config.deadline_s
        while self.geometry is None and self.status == "waiting" and time.monotonic() < end:
            time.sleep(0.02)
            self._check_fetch()
        self._lockstep_wait_s += time.monotonic() - t

    def _wait_lockstep(self) -> None:
        """Lockstep: wait until every round sent so far is answered and any Retry-After has passed.
        Each request ends by its deadline, so the wait ends; the bound only guards against a client
        that never answers."""
        t = time.monotonic()
        bound = t + self.config.deadline_s * (self.in_flight() + 1) + 1.0
        while self._rounds and time.monotonic() < bound:
            self._wait_until(time.monotonic() + 0.02)
        if self._hold_until > time.monotonic():
            self._wait_until(self._hold_until)
        self._lockstep_wait_s += time.monotonic() - t

    def pacing_summary(self) -> dict[str, Any]:
        """How the run was timed: the mode and what it cost."""
        cfg = self.config
        out: dict[str, Any] = {"mode": cfg.pacing}
        if cfg.pacing == "realtime":
            out.update(rate=cfg.rate, poses_late=self.counts["poses_late"], max_lag_s=round(self._pace_lag_s, 3))
        elif cfg.pacing == "lockstep":
            out["waited_s"] = round(self._lockstep_wait_s, 3)
        if cfg.pace_s is not None:
            out["pace_s"] = cfg.pace_s
        return out

    def frames(self) -> Iterable[Frame]:
        """The source's frames (cut to ``max_poses``)."""
        for i, f in enumerate(self.source):
            if self.config.max_poses is not None and i >= self.config.max_poses:
                return
            yield f

    def run(self, *, progress: bool = True, description: str | None = None) -> dict[str, Any]:
        """Drive the whole source, drain, evaluate; returns :meth:`summary`."""
        total = len(self.source)
        if self.config.max_poses is not None:
            total = min(total, self.config.max_poses)
        bar = None
        if progress:
            from occdiff.shared.progress import progress_bar

            bar = progress_bar(total=total, desc=description or f"robot {self.source.name}", unit="pose", leave=True)
        try:
            if self.config.pacing == "lockstep":
                self._wait_for_model()
            t_src = time.perf_counter()
            for frame in self.frames():
                self.timings["source"].append((time.perf_counter() - t_src) * 1e3)
                if self.config.pacing == "realtime":
                    self._pace_realtime(frame.stamp)
                t_pose = time.monotonic()
                rec = self.process(frame)
                if self.config.pace_s is not None:
                    self._wait_until(t_pose + self.config.pace_s)
                if self.config.pacing == "lockstep":
                    self._wait_lockstep()
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(self._postfix(rec), refresh=False)
                t_src = time.perf_counter()
            if bar is not None and self._rounds:
                bar.set_postfix_str(f"waiting for {self.in_flight()} prediction(s)")
            t = time.perf_counter()
            drained = self.drain(self.config.drain_s) if self.client is not None else True
            self.timings["drain"].append((time.perf_counter() - t) * 1e3)
            if not drained:
                self.counts["undrained"] += self.in_flight()
            self._maybe_snapshot(None, final=True)
            if self.truth is not None:
                self.history.append(self.evaluate())
        finally:
            if bar is not None:
                bar.close()
        return self.summary()

    def _postfix(self, rec: PoseRecord) -> str:
        ok = self.counts["ok_rc"] + self.counts["ok_fc"]
        s = f"pred {self.status} merged {ok} in-flight {self.in_flight()}"
        last = self.history[-1] if self.history else None
        if last and "explored" in last:
            bl = last["explored"]["bl"]["iou"]
            mm = last["explored"][self.config.merge[0]]["iou"]
            if bl is not None and mm is not None:
                s += f" IoU bl {bl:.3f} {self.config.merge[0]} {mm:.3f}"
        return s

    def summary(self) -> dict[str, Any]:
        """Everything a report needs, JSON-ready (:func:`~occdiff.client.summary.run_summary`)."""
        return run_summary(self)

    def close(self) -> None:
        """Stop the background model fetch (the client is the caller's to close)."""
        t = self._fetch_thread
        if t is not None and t.is_alive():
            t.join(timeout=6.0)

    def __enter__(self) -> RobotLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _frequency_maps(cal: Any) -> tuple[CalibrationMap | None, CalibrationMap | None]:
    """The frequency maps in a server's ``calibration`` info (general, occupied-only); a map that does not
    parse is left out with a warning (the robot then merges raw frequencies there)."""
    if not isinstance(cal, dict):
        return None, None
    regime = cal.get(OCCUPIED_ONLY)
    found: list[CalibrationMap | None] = []
    for where, d in (("", cal.get("frequency")),
                     (f" ({OCCUPIED_ONLY})", regime.get("frequency") if isinstance(regime, dict) else None)):
        m = None
        if d is not None:
            try:
                m = CalibrationMap.from_dict(d)
            except ConfigError as exc:
                log.warning("the server's frequency calibration%s is unusable, merging raw frequencies: %s",
                            where, exc.message)
        found.append(m)
    return found[0], found[1]
