"""A live transform buffer: ``/tf``, ``/tf_static`` and odometry as they arrive, looked up at a
cloud's stamp (linear in position, slerp in rotation, through the chain of frames).

It keeps the lookup of :mod:`occdiff.client.recordings` (one implementation of chains and
interpolation) and adds what a live robot needs: transforms arrive in any order and from
several threads, history older than ``cache_s`` is dropped, and a frame that changes its parent
is an error in the log and a count, never an exception. :meth:`TfBuffer.explain` says why a
lookup failed.
"""

from __future__ import annotations

import bisect
import logging
import threading
from collections import Counter
from typing import Any, Literal

from occdiff.client.recordings import Transform, _Edge, _frame_id, _TfBuffer
from occdiff.shared.errors import DataError

__all__ = ["LookupFailure", "TfBuffer"]

log = logging.getLogger(__name__)

LookupFailure = Literal["unknown_frame", "not_connected", "tf_not_yet", "tf_stale"]


class TfBuffer(_TfBuffer):  # type: ignore[misc]
    """Args:
        max_gap_s: seconds a stamp may lie beyond the transforms of an edge (or inside a gap).
        cache_s: seconds of dynamic history kept per edge, behind its newest transform.
    """

    def __init__(self, max_gap_s: float = 0.2, cache_s: float = 10.0) -> None:
        super().__init__(max_gap_s)
        self.cache_s = float(cache_s)
        self.lock = threading.RLock()
        self.counts: Counter[str] = Counter()

    def add(self, parent: str, child: str, stamp: float, t: Any, q: Any, *, static: bool) -> None:
        parent, child = _frame_id(parent), _frame_id(child)
        if not parent or not child or parent == child:
            self.counts["tf_ignored"] += 1
            return
        try:
            tr = Transform.make(t, q)
        except DataError as exc:
            self.counts["tf_invalid"] += 1
            log.error("transform %s -> %s ignored: %s", parent, child, exc.message)
            return
        with self.lock:
            old_parent = self.parent_of.get(child)
            if old_parent is not None and old_parent != parent:
                self.counts["tf_reparented"] += 1
                log.error("frame %r already has parent %r; a transform from %r ignored", child, old_parent, parent)
                return
            key = (parent, child)
            edge = self.edges.get(key)
            if edge is None:
                edge = self.edges[key] = _Edge(static, [], [], [])
                self.parent_of[child] = parent
            if static or edge.static:
                edge.static = True
                edge.times[:], edge.t[:], edge.q[:] = [stamp], [tr.t], [tr.q]
                return
            j = bisect.bisect_right(edge.times, stamp)
            edge.times.insert(j, stamp)
            edge.t.insert(j, tr.t)
            edge.q.insert(j, tr.q)
            old = bisect.bisect_left(edge.times, edge.times[-1] - self.cache_s)
            if old > 0:
                del edge.times[:old], edge.t[:old], edge.q[:old]

    def lookup(self, target: str, source: str, stamp: float) -> Transform | None:
        with self.lock:
            return super().lookup(target, source, stamp)

    def newest(self, target: str, source: str) -> float | None:
        """The latest stamp for which every dynamic edge between the frames has a transform
        (None when they are not connected; +inf when the chain is all static)."""
        with self.lock:
            chain = self._edges_between(target, source)
            if chain is None:
                return None
            times = [self.edges[k].times[-1] for k in chain if not self.edges[k].static]
            return min(times) if times else float("inf")

    def _edges_between(self, target: str, source: str) -> list[tuple[str, str]] | None:
        branches = self._branches(_frame_id(target), _frame_id(source))
        if branches is None:
            return None
        return [(self.parent_of[f], f) for f in branches[1] + branches[0]]

    def explain(self, target: str, source: str, stamp: float) -> LookupFailure:
        """Why :meth:`lookup` found nothing: a frame no transform names, frames in two trees, a
        stamp newer than the transforms (they may still come) or older / in a gap."""
        with self.lock:
            known = set(self.parent_of) | set(self.parent_of.values())
            if _frame_id(source) not in known or _frame_id(target) not in known:
                return "unknown_frame"
            newest = self.newest(target, source)
            if newest is None:
                return "not_connected"
            return "tf_not_yet" if stamp > newest + self.max_gap_s else "tf_stale"
