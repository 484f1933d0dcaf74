"""The robot loop's state as view frames: what the live view logs, when, under which names, with no
viewer involved (:mod:`occdiff.client.view.rerun_sink` turns frames into rerun calls).

Entities (map frame, metres; z up):

=============================  ==========  ====================================================
``world/map/observed``         points      occupied voxels of the sensor map, green by height
``world/map/predicted``        points      never observed, occupied in the merged map, red by
                                           probability (light at the threshold, deep red at 1)
``world/frontiers``            points      the round's selected frontiers, yellow
``world/frontier_graph``       points      the frontier search's other vertices, gray
``world/cubes``                boxes       the round's cubes, robot-centric blue, frontier-centric
                                           orange, labelled ``rc`` / ``fc``
``world/trajectory``           line strip  the sensor's path so far, purple
``world/robot``                points      the sensor now
``metrics/round/*``            scalars     per round: requests, merged, failed, merged_voxels,
                                           latency_s_median, latency_s_max
``metrics/map/*``              scalars     observed_voxels, predicted_voxels (before thinning)
``metrics/iou/REGION/MAP``     scalars     each evaluation's IoU (``bl``, ``pmm``, ``osmm``)
``events``                     text        prediction availability changes
=============================  ==========  ====================================================

Timelines: ``pose`` (the pose index) on everything; ``round`` (the round's id) also on round frames,
one per prediction round whose requests have all ended, logged when it ends. The map is also logged
without a round every ``map_every`` poses when no round ended in between (a run without a server)
and once at the end. Layers above ``max_points`` voxels are thinned (:func:`~occdiff.client.view.layers.thin`).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from occdiff.client.view.layers import (
    TRAJECTORY_COLOR,
    cube_boxes,
    frontier_layers,
    map_layers,
    round_metrics,
    thin,
)

__all__ = ["Entry", "FrameBuilder", "LiveView", "Sink", "ViewFrame"]

log = logging.getLogger(__name__)

Kind = Literal["points", "boxes", "strip", "scalar", "text", "coordinates"]
ROBOT_RADIUS_M = 0.2
FRONTIER_RADIUS_M = 0.15
VERTEX_RADIUS_M = 0.05
TRAJECTORY_RADIUS_M = 0.03


@dataclass
class Entry:
    """One thing logged: an entity ``path``, what it is (``kind``) and its arrays (``data``)."""

    path: str
    kind: Kind
    data: dict[str, Any]


@dataclass
class ViewFrame:
    """Entries logged at one moment: ``times`` (``{"pose": p}``, ``{"pose": p, "round": r}``, or
    empty for static data) and ``kind`` (``static``, ``pose``, ``map``, ``round``, ``final``)."""

    kind: str
    times: dict[str, int]
    entries: list[Entry] = field(default_factory=list)

    def entry(self, path: str) -> Entry | None:
        return next((e for e in self.entries if e.path == path), None)


class Sink(Protocol):
    def put(self, frame: ViewFrame) -> None: ...
    def close(self) -> None: ...
    def linger(self) -> None: ...
    def describe(self) -> str: ...


def _points(path: str, layer: Any, radius: float) -> Entry:
    return Entry(path, "points", {"positions": layer.positions, "colors": layer.colors, "radii": radius})


class FrameBuilder:
    """Frames from a :class:`~occdiff.client.robot.RobotLoop`'s state.

    Args:
        max_points: the most voxels one layer shows.
        map_every: poses after which the map is logged again when no round ended meanwhile.
        max_trajectory: the most trajectory points one strip holds (thinned, the latest kept).
    """

    def __init__(self, *, max_points: int = 200_000, map_every: int = 10, max_trajectory: int = 10_000) -> None:
        for name, v in (("max_points", max_points), ("map_every", map_every), ("max_trajectory", max_trajectory)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        self.max_points, self.map_every, self.max_trajectory = max_points, map_every, max_trajectory
        self._last_map_pose: int | None = None
        self._n_history = 0
        self._n_events = 0
        self._n_predictions = 0
        self._by_round: dict[int, list[Any]] = {}
        self.rounds = 0
        self.thinned = 0  # frames where a layer was thinned

    # ------------------------------------------------------------------ pieces
    @staticmethod
    def static() -> ViewFrame:
        return ViewFrame("static", {}, [Entry("world", "coordinates", {"up": "z"})])

    @staticmethod
    def _pose_index(loop: Any) -> int:
        return int(loop.poses[-1].index) if loop.poses else 0

    def _map_entries(self, loop: Any) -> list[Entry]:
        merged = loop.counts["ok_rc"] + loop.counts["ok_fc"] > 0  # else the map holds no prediction
        layers = map_layers(loop.primary, max_points=self.max_points, predicted=merged)
        if layers.observed.shown < layers.observed.total or layers.predicted.shown < layers.predicted.total:
            self.thinned += 1
        r = layers.resolution / 2
        out = [_points("world/map/observed", layers.observed, r), _points("world/map/predicted", layers.predicted, r),
               Entry("metrics/map/observed_voxels", "scalar", {"value": float(layers.observed.total)}),
               Entry("metrics/map/predicted_voxels", "scalar", {"value": float(layers.predicted.total)})]
        traj = np.asarray(loop.trajectory, dtype=np.float64).reshape(-1, 3)
        keep = thin(len(traj), self.max_trajectory)
        if keep is not None:
            traj = traj[keep]
        out.append(Entry("world/trajectory", "strip", {"strips": [traj], "colors": [TRAJECTORY_COLOR],
                                                       "radii": TRAJECTORY_RADIUS_M}))
        return out

    @staticmethod
    def _robot(loop: Any) -> Entry:
        pos = np.asarray(loop.trajectory[-1:], dtype=np.float64).reshape(-1, 3)
        return Entry("world/robot", "points", {"positions": pos, "colors": [TRAJECTORY_COLOR],
                                               "radii": ROBOT_RADIUS_M})

    def _round_records(self, loop: Any, round_id: int) -> list[Any]:
        preds = loop.predictions
        for rec in itertools.islice(preds.values(), self._n_predictions, None):
            self._by_round.setdefault(int(rec.round), []).append(rec)
        self._n_predictions = len(preds)
        return self._by_round.pop(round_id, [])

    # ------------------------------------------------------------------ events
    def pose(self, loop: Any, rec: Any) -> list[ViewFrame]:
        """After a pose: the robot, new evaluations and events, and the map when it is due."""
        p = int(rec.index)
        f = ViewFrame("pose", {"pose": p}, [self._robot(loop)] if loop.trajectory else [])
        f.entries += self._news(loop)
        out = [f]
        if self._last_map_pose is None or p - self._last_map_pose >= self.map_every:
            self._last_map_pose = p
            out.append(ViewFrame("map", {"pose": p}, self._map_entries(loop)))
        return out

    def _news(self, loop: Any) -> list[Entry]:
        """Evaluations and availability events the loop recorded since the last call."""
        out: list[Entry] = []
        for h in loop.history[self._n_history:]:
            for region, views in h.items():
                if not isinstance(views, dict):
                    continue
                for name, scores in views.items():
                    if isinstance(scores, dict) and scores.get("iou") is not None:
                        out.append(Entry(f"metrics/iou/{region}/{name}", "scalar", {"value": float(scores["iou"])}))
        self._n_history = len(loop.history)
        for ev in loop.events[self._n_events:]:
            out.append(Entry("events", "text", {"text": f"pose {ev['pose']}: predictions {ev['status']}: {ev['reason']}",
                                                "level": "WARN" if ev["status"] == "unavailable" else "INFO"}))
        self._n_events = len(loop.events)
        return out

    def round(self, loop: Any, rnd: Any) -> ViewFrame:
        """A round whose requests have all ended: the map after it, its frontiers and cubes, its metrics."""
        p = self._pose_index(loop)
        self._last_map_pose = p
        self.rounds += 1
        frontiers, vertices = frontier_layers(rnd.frontiers)
        boxes = cube_boxes(rnd.cubes, loop.primary.resolution)
        f = ViewFrame("round", {"pose": p, "round": int(rnd.id)}, self._map_entries(loop))
        f.entries += [_points("world/frontiers", frontiers, FRONTIER_RADIUS_M),
                      _points("world/frontier_graph", vertices, VERTEX_RADIUS_M),
                      Entry("world/cubes", "boxes", {"mins": boxes.mins, "sizes": boxes.sizes, "colors": boxes.colors,
                                                     "labels": boxes.labels}),
                      self._robot(loop)]
        metrics = round_metrics(self._round_records(loop, int(rnd.id)), loop.config.merge[0])
        metrics["sent_at_pose"] = float(rnd.pose)
        f.entries += [Entry(f"metrics/round/{k}", "scalar", {"value": v}) for k, v in metrics.items()]
        return f

    def final(self, loop: Any) -> ViewFrame | None:
        """The map at the end of the run, with the evaluations and events since the last pose (None
        before the first pose)."""
        if not loop.poses:
            return None
        return ViewFrame("final", {"pose": self._pose_index(loop)}, self._map_entries(loop) + self._news(loop))


class LiveView:
    """A robot loop observer that hands frames to a sink; errors of its own are counted and logged,
    never raised into the loop."""

    def __init__(self, builder: FrameBuilder, sink: Sink) -> None:
        self.builder, self.sink = builder, sink
        self.errors = 0
        self._loop: Any = None
        self._closed = False
        sink.put(builder.static())

    def attach(self, loop: Any) -> None:
        """Observe ``loop`` (a :class:`~occdiff.client.robot.RobotLoop`)."""
        self._loop = loop
        loop.observers.append(self)

    def _guard(self, fn: Any, *args: Any) -> None:
        try:
            fn(*args)
        except Exception:
            self.errors += 1
            if self.errors == 1:
                log.exception("the live view failed to build a frame (the loop goes on; further failures counted)")

    def _put(self, frames: list[ViewFrame | None]) -> None:
        for f in frames:
            if f is not None:
                self.sink.put(f)

    def on_pose(self, loop: Any, rec: Any) -> None:
        self._guard(lambda: self._put(list(self.builder.pose(loop, rec))))

    def on_round(self, loop: Any, rnd: Any) -> None:
        self._guard(lambda: self._put([self.builder.round(loop, rnd)]))

    def describe(self) -> str:
        return self.sink.describe()

    def close(self) -> None:
        """Log the end of the run's map, then flush and close the sink."""
        if self._closed:
            return
        self._closed = True
        if self._loop is not None:
            loop = self._loop
            self._guard(lambda: self._put([self.builder.final(loop)]))
            if self in loop.observers:
                loop.observers.remove(self)
        self.sink.close()

    def linger(self) -> None:
        """After the run's report: a served view stays up until Ctrl-C (when asked to linger); then it stops."""
        self.close()
        self.sink.linger()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
