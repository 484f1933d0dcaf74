"""The batcher's queue and worker: per-robot queues, fair batch forming, deadlines, shedding, latency-budget
admission, isolation and drain (see :mod:`occdiff.server.batcher`)."""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace

import numpy as np

from occdiff.server.batcher.cost_model import BatchCostModel
from occdiff.server.batcher.policy import BatchPolicy
from occdiff.server.batcher.results import BatchObserver, BatchReport, BatchResult
from occdiff.server.jobs import EngineProtocol, Job, run_isolated
from occdiff.shared.errors import DeadlineExceeded, Overloaded, ServerInternal, ShuttingDown

__all__ = ["Batcher"]

log = logging.getLogger(__name__)

Group = tuple[str, int]  # (sampler, steps)


@dataclass(eq=False)
class _Ticket:
    robot_id: str
    job: Job
    received_s: float  # clock time the transport received the request (deadlines, queued_s)
    queued_at: float  # clock time it entered the queue (max_wait)
    deadline_at: float | None
    budget_s: float | None
    future: Future[BatchResult] = field(default_factory=Future)
    waited_s: float = 0.0  # set when it expires
    expected_done: float | None = None  # the cost model's answer time at admission (latency budget), no slack

    @property
    def group(self) -> Group:
        return (self.job.sampler, self.job.steps)

    @property
    def samples(self) -> int:
        return int(self.job.n_samples)


class Batcher:
    """Bounded, fair, deadline-aware dynamic batching over one engine (see the module docstring)."""

    def __init__(self, engine: EngineProtocol, policy: BatchPolicy | None = None, *,
                 clock: Callable[[], float] = time.monotonic, observer: BatchObserver | None = None) -> None:
        self.engine = engine
        self.policy = policy or BatchPolicy()
        self._clock = clock
        self._observer = observer or BatchObserver()
        self._cond = threading.Condition()
        self._robots: OrderedDict[str, deque[_Ticket]] = OrderedDict()  # rotation order = dict order
        self._samples = 0
        self._requests = 0
        self._closing = False
        self._worker: threading.Thread | None = None
        self._reaper: threading.Thread | None = None
        self._stopped = False
        self._batch_started: float | None = None
        self._ema_batch_s: float | None = None
        self._last_seen: dict[str, tuple[float, int]] = {}  # robot -> (last submit, count), for early start
        self._last_batch_end: float | None = None
        self._cost = BatchCostModel()
        self._shed_over_budget = 0
        self._slack_s = 0.0  # how late answers came against the cost model's expectation (moving, >= 0)
        self._running: tuple[int, int] | None = None  # (samples, steps) of the batch in the engine

    # ----------------------------------------------------------------------------------------- public

    def start(self) -> Batcher:
        """Start the worker thread (idempotent)."""
        with self._cond:
            if self._worker is None:
                self._worker = threading.Thread(target=self._loop, name="occdiff-batcher", daemon=True)
                self._worker.start()
                # answers expired requests while the worker is busy inside the engine
                self._reaper = threading.Thread(target=self._reap, name="occdiff-deadlines", daemon=True)
                self._reaper.start()
        return self

    def submit(self, robot_id: str, job: Job, *, received_s: float | None = None,
               deadline_s: float | None = None) -> Future[BatchResult]:
        """Queue one job; ``deadline_s`` is a budget in seconds from ``received_s`` (clock time, default now).

        Raises :class:`Overloaded` (queue full), :class:`ShuttingDown` (draining) or
        :class:`DeadlineExceeded` (a budget already spent) at once instead of queueing.
        """
        now = self._clock()
        received = now if received_s is None else received_s
        deadline_at = None if deadline_s is None else received + deadline_s
        ticket = _Ticket(robot_id=robot_id, job=job, received_s=received, queued_at=now,
                         deadline_at=deadline_at, budget_s=deadline_s)
        evicted: list[_Ticket] = []
        expired: list[_Ticket] = []
        try:
            with self._cond:
                if self._closing:
                    raise ShuttingDown("the server is shutting down and takes no new work; retry on another server")
                if deadline_at is not None and deadline_at <= now:
                    raise DeadlineExceeded(f"the deadline of {deadline_s:g} s had passed before the request was queued",
                                           field="deadline_s")
                expired = self._expire_locked(now)
                late = self._over_budget_locked(ticket, now)
                if late is not None:
                    self._shed_over_budget += 1
                    raise Overloaded(f"the server expects to answer this request in {late[0]:.2f} s, past its latency "
                                     f"budget of {late[2]:.3g} s; retry after {late[1]:.2f} s",
                                     retry_after_s=late[1])
                if self._samples > 0 and self._samples + ticket.samples > self.policy.max_queue_samples:
                    plan = self._plan_eviction_locked(robot_id, ticket.samples)
                    if plan is None:
                        retry = self._retry_after_locked(now)
                        raise Overloaded(f"the queue is full ({self._samples} of {self.policy.max_queue_samples} "
                                         f"samples waiting); retry after {retry:.2f} s", retry_after_s=retry)
                    evicted = plan
                    for victim in evicted:
                        self._remove_locked(victim)
                self._robots.setdefault(robot_id, deque()).append(ticket)
                self._last_seen[robot_id] = (now, self._last_seen.get(robot_id, (now, 0))[1] + 1)
                if len(self._last_seen) > 4096:  # forget robots long gone
                    cutoff = now - 3600.0
                    self._last_seen = {r: v for r, v in self._last_seen.items() if v[0] > cutoff}
                self._samples += ticket.samples
                self._requests += 1
                depth = (self._requests, self._samples)
                self._cond.notify_all()
        except Overloaded:
            self._fail(expired, "deadline_exceeded")  # taken off the queue above: answer them too
            raise
        self._fail(expired, "deadline_exceeded")
        if evicted:
            retry = self.retry_after_s()
            for victim in evicted:
                _set_exception(victim.future, Overloaded(
                    f"evicted from a full queue to make room for another robot's request; retry after {retry:.2f} s",
                    retry_after_s=retry))
            self._observer.on_dropped("overloaded", len(evicted))
        self._observer.on_queue(*depth)
        return ticket.future

    def seed_cost(self, samples: int, steps: int, compute_s: float) -> None:
        """Tell the cost model one timed batch (e.g. from :meth:`Engine.profile` at start-up), so the latency
        budget knows the sizes that real traffic has not formed yet."""
        with self._cond:
            self._cost.observe(samples, steps, compute_s)

    def retry_after_s(self) -> float:
        """A guess, seconds, of when the queue will next have room."""
        with self._cond:
            return self._retry_after_locked(self._clock())

    @property
    def queue_depth(self) -> tuple[int, int]:
        """``(requests, samples)`` waiting (not counting the batch being computed)."""
        with self._cond:
            return (self._requests, self._samples)

    @property
    def closing(self) -> bool:
        return self._closing

    def begin_drain(self) -> None:
        """Refuse new work from now on; queued and running work still completes."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()

    def close(self, *, drain: bool = True, timeout_s: float | None = None) -> bool:
        """Stop: refuse new work, finish the queue (``drain``) within ``timeout_s``, stop the worker.

        What is still queued when the drain gives up (or everything queued, without ``drain``) is
        answered :class:`ShuttingDown`. Returns True when the worker stopped.
        """
        with self._cond:
            self._closing = True
            dropped = [] if drain else self._take_all_locked()
            self._cond.notify_all()
        self._fail(dropped, "shutting_down")
        worker = self._worker
        if worker is None:
            with self._cond:
                dropped = self._take_all_locked()
            self._fail(dropped, "shutting_down")
            return True
        worker.join(timeout_s)
        if worker.is_alive():
            with self._cond:
                dropped = self._take_all_locked()
            self._fail(dropped, "shutting_down")
            worker.join(timeout_s)
        return not worker.is_alive()

    # ----------------------------------------------------------------------------------------- worker

    def _loop(self) -> None:
        try:
            while True:
                batch = self._next_batch()
                if batch is None:
                    return
                self._run(batch)
        finally:
            with self._cond:
                self._stopped = True
                self._cond.notify_all()

    def _reap(self) -> None:
        while True:
            with self._cond:
                if self._stopped:
                    return
                self._cond.wait(self._next_deadline_in_locked())
                expired = self._expire_locked(self._clock())
            self._fail(expired, "deadline_exceeded")

    def _next_batch(self) -> list[_Ticket] | None:
        """Block until a batch is due; None once closing with an empty queue."""
        expired: list[_Ticket] = []
        try:
            with self._cond:
                while True:
                    expired += self._expire_locked(self._clock())
                    head = self._head_locked()
                    if head is None:
                        if self._closing:
                            return None
                        if expired:  # answer those now rather than after the next arrival
                            return []
                        self._cond.wait()
                        continue
                    group = head.group
                    oldest = min(t.queued_at for q in self._robots.values() for t in q if t.group == group)
                    wait = self._start_at_locked(oldest, group) - self._clock()
                    full = (self._group_samples_locked(group) >= self.policy.max_batch_samples
                            or self._budget_full_locked(head, self._clock()))
                    if full or wait <= 0 or self._closing or self._everyone_waiting_locked(group):
                        batch = self._take_batch_locked(group)
                        self._batch_started = self._clock()
                        return batch
                    # wake on a new arrival, or when the oldest has waited long enough
                    self._cond.wait(min(wait, self._next_deadline_in_locked()))
        finally:
            self._fail(expired, "deadline_exceeded")

    def _run(self, batch: list[_Ticket]) -> None:
        batch = [t for t in batch if t.future.set_running_or_notify_cancel()]
        with self._cond:
            depth = (self._requests, self._samples)
        self._observer.on_queue(*depth)
        if not batch:
            return
        sampler, steps = batch[0].group
        samples = sum(t.samples for t in batch)
        self._observer.on_batch_start(len(batch), samples)
        with self._cond:
            self._running = (samples, steps)
        start = self._clock()
        queued = tuple(start - t.received_s for t in batch)
        failed = split = False
        results: list[tuple[_Ticket, BatchResult]] = []
        alone: list[tuple[_Ticket, ServerInternal]] = []  # jobs that failed when run alone
        err: ServerInternal | None = None
        try:
            run = run_isolated(self.engine, [t.job for t in batch])
            outputs, split = run.outputs, run.split
            probability = run.probability or [None] * len(outputs)
            if len(outputs) != len(batch):
                raise RuntimeError(f"engine returned {len(outputs)} results for {len(batch)} jobs")
            compute = self._clock() - start
            for t, out, prob, q in zip(batch, outputs, probability, queued, strict=True):
                if isinstance(out, Exception):
                    alone.append((t, ServerInternal(f"the engine failed on this request: {type(out).__name__}: {out}")))
                    continue
                arr = np.asarray(out, dtype=bool)
                want = (t.samples, *t.job.occupied.shape)
                if arr.shape != want:
                    raise RuntimeError(f"engine returned shape {arr.shape} for a job of shape {want}")
                if t.job.probability and (prob is None or prob.shape != want[1:]):
                    raise RuntimeError(f"engine returned no probability cube of shape {want[1:]} for a job that "
                                       "asked for one")
                results.append((t, BatchResult(occupied=arr, queued_s=max(0.0, q), compute_s=compute,
                                               batch_samples=samples, batch_requests=len(batch),
                                               steps=steps, sampler=sampler, probability=prob)))
        except Exception as exc:  # an engine bug must fail its batch, never the worker
            failed = True
            compute = self._clock() - start
            log.exception("engine failed on a batch of %d jobs", len(batch))
            err = ServerInternal(f"the engine failed on this batch: {type(exc).__name__}: {exc}")
        with self._cond:
            self._batch_started = None
            self._running = None
            self._last_batch_end = self._clock()
            if not failed and not split:  # a split batch's time is several runs', not one batch's
                self._cost.observe(samples, steps, compute)
                late = [self._last_batch_end - t.expected_done for t in batch if t.expected_done is not None]
                if late:
                    self._slack_s = 0.7 * self._slack_s + 0.3 * max(0.0, max(late))
                self._ema_batch_s = compute if self._ema_batch_s is None else 0.7 * self._ema_batch_s + 0.3 * compute
        # metrics first, answers second: whoever reads /metrics after its answer sees its batch counted
        self._observer.on_batch(BatchReport(requests=len(batch), samples=samples, compute_s=compute,
                                            queued_s=queued, sampler=sampler, steps=steps, failed=failed))
        if err is not None:
            for t in batch:
                _set_exception(t.future, err)
            return
        for t, exc in alone:
            _set_exception(t.future, exc)
        for t, result in results:
            if t.future.done():
                continue
            try:
                t.future.set_result(result)
            except Exception:  # InvalidStateError: lost a race with cancel()
                pass

    # ----------------------------------------------------------------------------------------- queue (locked)

    def _head_locked(self) -> _Ticket | None:
        """The first live ticket of the robot whose turn it is."""
        for robot in list(self._robots):
            q = self._robots[robot]
            while q and q[0].future.cancelled():
                self._remove_locked(q[0])
            if q:
                return q[0]
        return None

    def _start_at_locked(self, oldest: float, group: Group) -> float:
        """When a not-yet-full batch should start: ``max_wait_s`` after its oldest request, and with early
        start, while some active robot has nothing queued, no sooner than ``wait_fraction`` of a batch's
        compute time after the engine became free: robots answered by the last batch come straight back,
        and waiting for them keeps closed-loop robots in one batch instead of splitting into cohorts."""
        start = oldest + self.policy.max_wait_s
        if (self.policy.early_start and self._ema_batch_s is not None and self._last_batch_end is not None
                and not self._everyone_waiting_locked(group)):
            start = max(start, self._last_batch_end + self.policy.wait_fraction * self._ema_batch_s)
        return start

    def _everyone_waiting_locked(self, group: Group) -> bool:
        """Whether every recently active robot already has a request of ``group`` queued: waiting longer
        would add latency and gain nothing (a lone robot never pays ``max_wait_s``)."""
        if not self.policy.early_start:
            return False
        now = self._clock()
        window = max(self.policy.active_window_s, 3.0 * (self._ema_batch_s or 0.0))
        # a robot is expected back once it has come back before: one-off ids (a client that names every
        # request anew) never make a batch wait
        active = {r for r, (t, n) in self._last_seen.items() if n >= 2 and now - t <= window}
        waiting = {r for r, q in self._robots.items() if any(t.group == group for t in q)}
        return active <= waiting

    def _group_samples_locked(self, group: Group) -> int:
        return sum(t.samples for q in self._robots.values() for t in q if t.group == group)

    def _take_batch_locked(self, group: Group) -> list[_Ticket]:
        """Fill a batch of ``group`` round-robin: one request per robot per pass, FIFO within a robot."""
        cap = self.policy.max_batch_samples
        batch: list[_Ticket] = []
        served: list[str] = []
        total = 0
        progress = True
        while progress and total < cap:
            progress = False
            for robot in list(self._robots):
                ticket = next((t for t in self._robots[robot] if t.group == group), None)
                if ticket is None or (batch and total + ticket.samples > cap):
                    continue
                self._remove_locked(ticket)
                batch.append(ticket)
                total += ticket.samples
                progress = True
                if robot not in served:
                    served.append(robot)
                if total >= cap:
                    break
        for robot in served:  # served robots go to the back of the rotation
            if robot in self._robots:
                self._robots.move_to_end(robot)
        return batch

    def _remove_locked(self, ticket: _Ticket) -> None:
        q = self._robots.get(ticket.robot_id)
        if q is None:
            return
        try:
            q.remove(ticket)
        except ValueError:
            return
        self._samples -= ticket.samples
        self._requests -= 1
        if not q:
            del self._robots[ticket.robot_id]

    def _take_all_locked(self) -> list[_Ticket]:
        out = [t for q in self._robots.values() for t in q]
        self._robots.clear()
        self._samples = 0
        self._requests = 0
        return out

    def _expire_locked(self, now: float) -> list[_Ticket]:
        out = [t for q in self._robots.values() for t in q if t.deadline_at is not None and t.deadline_at <= now]
        for t in out:
            self._remove_locked(t)
            t.waited_s = now - t.received_s
        return out

    def _next_deadline_in_locked(self) -> float:
        now = self._clock()
        deadlines = [t.deadline_at for q in self._robots.values() for t in q if t.deadline_at is not None]
        return max(0.0, min(deadlines) - now) if deadlines else 3600.0

    def _plan_eviction_locked(self, robot_id: str, samples: int) -> list[_Ticket] | None:
        """Newest tickets of the biggest holders to evict so ``robot_id`` fits, or None when it must be shed."""
        counts = {r: sum(t.samples for t in q) for r, q in self._robots.items()}
        mine = counts.get(robot_id, 0) + samples
        total = self._samples
        cursor = {r: len(q) for r, q in self._robots.items()}
        victims: list[_Ticket] = []
        while total + samples > self.policy.max_queue_samples:
            others = [r for r in counts if r != robot_id and cursor[r] > 0]
            if not others:
                return None
            holder = max(others, key=lambda r: counts[r])
            if counts[holder] <= mine:  # the submitter already holds its share: shed it, not others
                return None
            cursor[holder] -= 1
            victim = self._robots[holder][cursor[holder]]
            victims.append(victim)
            counts[holder] -= victim.samples
            total -= victim.samples
        return victims

    def _budget_locked(self, ticket: _Ticket) -> float | None:
        """The ticket's latency budget, seconds (None: no budget, or no cost model yet for a relative one)."""
        if self.policy.latency_budget_s is not None:
            return self.policy.latency_budget_s
        if self.policy.latency_budget_batches is None:
            return None
        full = self._cost.estimate(self.policy.max_batch_samples, ticket.job.steps)
        return None if full is None else self.policy.latency_budget_batches * full

    def _over_budget_locked(self, ticket: _Ticket, now: float, *,
                            commit: bool = True) -> tuple[float, float, float] | None:
        """With a latency budget: ``(expected seconds from the ticket's arrival to its answer, retry-after,
        the ticket's budget)`` when admitting it would answer it, or any queued request, past the budget;
        else None.

        Pessimistic on purpose: the estimate is the time left in the running batch plus every queued
        group's batches with the ticket added, so whatever the round-robin order, everyone queued is
        expected to be answered by then; plus a slack learned from how late answers came against such
        estimates. Before the first batch there is no cost model and no budget check. An admitted
        ticket keeps its estimate (``expected_done``) for that slack; ``commit=False`` only asks.
        """
        budget = self._budget_locked(ticket)
        if budget is None or not self._cost.ready:
            return None
        # an idle engine and an empty queue: it cannot be answered sooner by anyone; refusing it would
        # also freeze the slack, which only batches update, and lock the server out for good
        idle = self._running is None and self._batch_started is None and self._requests == 0
        left = 0.0
        if self._running is not None and self._batch_started is not None:
            run_s = self._cost.estimate(*self._running)
            left = max(0.0, (run_s or 0.0) - (now - self._batch_started))
        per_group: dict[Group, int] = {ticket.group: ticket.samples}
        for q in self._robots.values():
            for t in q:
                per_group[t.group] = per_group.get(t.group, 0) + t.samples
        queue_s = 0.0
        for (_, steps), samples in per_group.items():
            est = self._cost.batches_s(samples, steps, self.policy.max_batch_samples)
            if est is None:
                return None
            queue_s += est
        expected = now + left + queue_s
        # plus how late answers have come against such estimates (batch start delays, answer time)
        done_at = expected + self._slack_s
        promised = min([ticket.received_s + budget] + [t.received_s + (self._budget_locked(t) or budget)
                                                         for q in self._robots.values() for t in q])
        if idle or done_at <= promised:
            if not commit:
                return None
            # the estimate covers everyone queued: a request queued earlier now shares its batch with
            # this one (or waits behind it), so its own older, shorter expectation no longer holds and
            # would count as lateness (inflating the slack) when the batch grows as admitted
            ticket.expected_done = expected
            for q in self._robots.values():
                for t in q:
                    if t.expected_done is not None and t.expected_done < expected:
                        t.expected_done = expected
            return None
        return done_at - ticket.received_s, round(max(0.05, done_at - promised), 3), budget

    def _budget_full_locked(self, head: _Ticket, now: float) -> bool:
        """With a latency budget: whether one more 1-sample request of ``head``'s group arriving now would be
        shed, so waiting for robots to rejoin the next batch can only add latency."""
        if not self.policy.has_budget or not self._cost.ready:
            return False
        probe = _Ticket(robot_id="", job=replace(head.job, n_samples=1), received_s=now, queued_at=now,
                        deadline_at=None, budget_s=None)
        return self._over_budget_locked(probe, now, commit=False) is not None

    @property
    def shed_over_budget(self) -> int:
        """Requests refused so far because they would have overrun the latency budget."""
        with self._cond:
            return self._shed_over_budget

    def _retry_after_locked(self, now: float) -> float:
        batch_s = self._ema_batch_s if self._ema_batch_s is not None else 1.0
        if self._batch_started is not None:  # room opens when the running batch ends and the queue moves up
            return round(max(0.05, batch_s - (now - self._batch_started)), 3)
        return round(max(0.05, batch_s * self._samples / self.policy.max_batch_samples), 3)

    # ----------------------------------------------------------------------------------------- answers

    def _fail(self, tickets: list[_Ticket], reason: str) -> None:
        if not tickets:
            return
        for t in tickets:
            if reason == "deadline_exceeded":
                err: Exception = DeadlineExceeded(
                    f"the deadline of {t.budget_s:g} s passed after {t.waited_s:.3f} s in the queue; "
                    "the request was not computed", field="deadline_s")
            else:
                err = ShuttingDown("the server shut down before this request was computed; retry on another server")
            _set_exception(t.future, err)
        self._observer.on_dropped(reason, len(tickets))
        with self._cond:
            depth = (self._requests, self._samples)
        self._observer.on_queue(*depth)


def _set_exception(fut: Future[BatchResult], exc: Exception) -> None:
    # a future the caller cancelled, or one already answered, stays as it is
    if fut.cancelled() or fut.done():
        return
    try:
        fut.set_exception(exc)
    except Exception:  # InvalidStateError: lost a race with cancel()
        pass
